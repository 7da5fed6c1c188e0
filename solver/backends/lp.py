"""Occupancy-measure linear programs, built with cvxpy in matrix form and solved by Clarabel.

Primal (discounted occupancy ``rho >= 0`` over decision states x choices)::

    max  sum r . rho   s.t.   sum_c rho(s', c) - sum_{s, c} D_c(s, s') rho(s, c) = alpha(s')

with ``D_c = gamma P_a`` for a flat MDP and ``D_(k,t) = gamma^t P_k^t`` for the semi-MDP ``M_T`` (the explicit
semi-MDP form over decision states; it was measured faster than the countdown-augmented MDP).  Terminal states are
left out (their value is 0), so probability flowing into them leaves the system.  The dual of the equality
constraints is the optimal value function ``V``; with ``alpha > 0`` everywhere it is unique, and the greedy policy
with respect to it is the SPEC §7 policy up to the solver's accuracy.

Constrained variants add rows ``b_j . rho >= lo_j`` (``solve_occupancy_lp``); ``alpha = mu0`` there.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..attention.options import OptionModel
from ..common.checks import certify, value_scale
from ..common.errors import InvalidOptionError, SolverError
from ..common.results import Status
from ..model.transitions import JointTransitions, TransitionOperator
from .base import BackendSolution, Capabilities, Progress, check_progress
from .kernel import greedy

# cvxpy status -> Status: the one table (STYLE.md).
_STATUS = {
    "optimal": Status.OPTIMAL,
    "optimal_inaccurate": Status.INACCURATE,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "unbounded": Status.UNBOUNDED,
    "unbounded_inaccurate": Status.UNBOUNDED,
    "user_limit": Status.MAX_ITERATIONS,  # Clarabel's iteration cap (CLARABEL_SETTINGS sets no time limit)
}

CLARABEL_SETTINGS: dict[str, Any] = {
    "max_iter": 400,
    "direct_solve_method": "faer",  # measured 3x faster than qdldl on paper-4x4's M_0
}


def clarabel_tolerances(tol: float) -> dict[str, float]:
    """Clarabel's gap and feasibility tolerances for an answer asked at relative accuracy ``tol``.

    A hundredth of ``tol`` (the post-solve check compares the residuals and gap with ``tol`` itself), kept in
    Clarabel's workable range: below 1e-12 its interior-point iterations stall in floating point.
    """
    t = min(1e-8, max(1e-12, tol * 1e-2))
    return {"tol_gap_abs": t, "tol_gap_rel": t, "tol_feas": t}


@dataclass(frozen=True, eq=False)
class LPSolution:
    """A solved occupancy LP."""

    status: Status
    value: float
    rho: np.ndarray  # (n_choices, n_active)
    V: np.ndarray  # dual: value per active state
    duals: np.ndarray  # of the extra (objective-bound) rows, >= 0
    residuals: dict[str, float] = field(default_factory=dict)
    solve_time: float = 0.0
    iterations: int = 0


def solve_occupancy_lp(D: Sequence[sp.spmatrix], r: np.ndarray, alpha: np.ndarray,
                       extra: Sequence[tuple[np.ndarray, float]] = (), tol: float = 1e-9,
                       settings: dict[str, Any] | None = None) -> LPSolution:
    """Solve the occupancy LP.

    Parameters
    ----------
    D
        Per choice ``c``, the discounted transition ``D_c`` over active states (``(n, n)``, sub-stochastic).
    r
        Objective coefficients, shape ``(n_choices, n)``.
    alpha
        Initial weights (``mu0`` restricted to active states, or a positive vector for per-state optimality).
    extra
        Rows ``(b, lo)``: ``sum b . rho >= lo`` with ``b`` shaped like ``r``.
    tol
        Relative accuracy asked: sets Clarabel's tolerances (``clarabel_tolerances``) and is what the post-solve
        check of the primal residual, dual residual and duality gap certifies (else ``optimal_inaccurate``).
    settings
        Further Clarabel settings (override the defaults).
    """
    import cvxpy as cp

    t0 = time.perf_counter()
    n_c, n = r.shape
    E = sp.hstack([sp.identity(n, format="csc")] * n_c, format="csc")
    A = (E - sp.hstack([Dc.T for Dc in D], format="csc")).tocsc()
    rho = cp.Variable(n_c * n, nonneg=True)
    cons: list[Any] = [A @ rho == alpha]
    for b, lo in extra:
        cons.append(b.ravel() @ rho >= lo)
    prob = cp.Problem(cp.Maximize(r.ravel() @ rho), cons)
    opts = dict(CLARABEL_SETTINGS)
    opts.update(clarabel_tolerances(tol))
    opts.update(settings or {})
    try:
        prob.solve(solver=cp.CLARABEL, **opts)
    except cp.error.SolverError as exc:  # numerical failure inside Clarabel
        raise SolverError(f"Clarabel failed: {exc}") from exc
    status = _STATUS.get(prob.status, Status.SOLVER_ERROR)
    elapsed = time.perf_counter() - t0
    iters = int(prob.solver_stats.num_iters or 0)
    if status not in (Status.OPTIMAL, Status.INACCURATE):
        return LPSolution(status, float("nan"), np.zeros((n_c, n)), np.zeros(n), np.zeros(len(extra)),
                          {}, elapsed, iters)
    x = np.maximum(np.asarray(rho.value, dtype=float), 0.0)
    y = np.asarray(cons[0].dual_value, dtype=float)
    # Dual: min alpha.V - sum_j lam_j lo_j  s.t.  V - D_c V - sum_j lam_j b_j >= r,  lam >= 0.
    # cvxpy's sign convention for equality duals in a maximisation makes V = -y; verify on the objective.
    value = float(r.ravel() @ x)
    duals = np.array([float(np.asarray(c.dual_value)) for c in cons[1:]]) if extra else np.zeros(0)
    lam_lo = float(sum(lam * lo for (_, lo), lam in zip(extra, duals)))
    if abs(alpha @ (-y) - lam_lo - value) <= abs(alpha @ y - lam_lo - value):
        y = -y
    primal_res = float(np.abs(A @ x - alpha).max()) if n else 0.0
    # dual feasibility of V: V(s) >= r(s,c) + D_c V (s) for all c, minus bound-row terms
    red = np.stack([r[c] + D[c] @ y for c in range(n_c)]) - y[None, :]
    for (b, _), lam in zip(extra, duals):
        red += lam * b
    dual_res = float(max(0.0, red.max())) if n else 0.0
    gap = abs(value - (float(alpha @ y) - lam_lo))
    residuals = {"primal_residual": primal_res, "dual_residual": dual_res, "gap": gap}
    status = certify(status, max(primal_res, dual_res, gap), tol, value_scale(value))
    return LPSolution(status, value, x.reshape(n_c, n), y, duals, residuals, elapsed, iters)


def option_transitions(om: OptionModel) -> tuple[list[sp.csr_matrix], np.ndarray]:
    """``D_(k,t) = gamma^t P_k^t`` over the decision states, in option order, and the active-state index.

    Forms sparse matrix powers, so this is for models where the direct LP is affordable anyway.
    """
    active = np.flatnonzero(om.active)
    D: list[sp.csr_matrix] = []
    chains = list(om.chains)
    if not all(sp.issparse(Pk) for Pk in chains):
        joint = JointTransitions(om.model.shape, om.model.joint())
        chains = [joint.chain(sub.action_of_x) for sub in om.subpolicies]
    for Pk in chains:
        sub = Pk[active][:, active].tocsr()
        power = sub
        for t in range(1, om.T + 1):
            if t > 1:
                power = (power @ sub).tocsr()
            D.append((om.gamma ** t) * power)
    return D, active


class LPBackend:
    """Occupancy-measure LP (cvxpy + Clarabel): the exact reference for small models, and constrained queries."""

    name = "lp"
    # "auto" takes the LP only while it is cheap (measured: Clarabel on a 12.6k-variable occupancy LP takes ~10 s).
    capabilities = Capabilities(constraints=True, warm_start=False, joint_matrices=True, auto_max_variables=2_000,
                                certificate="lp-gap")

    def solve_flat(self, trans: TransitionOperator, R: np.ndarray, gamma: float, tol: float,
                   terminal: np.ndarray | None = None, progress: Progress | None = None) -> BackendSolution:
        P = trans.joint()
        A, S = R.shape
        active = np.flatnonzero(~terminal) if terminal is not None else np.arange(S)
        check_progress(progress, 0.0, "building the occupancy LP")
        D = [gamma * P[a][active][:, active] for a in range(A)]
        sol = solve_occupancy_lp(D, R[:, active], np.full(active.size, 1.0 / max(1, active.size)), tol=tol)
        V = np.zeros(S)
        choice = np.zeros(S, dtype=np.int64)
        if sol.status.ok:
            V[active] = sol.V
            Q = R + gamma * np.stack([P[a] @ V for a in range(A)])
            choice, _ = greedy(Q)
        return BackendSolution(sol.status, V, choice, sol.residuals.get("gap", np.inf), sol.iterations,
                               sol.solve_time, dict(sol.residuals))

    def solve_options_many(self, om: OptionModel, weights: Sequence[Sequence[float]], tol: float,
                           V0: Sequence[np.ndarray | None] | None = None, progress: Progress | None = None
                           ) -> list[BackendSolution]:
        """One LP per weight vector (the LP shares nothing between objectives)."""
        starts = [None] * len(weights) if V0 is None else list(V0)
        return [self.solve_options(om, w, tol, V0=v0, progress=progress) for w, v0 in zip(weights, starts, strict=True)]

    def solve_options(self, om: OptionModel, weights: Sequence[float], tol: float, V0: np.ndarray | None = None,
                      progress: Progress | None = None) -> BackendSolution:
        if V0 is not None:
            raise InvalidOptionError("/warm_start", "the LP backend takes no starting value (use backend 'dp')")
        check_progress(progress, 0.0, "building the semi-MDP occupancy LP")
        D, active = option_transitions(om)
        Rw = om.weighted_rewards(weights)[:, active]
        sol = solve_occupancy_lp(D, Rw, np.full(active.size, 1.0 / max(1, active.size)), tol=tol)
        S = om.model.n_states
        V = np.zeros(S)
        choice = np.full(S, -1, dtype=np.int64)
        if sol.status.ok:
            V[active] = sol.V
            c, _ = greedy(om.q_values(V, weights))
            choice[active] = c[active]
        return BackendSolution(sol.status, V, choice, sol.residuals.get("gap", np.inf), sol.iterations,
                               sol.solve_time, dict(sol.residuals))
