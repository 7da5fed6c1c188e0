"""Weighted solves: the full-observation baseline ``M_0`` of a model and the weighted optimum of an ``M_T``.

Both return frozen results whose every number was certified after the solve: the returned policy is evaluated
exactly and its Bellman residual bounds its suboptimality (``||V* - V_pi|| <= residual / (1 - gamma)``), whatever
backend produced it; ``checks.certify`` turns that bound and the asked tolerance into the status.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import MutableMapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np
from scipy.optimize import nnls

from ..attention.options import OptionModel
from ..backends import choose_backend, get_backend
from ..backends.base import BackendSolution, Progress, check_progress
from ..backends.kernel import (
    FLAT_EVAL_RTOL,
    evaluate_again,
    evaluate_chain,
    evaluate_columns,
    evaluation_tol,
    flat_evaluation_rtol,
    weighted_block,
)
from ..common.checks import certify, check_tol, normalise_weights, value_scale
from ..common.errors import InvalidOptionError
from ..common.results import Bound, Status, jsonable
from ..model.compiled import CompiledMDP
from .evaluation import OCCUPANCY_TOL, evaluate_policy, occupancy_objectives
from .policy import ActionPolicy, OptionPolicy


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


# ============================================================================================ M_0
@dataclass(frozen=True, eq=False)
class FlatResult:
    """Optimal task policy of a flat MDP (``M_0``, full observation every step)."""

    status: Status
    objectives: dict[str, float]  # every model objective evaluated for the policy, at mu0 (and "G", the task)
    policy: ActionPolicy
    V: np.ndarray  # task value per state
    backend: str
    bound: Bound
    iterations: int
    solve_time: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status.value, "objectives": self.objectives,
                         "action_at_x0": self.policy.at_initial(), "backend": self.backend,
                         "bound": self.bound.to_dict(), "iterations": self.iterations, "solve_time": self.solve_time,
                         "message": status_message(self.status, self.backend)})


def solve_flat_model(model: CompiledMDP, backend: str = "dp", tol: float = 1e-9) -> FlatResult:
    """``M_0``: the optimal task policy of the model itself, every objective evaluated exactly for it.

    Parameters
    ----------
    model
        The compiled MDP.
    backend
        ``"auto"``, ``"dp"`` or ``"lp"`` (``choose_backend``).
    tol
        Relative accuracy asked; the status is ``optimal`` only if the certified bound meets it.
    """
    tol = check_tol(tol)
    name = choose_backend(backend, int((~model.terminal).sum()) * model.n_actions)
    assert name is not None  # unconstrained: the DP admits every size
    sol = get_backend(name).solve_flat(model.transitions, model.r_task, model.gamma, tol=tol,
                                       terminal=model.terminal)
    policy = ActionPolicy(model, sol.choice)
    if not sol.status.ok:
        return FlatResult(sol.status, {}, policy, sol.V, name, Bound("none", math.inf, sol.info), sol.iterations,
                          sol.solve_time)
    S = model.n_states
    r = model.R[:, sol.choice, np.arange(S)].T  # (S, objectives)
    X0 = np.zeros_like(r)
    X0[:, model.task] = sol.V  # the backend's value is a warm start for the task column
    chain = model.chain(sol.choice)
    rtol = flat_evaluation_rtol(tol, model.gamma)
    while True:  # to the accuracy the query needs, again to the floor where the residual does not certify it
        X = evaluate_chain(chain, r, model.gamma, V0=X0, rtol=rtol).reshape(S, -1)
        V = X[:, model.task]
        Q = model.transitions.apply_actions(V)
        Q *= model.gamma
        Q += model.r_task
        residual = float(np.abs(np.where(model.terminal, 0.0, Q.max(axis=0)) - V).max())
        if not evaluate_again(rtol, residual, model.gamma, tol, V):
            break
        X0, rtol = X, FLAT_EVAL_RTOL
    objectives = {name_j: float(model.mu0 @ X[:, j]) for j, name_j in enumerate(model.objectives)}
    objectives["G"] = objectives[model.objectives[model.task]]
    bound = Bound("bellman-residual", residual / (1 - model.gamma), {"bellman_residual_of_policy": residual})
    return FlatResult(certify(sol.status, bound.value_error, tol, value_scale(V)), objectives, policy, V, name, bound,
                      sol.iterations, sol.solve_time)


# ============================================================================================ M_T
@dataclass(frozen=True, eq=False)
class AttentionResult:
    """A weighted solve of ``M_T`` (SPEC §4), every component evaluated exactly for the returned policy."""

    status: Status
    T: int
    weights: tuple[float, float]
    convention: str
    objectives: dict[str, float]  # G, I, K, weighted — at mu0
    m0: dict[str, float]  # M_0's task value at mu0 ("G"), when the caller gave it
    policy: OptionPolicy
    weighted_values: np.ndarray  # Vhat of the returned policy, per flat state
    backend: str
    bound: Bound
    iterations: int
    solve_time: float
    timings: dict[str, float] = field(default_factory=dict)
    option_model: OptionModel | None = field(default=None, repr=False)

    @cached_property
    def values(self) -> np.ndarray:
        """Per-state ``G, I, K, weighted`` of the returned policy (``(S, 4)``; evaluated on first use)."""
        if self.option_model is None or not self.status.ok:
            return np.column_stack([np.full((self.weighted_values.size, 3), np.nan), self.weighted_values])
        GIK, _ = evaluate_policy(self.option_model, self.policy.choice)
        return np.column_stack([GIK, self.weighted_values])

    @property
    def option_at_x0(self) -> dict[str, Any]:
        return self.policy.at_initial()

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status.value, "T": self.T, "weights": list(self.weights),
                         "convention": self.convention, "objectives": self.objectives, "m0": self.m0,
                         "option_at_x0": self.option_at_x0, "option_usage": self.policy.usage(),
                         "backend": self.backend, "message": status_message(self.status, self.backend),
                         "bound": self.bound.to_dict(), "iterations": self.iterations, "solve_time": self.solve_time,
                         "timings": self.timings})


def sublinear_weights(weights: Sequence[np.ndarray], c: np.ndarray) -> np.ndarray | None:
    """The non-negative least-squares ``lambda`` with ``sum_i lambda_i weights[i] ~ c`` (``sublinear_start``), or
    ``None`` when there is nothing to combine (no weights, or every ``lambda`` 0)."""
    if not len(weights):
        return None
    lam, _ = nnls(np.array(weights, dtype=float).reshape(len(weights), -1).T, np.asarray(c, dtype=float))
    return lam if (lam > 0).any() else None


def sublinear_start(weights: Sequence[np.ndarray], values: Sequence[np.ndarray], c: np.ndarray
                    ) -> np.ndarray | None:
    """A start of value iteration at the weight ``c`` from solved weights and their optimal values
    (``values[i] ~ V*(weights[i])`` per state): the warm start between solved weights (``extrapolated_start``
    beyond them).

    ``V*`` is sublinear in the weight (convex and positively homogeneous: per state the maximum over policies of a
    linear function of the weight), so ``c = sum_i lambda_i c_i`` with ``lambda >= 0`` gives
    ``V*(c) <= sum_i lambda_i V*(c_i)``: the combination with the non-negative least-squares ``lambda`` is an upper
    start, tight when the policies at the ``c_i`` are nearly optimal at ``c`` (weights on either side of ``c``,
    the ends of a dichotomic segment, the columns around a master LP's duals).  Outside their cone it is still a
    start (value iteration converges from any start and the bound is checked after the solve).  ``None`` when
    there is nothing to combine."""
    lam = sublinear_weights(weights, c)
    if lam is None:
        return None
    V0 = np.zeros(np.shape(values[0]))
    for lk, v in zip(lam, values, strict=True):
        if lk > 0:
            V0 += lk * np.asarray(v, dtype=float)
    return V0


def extrapolated_start(weights: Sequence[np.ndarray], values: Sequence[np.ndarray], c: np.ndarray) -> np.ndarray:
    """A start of value iteration at a weight ``c`` on the line through two solved weights but outside the segment
    between them (as when a slider keeps moving one way): the affine extrapolation of their values.

    ``V*`` is convex in the weight, so outside the segment it lies above the line through its values at the two
    ends: ``V*(c) >= (1 - lam) V*(c_0) + lam V*(c_1)`` per state, ``lam >= 1`` or ``lam <= 0`` (a lower start, as
    ``sublinear_start``'s is an upper one between its weights).  Measured on paper-4x4 (``T = 4``), weights moving by
    0.01: 14 value-iteration sweeps a solve against 22 from the nearest weight alone."""
    c0, c1 = (np.asarray(w, dtype=float) for w in weights)
    d = c1 - c0
    lam = float((np.asarray(c, dtype=float) - c0) @ d / (d @ d))
    return (1.0 - lam) * np.asarray(values[0], dtype=float) + lam * np.asarray(values[1], dtype=float)


def m0_start(om: OptionModel, weights: Sequence[float], task_values: np.ndarray) -> np.ndarray | None:
    """An upper start of value iteration on ``M_T`` at the weights ``(w_G, w_I)`` (both ``>= 0``) from ``M_0``'s
    optimal task values ``task_values`` per state: ``w_G V_0 + w_I Ibar`` on the decision states, 0 elsewhere.

    Every ``M_T`` policy runs some policy of the model itself, so its ``G`` is at most ``V_0`` in every state, and
    its ``I`` at most ``OptionModel.saving_bound``.  Tight where sensing saves little: at ``T = 1`` under
    ``decision-full`` (no saving at all) it is ``w_G V_0``, the answer itself wherever some mode's sub-policy takes
    an optimal action of the model (measured: SysAdmin 3, ``T = 1`` from this start 2 sweeps and 70 s, from 0 45
    sweeps and 132 s).  ``None`` when no finite bound holds (an undiscounted model that saves)."""
    ibar = om.saving_bound()
    if not math.isfinite(ibar):
        return None
    wG, wI = (float(x) for x in weights)
    return np.where(om.active, wG * np.asarray(task_values, dtype=float) + wI * ibar, 0.0)


def option_backend(om: OptionModel, backend: str) -> str:
    """The backend of a weighted ``M_T`` solve (``"auto"`` by size: decision states x options)."""
    name = choose_backend(backend, int(om.active.sum()) * om.n_options)
    assert name is not None  # unconstrained: the DP admits every size
    return name


def solve_weighted(om: OptionModel, weights: Sequence[float] = (0.7, 0.3), backend: str = "auto",
                   tol: float = 1e-8, V0: np.ndarray | None = None, m0: dict[str, float] | None = None,
                   progress: Progress | None = None) -> AttentionResult:
    """Weighted attention-shift solve of ``M_T`` (SPEC §4).

    Parameters
    ----------
    om
        The option model ``M_T``.
    weights
        ``(w_G, w_I)``, normalised to sum to 1.
    backend
        ``"auto"``, ``"dp"`` or ``"lp"``.
    tol
        Relative accuracy asked for the weighted value; the result's ``bound`` says what was certified.
    V0
        Start of value iteration (backends with the ``warm_start`` capability only; else an error).
    m0
        ``M_0``'s objectives to report beside the answer (the ``Planner`` passes its cached ones).
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.
    """
    return solve_weighted_many(om, [weights], backend=backend, tol=tol, V0=None if V0 is None else [V0], m0=m0,
                               progress=progress)[0]


def solve_weighted_many(om: OptionModel, weights: Sequence[Sequence[float]], backend: str = "auto",
                        tol: float = 1e-8, V0: Sequence[np.ndarray | None] | None = None,
                        m0: dict[str, float] | None = None, progress: Progress | None = None,
                        objectives: MutableMapping[Any, Any] | None = None) -> tuple[AttentionResult, ...]:
    """``solve_weighted`` for several weight vectors on one option model: answer ``i`` for ``weights[i]``.

    The DP solves them as the columns of one block (each sparse product serves every column; each column stops
    by itself, so its answer does not depend on the others it was solved with) and evaluates them the same way;
    ``V0`` (optional) holds one start or ``None`` per weight vector.  This is the entry point for callers with
    many queries on one ``M_T`` (the service gathers concurrent requests into it).

    ``objectives`` (optional, read and filled): the policies of this ``M_T`` whose ``G, I, K`` at ``mu0`` were
    computed before (``policy_key`` -> ``(choice, Z, error)``): a returned policy found there is not evaluated
    again (many weights share an optimal policy: a front's vertex is optimal on an interval of weights).
    """
    t0 = time.perf_counter()
    tol = check_tol(tol)
    ws = [normalise_weights(w) for w in weights]
    starts = [None] * len(ws) if V0 is None else list(V0)
    if len(starts) != len(ws):
        raise InvalidOptionError("/warm_start", f"one start per weight vector ({len(ws)}), got {len(starts)}")
    if not ws:
        return ()
    name = option_backend(om, backend)
    be = get_backend(name)
    if any(v is not None for v in starts) and not be.capabilities.warm_start:
        raise InvalidOptionError("/warm_start", f"backend {name!r} takes no starting value")
    sols = be.solve_options_many(om, ws, tol=tol, V0=starts, progress=progress)
    check_progress(progress, 0.95, "evaluating the policy")
    reports = _report(om, ws, sols, name, tol, {} if m0 is None else {"G": float(m0["G"])}, objectives)
    total = time.perf_counter() - t0
    return tuple(_with_timings(r, {"solve": s.solve_time, "total": total}) for r, s in zip(reports, sols, strict=True))


def _with_timings(res: AttentionResult, timings: dict[str, float]) -> AttentionResult:
    return replace(res, timings={**res.timings, **timings})


def policy_key(om: OptionModel, choice: np.ndarray, tol: float) -> tuple[int, float, bytes]:
    """The key of a policy's objectives at ``mu0`` in a cache (``solve_weighted_many``'s ``objectives``): ``T``,
    the accuracy they were computed at, and a 128-bit digest of the choice (the entry keeps the choice itself, and
    a hit is checked against it)."""
    return om.T, tol, hashlib.blake2b(np.ascontiguousarray(choice).tobytes(), digest_size=16).digest()


def _report(om: OptionModel, ws: Sequence[tuple[float, float]], sols: Sequence[BackendSolution], backend: str,
            tol: float, m0: dict[str, float], objectives: MutableMapping[Any, Any] | None = None
            ) -> list[AttentionResult]:
    """Evaluate each backend policy exactly and certify it (the post-solve check of every weighted solve); the
    policies are evaluated as the columns of one block."""
    m = om.model
    S = m.n_states
    out: list[AttentionResult | None] = [None] * len(sols)
    ok = [j for j, sol in enumerate(sols) if sol.status.ok]
    for j, sol in enumerate(sols):
        if not sol.status.ok:
            policy = OptionPolicy(m, tuple(om.option_labels()), sol.choice)
            nan = {"G": math.nan, "I": math.nan, "K": math.nan, "weighted": math.nan}
            out[j] = AttentionResult(sol.status, om.T, ws[j], om.convention, nan, m0, policy, np.zeros(S), backend,
                                     Bound("none", math.inf, sol.info), sol.iterations, sol.solve_time,
                                     option_model=om)
    if ok:
        choice = np.stack([sols[j].choice for j in ok], axis=1)
        # Each weighted value per state (the backend's, or evaluated from it), and G, I, K at mu0 through each
        # decision-epoch occupancy (one vector for all three).
        V0 = np.stack([sols[j].V for j in ok], axis=1)
        ev = np.array([sols[j].info.get("evaluation_error", math.inf) for j in ok])
        ev_tol = evaluation_tol(tol, m.gamma)
        if (ev <= ev_tol * np.maximum(1.0, np.abs(V0).max(axis=0, initial=0.0))).all():
            # the backend's values are already exact evaluations of its policies (dp), with the Bellman residual
            # of those very values
            weighted, ev_bound = V0, ev
            residuals = [float(sols[j].info["bellman_residual"]) for j in ok]
        else:
            rw = np.empty((S, len(ok)))
            for i, j in enumerate(ok):
                R = om.policy_rewards(sols[j].choice)
                rw[:, i] = ws[j][0] * R[:, 0] + ws[j][1] * R[:, 1]
            weighted, ev_bound, _ = evaluate_columns(om, choice, rw, X0=V0, tol=ev_tol)
            # The Bellman residual of each evaluated policy certifies its optimality.
            best = np.where(om.active[:, None], om.best_values(weighted, weighted_block(om, [ws[j] for j in ok])), 0.0)
            residuals = [float(np.abs(best[:, i] - weighted[:, i]).max()) if S else 0.0 for i in range(len(ok))]
        # G, I, K at mu0 a thousand times finer than the answer's relative accuracy (in l1, never finer than
        # OCCUPANCY_TOL), through each policy's occupancy, once per policy when the caller keeps them
        occ_tol = max(OCCUPANCY_TOL, 1e-3 * tol)
        Z, z_err = np.empty((len(ok), 3)), np.empty(len(ok))
        keys = [policy_key(om, sols[j].choice, occ_tol) for j in ok]
        todo = []
        for i, (j, key) in enumerate(zip(ok, keys, strict=True)):
            hit = None if objectives is None else objectives.get(key)
            if hit is not None and np.array_equal(hit[0], sols[j].choice):
                Z[i], z_err[i] = hit[1], hit[2]
            else:
                todo.append(i)
        if todo:
            Z[todo], z_err[todo] = occupancy_objectives(om, choice[:, todo], tol=occ_tol)
            if objectives is not None:
                for i in todo:
                    small = np.int16 if om.n_options < 2 ** 15 else np.int32
                    objectives[keys[i]] = (sols[ok[i]].choice.astype(small), Z[i].copy(), float(z_err[i]))
        for i, j in enumerate(ok):
            sol = sols[j]
            residual = residuals[i]
            subopt = (residual + float(ev_bound[i])) / (1.0 - m.gamma)
            G, I, K = (float(x) for x in Z[i])
            at = {"G": G, "I": I, "K": K, "weighted": float(m.mu0 @ weighted[:, i])}
            info = dict(sol.info)
            info.update({"bellman_residual_of_policy": residual, "evaluation_error": float(ev_bound[i]),
                         "objective_error": float(z_err[i])})
            status = certify(sol.status, subopt, tol, value_scale(weighted[:, i]))
            policy = OptionPolicy(m, tuple(om.option_labels()), sol.choice)
            out[j] = AttentionResult(status, om.T, ws[j], om.convention, at, m0, policy,
                                     np.ascontiguousarray(weighted[:, i]), backend,
                                     Bound("bellman-residual", subopt, info), sol.iterations, sol.solve_time,
                                     option_model=om)
    return [r for r in out if r is not None]


__all__ = ["AttentionResult", "FlatResult", "extrapolated_start", "m0_start", "option_backend", "policy_key",
           "solve_flat_model", "solve_weighted", "solve_weighted_many", "status_message", "sublinear_start",
           "sublinear_weights"]
