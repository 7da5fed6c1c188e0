"""Queries on temporal tasks (SPEC §9): undiscounted objectives of the product model, on ``M_0`` and on ``M_T``.

- ``task_m0``: the full-observation baseline, either the largest probability of satisfying the task or the
  smallest expected number of steps until the task ends (accepted or failed);
- ``task_weighted``: on ``M_T`` built with gamma = 1, maximise ``w_P P(satisfy) - w_K K`` (``K`` the information
  cost paid until the task ends);
- ``task_pareto``: the exact Pareto front of ``(P(satisfy), K)`` by the one Pareto search
  (``solver.queries.pareto.front_search``) over those weighted solves (``TaskPricer``), with the outer
  approximation (the upper bounds of the solves) certifying its error;
- ``task_budget``: the largest ``P(satisfy)`` with ``K <= B``, read off the front (a mixture of the two
  deterministic policies of the face that meets the budget; exact because the achievable set is the convex hull
  of the deterministic policies' points);
- ``simulate_task``: Monte-Carlo episodes of an ``M_T`` policy with the DFA state in the trace.

Everything runs through ``solver.backends.undiscounted`` (interval iteration); the sub-policies are those of
SPEC §3 (the ``Planner``'s, the model's own discount), only the semi-MDP's objectives are undiscounted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..attention.abstraction import SubPolicy
from ..attention.options import OptionModel, option_model
from ..backends.base import Progress, check_progress
from ..backends.undiscounted import Choices, UndiscountedSolution, flat_choices, option_choices, solve
from ..common.checks import check_int, check_tol
from ..common.errors import InvalidOptionError, SolverError
from ..common.results import Status, jsonable
from ..model.compiled import CompiledMDP
from ..model.temporal import TASK_VARIABLE, accepting_states
from .pareto import front_search
from .policy import ActionPolicy, OptionPolicy

M0_OBJECTIVES = ("probability", "time")
TASK_PARETO_MAX_SOLVES = 200


@dataclass(frozen=True, eq=False)
class TaskResult:
    """One undiscounted solve: the optimum's certified bracket and the returned policy's objectives."""

    status: Status
    where: str  # "M_0" or "M_T"
    T: int | None
    weights: dict[str, float]
    value: float  # the policy's weighted value at mu0 (its certified lower end)
    upper: float  # certified upper bound on the optimum at mu0
    objectives: dict[str, float]  # P (satisfy), and K (M_T) or steps (M_0), midpoints of their brackets
    brackets: dict[str, tuple[float, float]]
    policy: OptionPolicy | ActionPolicy
    sweeps: int
    collapsed_end_components: int
    solve_time: float

    @property
    def value_error(self) -> float:
        return self.upper - self.value

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status, "where": self.where, "T": self.T, "weights": self.weights,
                         "value": self.value, "upper": self.upper, "value_error": self.value_error,
                         "objectives": self.objectives,
                         "brackets": {k: list(v) for k, v in self.brackets.items()},
                         "decision_at_x0": self.policy.at_initial(), "sweeps": self.sweeps,
                         "collapsed_end_components": self.collapsed_end_components, "solve_time": self.solve_time})


def _accept_at_start(model: CompiledMDP) -> float:
    """Probability that the task is already satisfied in the initial state (its letter alone is accepted)."""
    return float(model.mu0 @ accepting_states(model))


def _result(model: CompiledMDP, sol: UndiscountedSolution, where: str, T: int | None, policy: Any, cost: str
            ) -> TaskResult:
    a0 = _accept_at_start(model)
    ev = sol.evaluation
    br = {"P": (a0 + ev.lo.get("P", 0.0), a0 + ev.hi.get("P", 0.0))}
    if cost in ev.lo:
        br[cost] = (ev.lo[cost], ev.hi[cost])
    wP = sol.weights.get("P", 0.0)
    return TaskResult(sol.status, where, T, dict(sol.weights), sol.lower + wP * a0, sol.upper + wP * a0,
                      {k: 0.5 * (lo + hi) for k, (lo, hi) in br.items()}, br, policy, sol.sweeps,
                      sol.collapsed_end_components, sol.solve_time)


def task_m0(model: CompiledMDP, objective: str = "probability", tol: float = 1e-6,
            progress: Progress | None = None) -> TaskResult:
    """``M_0`` of a temporal product: ``"probability"`` = the largest probability of satisfying the task (ties:
    the policy moves towards termination), ``"time"`` = the smallest expected number of steps until the task
    ends (accepted or failed; every policy that ends with probability 1 counts, whatever its probability)."""
    accepting_states(model)  # a temporal product
    if objective not in M0_OBJECTIVES:
        raise InvalidOptionError("/objective", f"must be one of {list(M0_OBJECTIVES)}, got {objective!r}")
    tol = check_tol(tol)
    ch = flat_choices(model)
    weights = {"P": 1.0} if objective == "probability" else {"steps": -1.0}
    sol = solve(ch, weights, tol=tol, progress=progress)
    return _result(model, sol, "M_0", None, ActionPolicy(model, np.where(sol.choice >= 0, sol.choice, 0)), "steps")


def undiscounted_options(model: CompiledMDP, subpolicies: Sequence[SubPolicy], T: int,
                         convention: str = "decision-full") -> OptionModel:
    """``M_T`` with gamma = 1: option rewards are totals over the option's steps, transitions ``P_k^t``."""
    accepting_states(model)
    return option_model(replace(model, gamma=1.0), subpolicies, check_int(T, "/T"), convention)


def _weights(weights: Sequence[float]) -> dict[str, float]:
    if isinstance(weights, (str, bytes)) or len(weights) != 2:
        raise InvalidOptionError("/weights", "two numbers (w_P, w_K) >= 0, not both 0")
    w = [float(x) for x in weights]
    if any(not math.isfinite(x) or x < 0 for x in w) or sum(w) <= 0:
        raise InvalidOptionError("/weights", f"two numbers (w_P, w_K) >= 0, not both 0; got {list(weights)}")
    s = sum(w)
    out = {"P": w[0] / s}
    if w[1] > 0:
        out["K"] = -w[1] / s
    return out


def task_weighted(model: CompiledMDP, om: OptionModel, weights: Sequence[float] = (0.9, 0.1), tol: float = 1e-6,
                  choices: Choices | None = None, progress: Progress | None = None) -> TaskResult:
    """Maximise ``w_P P(satisfy) - w_K K`` over deterministic ``M_T`` policies (``om`` built with gamma = 1,
    ``undiscounted_options``; ``model`` the temporal product it was built from)."""
    tol = check_tol(tol)
    ch = option_choices(om) if choices is None else choices
    sol = solve(ch, _weights(weights), tol=tol, progress=progress)
    policy = OptionPolicy(model, tuple(om.option_labels()), sol.choice)
    return _result(model, sol, "M_T", om.T, policy, "K")


# ============================================================================ sustaining bound
@dataclass(frozen=True, eq=False)
class TaskSustain:
    """The smallest ``T`` at which a longer option no longer pays: ``value_{T+1} - value_T <= increment`` at ``mu0``
    (certified: the upper bound at ``T + 1`` minus the lower value at ``T``), with the curve of values."""

    status: Status
    T: int  # the T found (or T_max when not converged)
    converged: bool
    curve: tuple[TaskResult, ...]

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status, "T": self.T, "converged": self.converged,
                         "curve": [{"T": r.T, "value": r.value, "upper": r.upper, "objectives": r.objectives}
                                   for r in self.curve]})


def task_sustain(model: CompiledMDP, om: OptionModel, weights: Sequence[float] = (0.9, 0.1), T_max: int = 20,
                 increment: float = 1e-6, progress: Progress | None = None) -> TaskSustain:
    """Solve ``M_T`` (gamma = 1) for ``T = 1, 2, ..`` (``om`` built at any ``T``, extended or truncated) until the
    weighted optimum at ``mu0`` stops growing by more than ``increment`` (absolute) or ``T_max``.  The optimum is
    non-decreasing in ``T`` (an ``M_T`` policy is an ``M_{T+1}`` policy)."""
    T_max = check_int(T_max, "/T_max")
    tol = increment
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not math.isfinite(tol) or tol <= 0:
        raise InvalidOptionError("/increment", f"must be a finite number > 0 (an absolute increment), got {tol!r}")
    curve: list[TaskResult] = []
    status = Status.OPTIMAL
    for T in range(1, T_max + 1):
        check_progress(progress, (T - 1) / T_max, f"sustaining bound: T = {T}")
        r = task_weighted(model, om.with_T(T), weights, tol=min(1e-8, 1e-3 * tol), progress=progress)
        curve.append(r)
        if not r.status.ok:
            status = r.status
            break
        if r.status is not Status.OPTIMAL:
            status = Status.INACCURATE
        if len(curve) >= 2 and curve[-1].upper - curve[-2].value <= tol:
            return TaskSustain(status, T - 1, True, tuple(curve))
    return TaskSustain(status, curve[-1].T or T_max, False, tuple(curve))


# ============================================================================ Pareto front of (P, K)
@dataclass(frozen=True, eq=False)
class TaskFront:
    """The Pareto front of ``(P(satisfy), K)`` over ``M_T`` policies: vertices (deterministic policies) sorted by
    ``K`` increasing, and the certified error (largest gap between the front and the outer approximation)."""

    status: Status
    vertices: tuple[TaskResult, ...]
    outer: tuple[tuple[float, float, float], ...]  # (w_P, w_K, bound): w_P P - w_K K <= bound for every policy
    error: float
    solves: int
    solve_time: float
    info: dict[str, float] = field(default_factory=dict)

    def points(self) -> np.ndarray:
        return np.array([[v.objectives["P"], v.objectives["K"]] for v in self.vertices])

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status, "error": self.error, "solves": self.solves,
                         "solve_time": self.solve_time,
                         "vertices": [{"P": v.objectives["P"], "K": v.objectives["K"], "weights": v.weights,
                                       "decision_at_x0": v.policy.at_initial()} for v in self.vertices],
                         "outer": [list(h) for h in self.outer]})


LEXICOGRAPHIC_WEIGHT = 1e-7  # the weight of the free objective in a lexicographic step (TaskPricer.lexicographic)


@dataclass(frozen=True, eq=False)
class TaskColumn:
    """A deterministic ``M_T`` policy a front search found: ``z = (P, K)`` (midpoints of its certified brackets,
    each known to ``eval_bound``), its choice and its solve."""

    z: np.ndarray
    eval_bound: float
    choice: np.ndarray
    result: TaskResult


class TaskPricer:
    """The best ``M_T`` policy (gamma = 1) for a weight on ``(P, K)`` (P maximised, K minimised), by interval
    iteration (``task_weighted``): the pricer of ``pareto.front_search`` for a temporal task, so its front is found
    by the one Pareto search.  Its solves are certified to ``dp_tol`` (relative) and run in this process."""

    objectives: tuple[str, ...] = ("P", "K")
    sense: dict[str, float] = {"P": 1.0, "K": -1.0}
    parallel = False

    def __init__(self, model: CompiledMDP, om: OptionModel, dp_tol: float, progress: Progress | None = None,
                 max_solves: int | None = None) -> None:
        self.model, self.om, self.dp_tol, self.progress = model, om, dp_tol, progress
        self.choices = option_choices(om)
        self.max_solves = max_solves
        self.columns: list[TaskColumn] = []
        self._index: dict[bytes, int] = {}
        self.solves = self.sweeps = self.dp_inaccurate = self.bounded = 0
        self.dp_time = self.eval_time = 0.0
        self._last: TaskResult | None = None

    def _run(self, wP: float, wK: float) -> TaskResult:
        self.solves += 1
        frac = min(0.95, self.solves / self.max_solves) if self.max_solves else 0.5
        check_progress(self.progress, frac, f"front of (P, K): solve {self.solves}")
        r = task_weighted(self.model, self.om, (wP, wK), tol=self.dp_tol, choices=self.choices,
                          progress=self.progress)
        self.sweeps += r.sweeps
        self.dp_time += r.solve_time
        if not r.status.ok:
            raise SolverError(f"interval iteration failed ({r.status.value}) for weights (w_P, w_K) = "
                              f"({wP}, {wK})")
        if r.status is Status.INACCURATE:
            self.dp_inaccurate += 1
        return r

    def _record(self, r: TaskResult) -> int:
        assert isinstance(r.policy, OptionPolicy)
        key = np.asarray(r.policy.choice).tobytes()
        if key not in self._index:
            (p_lo, p_hi), (k_lo, k_hi) = r.brackets["P"], r.brackets["K"]
            z = np.array([0.5 * (p_lo + p_hi), 0.5 * (k_lo + k_hi)])
            self.columns.append(TaskColumn(z, 0.5 * max(p_hi - p_lo, k_hi - k_lo), r.policy.choice, r))
            self._index[key] = len(self.columns) - 1
        return self._index[key]

    def solve(self, c: np.ndarray, warm: Sequence[int] = ()) -> tuple[int, float, bool]:
        """Maximise ``c . (P, K)`` (``c = (w_P, -w_K)``, ``w`` on the simplex): (column, certified upper bound on
        ``max c . z``, new column?)."""
        n = len(self.columns)
        r = self._last = self._run(float(c[0]), float(-c[1]))
        i = self._record(r)
        return i, max(r.upper, float(c @ self.columns[i].z)), i == n

    def lexicographic(self, c2: np.ndarray, col: int) -> tuple[int, bool]:
        """Among the policies optimal for the last solve's weight, one best for ``c2`` (the objective that weight
        leaves free): the weighted solve with ``LEXICOGRAPHIC_WEIGHT`` on it.  Its point can lose at most that
        weight times the free objective's range on the first one; the search's outer approximation (the first
        solve's bound) counts whatever it loses in the front's certified error."""
        assert self._last is not None
        w = np.array([self._last.weights.get("P", 0.0), -self._last.weights.get("K", 0.0)])
        free = np.abs(np.asarray(c2, dtype=float)) > 0
        w = (1.0 - LEXICOGRAPHIC_WEIGHT) * w + LEXICOGRAPHIC_WEIGHT * free / max(1, int(free.sum()))
        n = len(self.columns)
        i = self._record(self._run(float(w[0]), float(w[1])))
        return i, i == n

    def fit_evaluation(self, tol_abs: float) -> float:
        """The gap tolerance left of ``tol_abs`` after twice the largest evaluation error of a column."""
        worst = max((c.eval_bound for c in self.columns), default=0.0)
        return max(0.5 * tol_abs, tol_abs - 2.0 * worst)

    def policy(self, i: int) -> OptionPolicy:
        p = self.columns[i].result.policy
        assert isinstance(p, OptionPolicy)
        return p

    def objective_dict(self, z: np.ndarray) -> dict[str, float]:
        return {"P": float(z[0]), "K": float(z[1])}


def task_pareto(model: CompiledMDP, om: OptionModel, tol: float = 1e-6,
                max_solves: int = TASK_PARETO_MAX_SOLVES, progress: Progress | None = None) -> TaskFront:
    """The exact front of ``(P(satisfy), K)`` by the one Pareto search (``pareto.front_search``, dichotomic for two
    objectives) over ``TaskPricer``'s weighted solves: the two extremes (the largest ``P``, ties to the smallest
    ``K``; the smallest ``K``, ties to the largest ``P``), then each segment of the front at its normal until the
    outer approximation (the solves' certified upper bounds) is within the tolerance of it.  ``optimal`` when the
    certified error (plus twice the vertices' evaluation error) is at most ``tol * max(1, max |objective|)``."""
    t0 = time.perf_counter()
    tol = check_tol(tol)
    max_solves = check_int(max_solves, "/max_solves")
    pricer = TaskPricer(model, om, 1e-3 * tol, progress, max_solves)
    front = front_search(pricer, ("P", "K"), tol, "dichotomic", max_solves, t0=t0)
    by_policy = {id(c.result.policy): c.result for c in pricer.columns}
    verts = tuple(by_policy[id(v.policy)] for v in reversed(front.vertices))  # K increasing
    outer = tuple((float(w[0]), float(w[1]), float(ub)) for w, ub in front.outer)
    return TaskFront(front.status, verts, outer, front.error, pricer.solves, time.perf_counter() - t0,
                     {"relative_error": front.relative_error, "dp_sweeps": float(pricer.sweeps)})


@dataclass(frozen=True, eq=False)
class TaskBudget:
    """The largest ``P(satisfy)`` with ``K <= budget``: a mixture of at most two deterministic policies."""

    status: Status
    budget: float
    P: float
    K: float
    mixture: tuple[tuple[float, TaskResult], ...]  # (probability, vertex): draw one at the start
    front: TaskFront

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status, "budget": self.budget, "P": self.P, "K": self.K,
                         "error": self.front.error,
                         "mixture": [{"probability": p, "P": v.objectives["P"], "K": v.objectives["K"],
                                      "decision_at_x0": v.policy.at_initial()} for p, v in self.mixture]})


def task_budget(model: CompiledMDP, om: OptionModel, budget: float, tol: float = 1e-6,
                front: TaskFront | None = None, progress: Progress | None = None) -> TaskBudget:
    """Largest probability of satisfying the task if the information cost paid may be at most ``budget``."""
    if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not math.isfinite(budget) or budget < 0:
        raise InvalidOptionError("/budget", f"must be a finite number >= 0, got {budget!r}")
    f = task_pareto(model, om, tol=tol, progress=progress) if front is None else front
    pts = [(v.brackets["P"][0], v.brackets["K"][1], v) for v in f.vertices]
    if not pts or budget < pts[0][1]:
        return TaskBudget(Status.INFEASIBLE, float(budget), float("nan"), float("nan"), (), f)
    for (p1, k1, v1), (p2, k2, v2) in zip(pts, pts[1:], strict=False):
        if k1 <= budget < k2:
            lam = (budget - k1) / (k2 - k1)
            mix = ((1.0 - lam, v1), (lam, v2)) if lam > 0 else ((1.0, v1),)
            return TaskBudget(f.status, float(budget), p1 + lam * (p2 - p1), budget if lam > 0 else k1, mix, f)
    p, k, v = pts[-1]
    return TaskBudget(f.status, float(budget), p, k, ((1.0, v),), f)


# ============================================================================ simulation
@dataclass(frozen=True, eq=False)
class TaskSimulation:
    """Monte-Carlo estimates (95% confidence intervals) of an ``M_T`` policy on the temporal product, and one
    episode's trace with the DFA state (the ``task`` variable) at every step."""

    episodes: int
    P: tuple[float, float, float]  # estimate, CI low, CI high
    K: tuple[float, float, float]
    steps: tuple[float, float, float]
    unfinished: int  # episodes still running at the horizon
    trace: tuple[dict[str, Any], ...]
    horizon: int  # steps simulated at most per episode

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"episodes": self.episodes, "P": list(self.P), "K": list(self.K), "steps": list(self.steps),
                         "unfinished": self.unfinished, "horizon": self.horizon, "trace": list(self.trace)})


def simulate_task(model: CompiledMDP, om: OptionModel, policy: OptionPolicy, episodes: int = 1000, seed: int = 0,
                  horizon: int = 10_000, progress: Progress | None = None) -> TaskSimulation:
    """Run the hierarchical controller (an option at each decision state, ``pi_k`` within it) until the task
    ends (or ``horizon`` steps), paying the sensing cost of SPEC §4 (``decision-full`` / ``paper-formula``)."""
    episodes = check_int(episodes, "/episodes")
    seed = check_int(seed, "/seed", lo=0)
    horizon = check_int(horizon, "/horizon")
    rng = np.random.default_rng(seed)
    acc = accepting_states(model)
    term = model.terminal
    x = rng.choice(model.n_states, size=episodes, p=model.mu0)
    K = np.zeros(episodes)
    steps = np.zeros(episodes)
    mode = np.zeros(episodes, dtype=np.int64)
    left = np.zeros(episodes, dtype=np.int64)
    acts = np.stack([s.action_of_x for s in om.subpolicies])
    c_all = model.full_cost
    trace: list[dict[str, Any]] = []
    qi = model.variables.index(TASK_VARIABLE)
    for step in range(horizon):
        if step % 64 == 63:
            check_progress(progress, min(0.95, step / horizon), f"simulating: step {step + 1}")
        run = ~term[x]
        if not run.any():
            break
        decide = run & (left == 0)
        o = policy.choice[x[decide]]
        mode[decide], left[decide] = o // om.T, o % om.T + 1
        watched = c_all - om.saving[mode]
        first = decide if om.convention == "decision-full" else np.zeros(episodes, dtype=bool)
        K += np.where(run, np.where(first, c_all, watched), 0.0)
        a = acts[mode, x]
        if run[0]:
            sv = model.state_values(int(x[0]))
            trace.append({"step": step, "state": sv, "task": sv[model.variables[qi]],
                          "option": om.option_labels()[int(mode[0]) * om.T + int(left[0]) - 1] if decide[0] else None,
                          "action": model.actions[int(a[0])]})
        nxt = model.transitions.sample(x[run], a[run], rng)
        x = x.copy()
        x[run] = nxt
        steps += run
        left = np.where(run, left - 1, left)
    done = term[x]
    sat = acc[x].astype(float)

    def est(v: np.ndarray) -> tuple[float, float, float]:
        m = float(v.mean())
        h = 1.96 * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else float("inf")
        return m, m - h, m + h

    if done[0]:
        sv = model.state_values(int(x[0]))
        trace.append({"step": int(steps[0]), "state": sv, "task": sv[model.variables[qi]], "option": None,
                      "action": None, "accepted": bool(acc[x[0]])})
    return TaskSimulation(episodes, est(sat), est(K), est(steps), int((~done).sum()), tuple(trace), horizon)
