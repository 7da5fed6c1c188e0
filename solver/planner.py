"""The planning pipeline: model -> ``M_k`` -> sub-policies -> ``M_T`` -> backend -> result on the user's terms.

``Planner`` is the build-once/query-many object: sub-policies, option models and ``M_0`` are cached.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .abstraction import SubPolicy, attentional_mdp
from .backends import BACKENDS, get_backend
from .backends.base import BackendSolution, Progress, check_progress
from .backends.dp import evaluate_chain, evaluate_options, greedy, occupancy_options
from .compiled import CompiledMDP
from .errors import InvalidOptionError
from .options import CONVENTIONS, OptionModel, option_model
from .policy import ActionPolicy, OptionPolicy
from .results import Bound, Status, jsonable
from .transitions import JointTransitions

# ``auto`` uses the LP only while it is cheap (measured: Clarabel on a 12.6k-variable occupancy LP takes ~10 s).
AUTO_LP_MAX_VARIABLES = 2_000
RESULT_CACHE_SIZE = 128  # weighted results kept per planner (a result holds a few per-state vectors)


def normalise_weights(weights: Sequence[float], field_name: str = "/weights") -> tuple[float, float]:
    """``(w_G, w_I)`` with ``w >= 0`` scaled to sum to 1 (SPEC §4)."""
    try:
        w = [float(x) for x in weights]
    except (TypeError, ValueError):
        raise InvalidOptionError(field_name, "two numbers (w_G, w_I)") from None
    if len(w) != 2:
        raise InvalidOptionError(field_name, f"two numbers (w_G, w_I), got {len(w)}")
    if any(not math.isfinite(x) or x < 0 for x in w) or sum(w) <= 0:
        raise InvalidOptionError(field_name, "weights must be finite, >= 0 and not both 0")
    s = sum(w)
    return (w[0] / s, w[1] / s)


def _check_tol(tol: float) -> float:
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and 0 < tol < 1):
        raise InvalidOptionError("/tol", f"must be in (0, 1), got {tol!r}")
    return float(tol)


@dataclass(frozen=True, eq=False)
class FlatResult:
    """Optimal task policy of a flat MDP (``M_0``, full observation every step)."""

    status: Status
    objectives: dict[str, float]  # every model objective evaluated for the policy, at mu0
    policy: ActionPolicy
    V: np.ndarray  # task value per state
    backend: str
    bound: Bound
    iterations: int
    solve_time: float

    def to_dict(self, policy_limit: int = 0) -> dict[str, Any]:
        d: dict[str, Any] = {"status": self.status.value, "objectives": self.objectives,
                             "action_at_x0": self.policy.at_initial(),
             "backend": self.backend, "bound": self.bound.to_dict(), "iterations": self.iterations,
             "solve_time": self.solve_time, "message": status_message(self.status, self.backend)}
        if policy_limit:
            d["policy"] = self.policy.table(policy_limit)
        return jsonable(d)


@dataclass(frozen=True, eq=False)
class AttentionResult:
    """A weighted solve of ``M_T`` (SPEC §4), every component evaluated exactly for the returned policy."""

    status: Status
    T: int
    weights: tuple[float, float]
    convention: str
    objectives: dict[str, float]  # G, I, K, weighted — at mu0
    m0: dict[str, float]  # M_0's task value at mu0 ("G")
    policy: OptionPolicy
    weighted_values: np.ndarray  # Vhat of the returned policy, per flat state
    backend: str
    bound: Bound
    iterations: int
    solve_time: float
    timings: dict[str, float] = field(default_factory=dict)
    _om: OptionModel | None = field(default=None, repr=False)

    @cached_property
    def values(self) -> np.ndarray:
        """Per-state ``G, I, K, weighted`` of the returned policy (``(S, 4)``; evaluated on first use)."""
        if self._om is None or not self.status.ok:
            return np.column_stack([np.full((self.weighted_values.size, 3), np.nan), self.weighted_values])
        X, _, _ = evaluate_options(self._om, self.policy.choice, self._om.policy_rewards(self.policy.choice),
                                   tol=1e-11)
        return np.column_stack([X[:, 0], X[:, 1], X[:, 2] - X[:, 1], self.weighted_values])

    @property
    def option_at_x0(self) -> dict[str, Any]:
        return self.policy.at_initial()

    def to_dict(self, policy_limit: int = 0) -> dict[str, Any]:
        d: dict[str, Any] = {"status": self.status.value, "T": self.T, "weights": list(self.weights),
             "convention": self.convention, "objectives": self.objectives, "m0": self.m0,
             "option_at_x0": self.option_at_x0, "option_usage": self.policy.usage(), "backend": self.backend,
             "message": status_message(self.status, self.backend),
             "bound": self.bound.to_dict(), "iterations": self.iterations, "solve_time": self.solve_time,
             "timings": self.timings}
        if policy_limit:
            d["policy"] = self.policy.table(policy_limit)
        return jsonable(d)


class Planner:
    """Attention-based planning on one model (build once, query many).

    Parameters
    ----------
    model
        A validated ``CompiledMDP`` with at least one attention mode.
    convention
        Sensing convention of SPEC §4: ``"decision-full"`` (default) or ``"paper-formula"``.
    include_null
        Also offer the null mode (all variables attended) as options.
    disaggregation
        ``None`` (uniform, the default) or per-state weights for every ``M_k`` (SPEC §3).
    """

    def __init__(self, model: CompiledMDP, convention: str = "decision-full", include_null: bool = False,
                 disaggregation: np.ndarray | None = None) -> None:
        if convention not in CONVENTIONS:
            raise InvalidOptionError("/convention", f"unknown sensing convention {convention!r}; "
                                                    f"choose one of {list(CONVENTIONS)}")
        if not model.modes:
            raise InvalidOptionError("/modes", "the model declares no attention mode")
        self.model = model
        self.convention = convention
        self.include_null = bool(include_null)
        self.disaggregation = disaggregation
        self._subpolicies: tuple[SubPolicy, ...] | None = None
        self._options: OptionModel | None = None
        self._m0: dict[str, FlatResult] = {}
        self._last_value: dict[tuple[float, float], tuple[int, np.ndarray]] = {}
        self._results: OrderedDict[tuple[int, tuple[float, float], str, float, bool], AttentionResult] = OrderedDict()
        self.cache_hits = 0
        self.timings: dict[str, float] = {}

    # ------------------------------------------------------------------ pipeline steps
    def subpolicies(self, progress: Progress | None = None) -> tuple[SubPolicy, ...]:
        """``pi_k`` for every offered mode (optimal task policies of ``M_k``, SPEC §3 and §7)."""
        if self._subpolicies is None:
            t0 = time.perf_counter()
            modes = list(range(len(self.model.modes))) + ([-1] if self.include_null else [])
            subs = []
            for i, k in enumerate(modes):
                check_progress(progress, i / len(modes), f"sub-policy of mode {k}")
                ab = attentional_mdp(self.model, k, self.disaggregation)
                sol = get_backend("dp").solve_flat(JointTransitions(ab.shape, ab.P), ab.r, ab.gamma, tol=1e-11)
                subs.append(SubPolicy(ab, sol.choice, sol.V, sol.bound))
            self._subpolicies = tuple(subs)
            self.timings["subpolicies"] = time.perf_counter() - t0
        return self._subpolicies

    def option_model(self, T: int, progress: Progress | None = None) -> OptionModel:
        """``M_T`` (cached: a model for a larger ``T`` serves every smaller one)."""
        if not isinstance(T, (int, np.integer)) or isinstance(T, bool) or T < 1:
            raise InvalidOptionError("/T", f"must be an integer >= 1, got {T!r}")
        if self._options is None or self._options.T < T:
            subs = self.subpolicies(progress)
            t0 = time.perf_counter()
            self._options = option_model(self.model, subs, int(T), self.convention)
            self.timings["option_model"] = time.perf_counter() - t0
        return self._options if self._options.T == T else self._options.truncated(int(T))

    def m0(self, backend: str = "dp", tol: float = 1e-9) -> FlatResult:
        """Full-observation baseline ``M_0``: the optimal task policy of the model itself."""
        tol = _check_tol(tol)
        name = self._pick_flat_backend(backend)
        if name not in self._m0:
            m = self.model
            be = get_backend(name)
            sol = be.solve_flat(m.transitions, m.r_task, m.gamma, tol=tol, terminal=m.terminal)
            if not sol.status.ok:
                return FlatResult(sol.status, {}, ActionPolicy(m, sol.choice), sol.V, name,
                                  Bound("lp-gap", np.inf, sol.info), sol.iterations, sol.solve_time)
            policy = ActionPolicy(m, sol.choice)
            objectives, values, bound = self._evaluate_flat(sol.choice, sol.V)
            status = _downgrade(sol.status, bound.value_error, tol, values)
            self._m0[name] = FlatResult(status, objectives, policy, values, name, bound,
                                        sol.iterations, sol.solve_time)
        return self._m0[name]

    def solve(self, T: int, weights: Sequence[float] = (0.7, 0.3), backend: str = "auto", tol: float = 1e-8,
              warm_start: bool = True, progress: Progress | None = None) -> AttentionResult:
        """Weighted attention-shift solve (SPEC §4).

        Parameters
        ----------
        T
            Sustaining bound (options ``(k, t)``, ``t = 1..T``).
        weights
            ``(w_G, w_I)``, normalised to sum to 1.
        backend
            ``"auto"``, ``"dp"`` or ``"lp"``.
        tol
            Relative accuracy asked for the weighted value (the result's ``bound`` says what was achieved).
        warm_start
            Start value iteration from the last ``Vhat`` solved with the same weights for a smaller ``T``
            (a valid lower start since ``Vhat_T`` is non-decreasing in ``T``).
        """
        tol = _check_tol(tol)
        w = normalise_weights(weights)
        t_start = time.perf_counter()
        om = self.option_model(T, progress)
        name = self._pick_option_backend(backend, om)
        key = (int(T), w, name, tol, bool(warm_start))  # a cold solve is asked for its sweep count too
        if key in self._results:  # results are deterministic and frozen: answer a repeated query from memory
            self._results.move_to_end(key)
            self.cache_hits += 1
            return self._results[key]
        V0 = self._warm_start(int(T), w) if warm_start and name == "dp" else None
        sol = get_backend(name).solve_options(om, w, tol=tol, V0=V0, progress=progress)
        check_progress(progress, 0.95, "evaluating the policy")
        result = self._report(om, w, sol, name, tol)
        if result.status.ok:
            self._last_value[w] = (int(T), result.weighted_values.copy())
        timings = dict(self.timings)
        timings["solve"] = sol.solve_time
        timings["total"] = time.perf_counter() - t_start
        object.__setattr__(result, "timings", timings)
        self._results[key] = result
        while len(self._results) > RESULT_CACHE_SIZE:
            self._results.popitem(last=False)
        return result

    def _warm_start(self, T: int, w: tuple[float, float]) -> np.ndarray | None:
        """A start for value iteration: ``Vhat`` of the same weights at a ``T' <= T`` (a lower bound, SPEC §4),
        else the solved weights nearest to ``w`` at the same ``T`` (any start converges; the bound is checked
        after the solve, so a start only changes the sweep count)."""
        last = self._last_value.get(w)
        if last is not None and last[0] <= T:
            return last[1]
        same_T = [(abs(v[0] - w[0]), vals) for v, (t, vals) in self._last_value.items() if t == T]
        return min(same_T, key=lambda p: p[0])[1] if same_T else None

    # ------------------------------------------------------------------ multi-objective (SPEC §5)
    # Thin delegations: the algorithms live in solver/multi.py, solver/sustain.py and solver/simulate.py.
    def constrained(self, T: int, maximize: str = "G", bounds: Sequence[tuple[str, str, float]] = (),
                    method: str = "auto", tol: float = 1e-6, progress: Progress | None = None) -> Any:
        """Best ``maximize`` objective of ``M_T`` subject to bounds like ``("K", "<=", 20.0)`` (SPEC §5)."""
        from .multi import constrained

        return constrained(self, T, maximize=maximize, bounds=bounds, method=method, tol=tol, progress=progress)

    def pareto(self, T: int, objectives: Sequence[str] = ("G", "I"), tol: float = 1e-6,
               progress: Progress | None = None) -> Any:
        """Every vertex of the Pareto boundary of the achievable objective set of ``M_T`` (SPEC §5)."""
        from .multi import pareto

        return pareto(self, T, objectives=objectives, tol=tol, progress=progress)

    def weight_grid(self, T: int, w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
                    progress: Progress | None = None) -> Any:
        """The paper's weight sweep: one weighted solve per ``w_G`` (points, not the front)."""
        from .multi import weight_grid

        return weight_grid(self, T, w_G=w_G, progress=progress)

    def sustaining_bound(self, T_max: int = 20, tol: float = 1e-6, weights: Sequence[float] = (0.7, 0.3),
                         progress: Progress | None = None) -> Any:
        """Increase ``T`` with warm starts until ``Vhat_{T+1} - Vhat_T <= tol`` element-wise (SPEC §5)."""
        from .sustain import sustaining_bound

        return sustaining_bound(self, T_max=T_max, tol=tol, weights=weights, progress=progress)

    def simulate(self, T: int, weights: Sequence[float] = (0.7, 0.3), episodes: int = 1000, seed: int = 0,
                 policy: Any = None, horizon: int | None = None, progress: Progress | None = None) -> Any:
        """Monte-Carlo run of the hierarchical controller: ``G, I, K`` estimates with 95% intervals."""
        from .simulate import simulate

        return simulate(self, T, weights=weights, episodes=episodes, seed=seed, policy=policy, horizon=horizon,
                        progress=progress)

    # ------------------------------------------------------------------ evaluation and checks
    def evaluate_choice(self, om: OptionModel, choice: np.ndarray) -> tuple[np.ndarray, float]:
        """Per-state ``G, I, K`` of a deterministic ``M_T`` policy, and the evaluation error bound."""
        X, ev_bound, _ = evaluate_options(om, choice, om.policy_rewards(choice), tol=1e-11)
        GIK = X.copy()
        GIK[:, 2] = X[:, 2] - X[:, 1]  # K = full-sensing cost - sensor-deactivating reward
        return GIK, ev_bound

    def _report(self, om: OptionModel, w: tuple[float, float], sol: BackendSolution, backend: str,
                tol: float) -> AttentionResult:
        m = self.model
        policy = OptionPolicy(m, tuple(om.option_labels()), sol.choice)
        m0 = self.m0()
        if not sol.status.ok:
            nan = {"G": math.nan, "I": math.nan, "K": math.nan, "weighted": math.nan}
            return AttentionResult(sol.status, om.T, w, om.convention, nan, {"G": m0.objectives["G"]}, policy,
                                   np.zeros(m.n_states), backend, Bound("none", math.inf, sol.info),
                                   sol.iterations, sol.solve_time, _om=om)
        # Exact evaluation of the returned policy: its weighted value per state (warm-started from the
        # backend's V), and G, I, F at mu0 through its decision-epoch occupancy (one vector for all three).
        R_pi = om.policy_rewards(sol.choice)
        rw = w[0] * R_pi[:, 0] + w[1] * R_pi[:, 1]
        weighted, ev_bound, _ = evaluate_options(om, sol.choice, rw, X0=sol.V, tol=1e-11)
        d, occ_bound, _ = occupancy_options(om, sol.choice, m.mu0, tol=1e-12)
        G, I, F = (float(d @ R_pi[:, j]) for j in range(3))
        # Post-solve check (STYLE.md): the Bellman residual of the evaluated policy certifies its optimality.
        Q = om.q_values(weighted, w)
        best = np.where(om.active, Q.max(axis=0), 0.0)
        residual = float(np.abs(best - weighted).max())
        subopt = (residual + ev_bound) / (1.0 - m.gamma)
        at = {"G": G, "I": I, "K": F - I, "weighted": float(m.mu0 @ weighted)}
        info = dict(sol.info)
        info.update({"bellman_residual_of_policy": residual, "evaluation_error": ev_bound,
                     "objective_error": occ_bound * float(np.abs(R_pi).max(initial=0.0))})
        bound = Bound("bellman-residual", subopt, info)
        status = _downgrade(sol.status, subopt, tol, weighted)
        return AttentionResult(status, om.T, w, om.convention, at, {"G": m0.objectives["G"]}, policy, weighted,
                               backend, bound, sol.iterations, sol.solve_time, _om=om)

    def _evaluate_flat(self, choice: np.ndarray, V_task: np.ndarray) -> tuple[dict[str, float], np.ndarray, Bound]:
        m = self.model
        P_pi = m.chain(choice)
        S = m.n_states
        r = m.R[:, choice, np.arange(S)].T  # (S, objectives)
        X0 = np.zeros_like(r)
        X0[:, m.task] = V_task  # the backend's value is a warm start for the task column
        X = evaluate_chain(P_pi, r, m.gamma, V0=X0).reshape(S, -1)
        V = X[:, m.task]
        Q = m.r_task + m.gamma * m.transitions.apply_actions(V)
        residual = float(np.abs(Q.max(axis=0) - V).max())
        objectives = {name: float(m.mu0 @ X[:, j]) for j, name in enumerate(m.objectives)}
        objectives["G"] = objectives[m.objectives[m.task]]
        return objectives, V, Bound("bellman-residual", residual / (1 - m.gamma),
                                    {"bellman_residual_of_policy": residual})

    def greedy_flat(self, V: np.ndarray) -> np.ndarray:
        m = self.model
        Q = m.r_task + m.gamma * m.transitions.apply_actions(V)
        return greedy(Q)[0]

    def _pick_flat_backend(self, backend: str) -> str:
        if backend == "auto":
            n = int((~self.model.terminal).sum()) * self.model.n_actions
            # never pick a backend that cannot take the model: the LP needs the joint matrices
            return "lp" if n <= AUTO_LP_MAX_VARIABLES else "dp"
        get_backend(backend)
        return backend

    def _pick_option_backend(self, backend: str, om: OptionModel) -> str:
        if backend == "auto":
            n = int(om.active.sum()) * om.n_options
            return "lp" if n <= AUTO_LP_MAX_VARIABLES else "dp"
        get_backend(backend)
        return backend


def _downgrade(status: Status, bound: float, tol: float, V: np.ndarray) -> Status:
    if status is Status.OPTIMAL and not bound <= max(tol, 1e-6) * max(1.0, float(np.abs(V).max(initial=0.0))):
        return Status.INACCURATE
    return status


def status_message(status: Status, backend: str) -> str:
    """What to try when a solve did not certify its answer (STYLE.md: say what to try)."""
    if status is Status.INACCURATE:
        other = "dp" if backend == "lp" else "lp (small models) or a tighter tol"
        return f"the post-solve check did not certify the requested accuracy; try backend {other}"
    if status in (Status.MAX_ITERATIONS, Status.TIME_LIMIT):
        return "the solver stopped early; raise the iteration/time limit or loosen tol"
    if status is Status.SOLVER_ERROR:
        return "the backend failed numerically; try backend 'dp'"
    return ""


__all__ = ["AttentionResult", "FlatResult", "Planner", "normalise_weights", "BACKENDS"]
