"""Budget-constrained optima on ``M_T`` (SPEC §5): an LP over the convex hull of the deterministic policies'
objective vectors (``pricing``): either the occupancy LP of ``M_T`` itself (``method="lp"``), or Dantzig–Wolfe
column generation (``method="colgen"``): a master LP over the vectors of the deterministic policies found so far,
whose duals price the next DP solve; the Lagrangian bound certifies the gap.  The answer is a mixture of at most
``len(bounds) + 1`` deterministic policies and its equivalent stationary randomized policy (``mix_policies``).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from ..attention.options import OptionModel
from ..backends import choose_backend, option_transitions, solve_occupancy_lp
from ..backends.base import Progress, check_progress
from ..backends.kernel import occupancy_options
from ..common.checks import certify, check_tol
from ..common.errors import InvalidOptionError, SolverError
from ..common.results import Bound, Status, jsonable
from .evaluation import OBJECTIVES
from .policy import OptionPolicy, RandomizedOptionPolicy
from .pricing import SENSE, TIMING_KEYS, Pricer, objective_dict, search_dp_tol

OPS: tuple[str, ...] = ("<=", ">=")
METHODS: tuple[str, ...] = ("auto", "lp", "colgen")
MAX_COLGEN_ITERATIONS = 500
PROB_EPS = 1e-10  # occupancy shares below this are LP noise, not randomisation

_CLARABEL_MASTER: dict[str, Any] = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
                                    "max_iter": 200}


# ============================================================================================ policies
def mix_policies(om: OptionModel, choices: Sequence[np.ndarray], weights: Sequence[float] | np.ndarray
                 ) -> RandomizedOptionPolicy:
    """The stationary randomized policy equivalent to a mixture of deterministic policies.

    The mixture "flip a coin at t = 0, then follow policy i" has occupancy ``rho = sum_i lambda_i rho_i``
    (``rho_i`` from the transposed chain of policy ``i`` started at ``mu0``); the stationary policy
    ``pi(o|x) = rho(x, o) / sum_o rho(x, o)`` has the same occupancy, hence the same objective vector.
    States no component reaches take the option of the heaviest component.
    """
    S = om.model.n_states
    lam = np.asarray(weights, dtype=float)
    if len(choices) != lam.size or lam.size == 0 or (lam < 0).any():
        raise InvalidOptionError("/mixture", "one non-negative weight per policy")
    lam = lam / lam.sum()
    rho = np.zeros((S, om.n_options))
    for ch, l_i in zip(choices, lam):
        if l_i <= 0:
            continue
        d, _, _ = occupancy_options(om, ch, om.model.mu0, tol=1e-13)
        act = ch >= 0
        np.add.at(rho, (np.flatnonzero(act), ch[act]), l_i * d[act])
    return _policy_from_occupancy(om, rho, choices[int(np.argmax(lam))])


def _policy_from_occupancy(om: OptionModel, rho: np.ndarray, fallback: np.ndarray) -> RandomizedOptionPolicy:
    """``pi(o|x) = rho(x,o) / rho(x)``; shares below ``PROB_EPS`` dropped; unreached states -> ``fallback``."""
    rho = np.where(om.active[:, None], np.maximum(rho, 0.0), 0.0)
    tot = rho.sum(axis=1)
    reached = tot > 1e-14
    probs = np.zeros_like(rho)
    probs[reached] = rho[reached] / tot[reached, None]
    probs[probs < PROB_EPS] = 0.0
    s = probs.sum(axis=1)
    probs[reached] /= s[reached, None]
    rest = ~reached & om.active & (fallback >= 0)
    probs[np.flatnonzero(rest), fallback[rest]] = 1.0
    return RandomizedOptionPolicy(om.model, tuple(om.option_labels()), probs)



# ============================================================================================ constrained
@dataclass(frozen=True, eq=False)
class MixtureComponent:
    """One deterministic policy of a mixture, with its probability and exact objective vector."""

    probability: float
    objectives: dict[str, float]
    policy: OptionPolicy

    @property
    def option_at_x0(self) -> dict[str, Any]:
        return self.policy.at_initial()

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"probability": self.probability, "objectives": self.objectives,
                         "option_at_x0": self.option_at_x0})


class BoundValue(NamedTuple):
    """A value of one bounded objective, named by the bound's objective and operator (``best_achievable``)."""

    objective: str
    op: str
    value: float


@dataclass(frozen=True, eq=False)
class ConstrainedResult:
    """Answer of a constrained query (SPEC §5).

    Attributes
    ----------
    status
        ``optimal``, ``optimal_inaccurate`` (answer returned, certified gap above ``tol``) or ``infeasible``.
    value
        Optimal value of ``maximize`` in its own units (the minimum for ``K``); NaN when infeasible.
    objectives
        Achieved ``G, I, K`` at ``mu0`` (of ``policy``; the mixture achieves the same vector).
    mixture
        At most ``len(bounds) + 1`` deterministic policies and their probabilities ("flip a coin at t = 0").
    policy
        The equivalent stationary randomized policy (probabilities over options per decision state).
    dual_bound
        Certified bound on the optimum: an upper bound for ``G``/``I``, a lower bound for ``K``.
    bound
        ``value_error`` = the certified gap ``|dual_bound - value|``.
    achievable
        When infeasible: per bounded objective and operator, in the order of the bounds, the best value any policy
        achieves (max for ``>=``, min for ``<=``); ``best_achievable`` is the same keyed ``"K <="`` etc.
    slack
        When feasible: per bound, in its order, how far the achieved objectives are inside it (``>= 0``; the
        dictionary ``info["bound_slack"]`` of ``to_dict`` is the same keyed by the bound).
    lp_policy
        Method ``lp`` only: the stationary policy of the LP's own occupancy measure (same optimal value; where the
        optimum is not unique its unconstrained objectives may differ from ``objectives``, which are the
        mixture's -- ``info["lp_objectives"]`` holds the LP's).
    """

    status: Status
    T: int
    maximize: str
    bounds: tuple[tuple[str, str, float], ...]
    value: float
    objectives: dict[str, float]
    mixture: tuple[MixtureComponent, ...]
    policy: RandomizedOptionPolicy | None
    dual_bound: float
    bound: Bound
    achievable: tuple[BoundValue, ...]
    method: str
    iterations: int
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)
    lp_policy: RandomizedOptionPolicy | None = None  # method "lp": the stationary policy of the LP's occupancy
    slack: tuple[float, ...] = ()  # per bound when feasible (how far inside it)

    @property
    def best_achievable(self) -> dict[str, float]:
        """``achievable`` keyed ``"K <="`` etc."""
        return {f"{b.objective} {b.op}": b.value for b in self.achievable}

    @property
    def option_at_x0(self) -> dict[str, Any] | None:
        return None if self.policy is None else self.policy.at_initial()

    def to_dict(self) -> dict[str, Any]:
        return jsonable({
            "status": self.status.value, "T": self.T, "maximize": self.maximize,
            "direction": "min" if SENSE[self.maximize] < 0 else "max",
            "bounds": [{"objective": o, "op": op, "value": v} for o, op, v in self.bounds],
            "value": self.value, "objectives": self.objectives,
            "mixture": [c.to_dict() for c in self.mixture],
            "option_at_x0": self.option_at_x0,
            "randomized_states": 0 if self.policy is None else int(self.policy.randomized_states.size),
            "dual_bound": self.dual_bound, "bound": self.bound.to_dict(),
            "best_achievable": self.best_achievable, "method": self.method, "iterations": self.iterations,
            "solve_time": self.solve_time,
            "info": {**{k: v for k, v in self.info.items() if k not in TIMING_KEYS}, **self._slack_by_bound()},
            "timings": {k: v for k, v in self.info.items() if k in TIMING_KEYS},
        })

    def _slack_by_bound(self) -> dict[str, Any]:
        if not self.slack:
            return {}
        return {"bound_slack": {f"{o} {op} {v!r}": s for (o, op, v), s in zip(self.bounds, self.slack, strict=True)}}


def _parse_bounds(bounds: Any) -> tuple[tuple[str, str, float], ...]:
    if bounds is None:
        return ()
    if isinstance(bounds, (str, bytes)) or not isinstance(bounds, Sequence):
        raise InvalidOptionError("/bounds", "a list of (objective, op, value)")
    out = []
    for i, b in enumerate(bounds):
        if isinstance(b, dict):
            unknown = sorted(set(b) - {"objective", "op", "value"})
            if unknown:
                raise InvalidOptionError(f"/bounds/{i}/{unknown[0]}", "unknown field; known: objective, op, value")
            try:
                obj, op, val = b["objective"], b["op"], b["value"]
            except KeyError as exc:
                raise InvalidOptionError(f"/bounds/{i}/{exc.args[0]}", "missing") from None
        else:
            if isinstance(b, (str, bytes)) or not isinstance(b, Sequence) or len(b) != 3:
                raise InvalidOptionError(f"/bounds/{i}", f"a bound is (objective, op, value), got {b!r}")
            obj, op, val = b
        if obj not in OBJECTIVES:
            raise InvalidOptionError(f"/bounds/{i}/objective", f"unknown objective {obj!r}; choose one of "
                                                              f"{list(OBJECTIVES)}")
        if op not in OPS:
            raise InvalidOptionError(f"/bounds/{i}/op", f"unknown operator {op!r}; choose one of {list(OPS)}")
        if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)) \
                or not math.isfinite(float(val)):
            raise InvalidOptionError(f"/bounds/{i}/value", f"must be a finite number, got {val!r}")
        out.append((str(obj), str(op), float(val)))
    return tuple(out)


def _rows(bounds: Sequence[tuple[str, str, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Bounds as rows ``A z >= b`` over ``z = (G, I, K)``."""
    A = np.zeros((len(bounds), 3))
    b = np.zeros(len(bounds))
    for j, (obj, op, val) in enumerate(bounds):
        s = 1.0 if op == ">=" else -1.0
        A[j, OBJECTIVES.index(obj)] = s
        b[j] = s * val
    return A, b


def constrained(om: OptionModel, maximize: str = "G", bounds: Sequence[Any] = (), method: str = "auto",
                tol: float = 1e-6, progress: Progress | None = None) -> ConstrainedResult:
    """Optimise one objective of ``M_T`` subject to bounds on objectives (SPEC §5).

    Parameters
    ----------
    om
        The option model ``M_T``.
    maximize
        ``"G"`` or ``"I"`` (maximised) or ``"K"`` (the information cost: minimised).
    bounds
        ``(objective, op, value)`` triples (or ``{"objective", "op", "value"}`` dicts), ``op`` in ``<=``, ``>=``;
        e.g. ``("K", "<=", 60.0)`` is an information budget.
    method
        ``"lp"``: occupancy LP of ``M_T`` (cvxpy + Clarabel; forms ``P_k^t``, small models only);
        ``"colgen"``: Dantzig–Wolfe column generation over deterministic policies priced by DP;
        ``"auto"``: the LP while the backend registry's rule admits its size (``choose_backend``), else colgen.
    tol
        Relative tolerance of the certified gap (and of the feasibility of the bounds).
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.

    Returns
    -------
    ConstrainedResult
        Status, value, achieved ``G, I, K``, the mixture of at most ``len(bounds) + 1`` deterministic policies and
        the equivalent stationary randomized policy, the certified dual bound.  Infeasible bounds give status
        ``infeasible`` and ``best_achievable`` (never an exception).
    """
    t0 = time.perf_counter()
    if maximize not in OBJECTIVES:
        raise InvalidOptionError("/maximize", f"unknown objective {maximize!r}; choose one of {list(OBJECTIVES)}")
    bnds = _parse_bounds(bounds)
    if method not in METHODS:
        raise InvalidOptionError("/method", f"unknown method {method!r}; choose one of {list(METHODS)}")
    tol = check_tol(tol)
    if method == "auto":
        method = choose_backend("auto", int(om.active.sum()) * om.n_options, constraints=True) or "colgen"
    pricer = Pricer(om, dp_tol=search_dp_tol(tol), progress=progress)
    if method == "lp":
        res = _constrained_lp(pricer, maximize, bnds, tol)
    else:
        res = _constrained_colgen(pricer, maximize, bnds, tol)
    return replace(res, solve_time=time.perf_counter() - t0)

def _extreme_directions(maximize: str, bounds: Sequence[tuple[str, str, float]]) -> list[np.ndarray]:
    dirs: list[np.ndarray] = []
    wanted = [(maximize, SENSE[maximize])] + [(o, 1.0 if op == ">=" else -1.0) for o, op, _ in bounds]
    for obj, s in wanted:
        c = np.zeros(3)
        c[OBJECTIVES.index(obj)] = s
        if not any(np.array_equal(c, d) for d in dirs):
            dirs.append(c)
    return dirs


def _master(Z: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, phase1: bool
            ) -> tuple[str, np.ndarray, np.ndarray, float]:
    """Master LP over the columns (cvxpy + Clarabel): returns (cvxpy status, lambda, row duals y >= 0, value).

    Phase 2: ``max c.Z lambda  s.t.  A Z lambda >= b, sum lambda = 1``.
    Phase 1: ``min sum s  s.t.  A Z lambda + s >= b, sum lambda = 1, s >= 0`` (value = least total violation).
    """
    import cvxpy as cp

    n, r = Z.shape[0], A.shape[0]
    lam = cp.Variable(n, nonneg=True)
    M = A @ Z.T  # (r, n)
    cons: list[Any] = [cp.sum(lam) == 1]
    if phase1:
        s = cp.Variable(r, nonneg=True)
        cons.append(M @ lam + s >= b)
        prob = cp.Problem(cp.Minimize(cp.sum(s)), cons)
    else:
        if r:
            cons.append(M @ lam >= b)
        prob = cp.Problem(cp.Maximize((Z @ c) @ lam), cons)
    try:
        with warnings.catch_warnings():
            # "optimal_inaccurate" on a degenerate master only slows convergence: the Lagrangian bound is valid
            # for any duals y >= 0, and the final mixture is re-solved exactly (_basic_mixture).
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=cp.CLARABEL, **_CLARABEL_MASTER)
    except cp.error.SolverError as exc:
        raise SolverError(f"Clarabel failed on the master LP: {exc}") from exc
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return prob.status, np.zeros(n), np.zeros(r), math.nan
    x = np.maximum(np.asarray(lam.value, dtype=float), 0.0)
    x /= x.sum()
    y = np.maximum(np.asarray(cons[1].dual_value, dtype=float).reshape(r), 0.0) if r else np.zeros(0)
    return prob.status, x, y, float(prob.value)


def _master_simplex(Z: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Phase-2 master by the dual simplex method (HiGHS): (lambda, exact vertex duals y >= 0, value)."""
    from scipy.optimize import linprog

    n, r = Z.shape[0], A.shape[0]
    M = A @ Z.T
    res = linprog(-(Z @ c), A_ub=-M if r else None, b_ub=-b if r else None, A_eq=np.ones((1, n)), b_eq=[1.0],
                  bounds=(0, None), method="highs-ds")
    if res.status != 0:
        raise SolverError(f"HiGHS failed on the master LP: {res.message}")
    # scipy's marginals are d(objective)/d(b_ub) of the minimisation: y = -marginals for the rows M lam >= b
    y = np.maximum(-np.asarray(res.ineqlin.marginals, dtype=float), 0.0) if r else np.zeros(0)
    return np.maximum(res.x, 0.0), y, float(-res.fun)


def _basic_mixture(Z: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, scale: float) -> np.ndarray:
    """A basic optimal solution of the final master (at most ``rows + 1`` columns), polished.

    Dual simplex (HiGHS) gives the vertex; then the support weights are re-solved from the tight rows, so an
    active budget holds to rounding error rather than to the simplex's feasibility tolerance.
    """
    from scipy.optimize import linprog

    n, r = Z.shape[0], A.shape[0]
    M = A @ Z.T
    res = linprog(-(Z @ c), A_ub=-M if r else None, b_ub=-b if r else None, A_eq=np.ones((1, n)), b_eq=[1.0],
                  bounds=(0, None), method="highs-ds")
    if res.status != 0:
        raise SolverError(f"HiGHS failed on the final master LP: {res.message}")
    lam = np.maximum(res.x, 0.0)
    supp = np.flatnonzero(lam > 1e-12)
    tight = np.flatnonzero(M @ lam - b <= 1e-7 * scale) if r else np.zeros(0, dtype=int)
    E = np.vstack([np.ones((1, supp.size)), M[np.ix_(tight, supp)]])
    rhs = np.concatenate([[1.0], b[tight]])
    sol, *_ = np.linalg.lstsq(E, rhs, rcond=None)
    cand = np.zeros(n)
    cand[supp] = sol
    if (cand >= -1e-12).all() and np.abs(E @ sol - rhs).max() <= 1e-9 * scale \
            and (not r or (M @ np.maximum(cand, 0) - b).min() >= -1e-9 * scale):
        lam = np.maximum(cand, 0.0)
    return lam / lam.sum()


def _best_achievable(pricer: Pricer, bounds: Sequence[tuple[str, str, float]]) -> tuple[BoundValue, ...]:
    """Per bounded objective and operator, its best value over all policies (max for ``>=``, min for ``<=``)."""
    out: dict[tuple[str, str], float] = {}
    for obj, op, _ in bounds:
        j = OBJECTIVES.index(obj)
        s = 1.0 if op == ">=" else -1.0
        c = np.zeros(3)
        c[j] = s
        warm = [int(np.argmax(pricer.Z() @ c))] if pricer.columns else []
        i, ub, _ = pricer.solve(c, warm)
        out[(obj, op)] = float(pricer.columns[i].z[j])
    return tuple(BoundValue(o, op, v) for (o, op), v in out.items())


def _infeasible(pricer: Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], method: str,
                iterations: int, info: dict[str, Any]) -> ConstrainedResult:
    best = _best_achievable(pricer, bounds)
    nan3 = {k: math.nan for k in OBJECTIVES}
    info = dict(info)
    info.update(dp_solves=pricer.solves, columns=len(pricer.columns))
    return ConstrainedResult(Status.INFEASIBLE, pricer.om.T, maximize, tuple(bounds), math.nan, nan3, (), None,
                             math.nan, Bound("lagrangian", math.nan, {}), best, method, iterations, 0.0, info)


def value_error_of(c: np.ndarray, eval_error: float) -> float:
    """Bound on the error of ``c . z`` when each of ``G, I, F`` at ``mu0`` is known to ``eval_error``
    (``K = F - I`` carries twice that)."""
    return float(eval_error) * float(abs(c[0]) + abs(c[1]) + 2.0 * abs(c[2]))


def _colgen_certificate(pricer: Pricer, c: np.ndarray, lam: np.ndarray, gap: float) -> tuple[float, float]:
    """Column generation's certificate of a mixture ``lam`` over the columns: its Lagrangian ``gap`` plus the
    error of its value, known to its columns' evaluation error (sup norm over G, I, F; ``K = F - I`` doubles it),
    so a gap below that error proves nothing.  Returns ``(certificate, evaluation error)``; the one rule of the
    loop's stopping test and of the answer's bound."""
    evals = max((pricer.columns[int(i)].eval_bound for i in np.flatnonzero(np.asarray(lam) > 0)), default=0.0)
    return gap + value_error_of(c, evals), evals


def _constrained_colgen(pricer: Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], tol: float,
                        init_weights: Sequence[np.ndarray] = (), method: str = "colgen") -> ConstrainedResult:
    """Dantzig–Wolfe decomposition: master LP over policy vectors, DP pricing, Lagrangian bound."""
    A, b = _rows(bounds)
    sense = SENSE[maximize]
    c = np.zeros(3)
    c[OBJECTIVES.index(maximize)] = sense
    for k, d in enumerate(list(_extreme_directions(maximize, bounds)) + list(init_weights)):
        check_progress(pricer.progress, 0.05 * k, "initial columns")
        warm = [int(np.argmax(pricer.Z() @ d))] if pricer.columns else []
        pricer.solve(d, warm)
    scale = max(1.0, float(np.abs(pricer.Z()).max()), float(np.abs(b).max(initial=0.0)))
    feas_tol = tol * scale
    it = 0
    info: dict[str, Any] = {}
    # ---- phase 1: find a feasible mixture, or certify that none exists
    phase1_iters = 0
    if len(bounds):
        while True:
            it += 1
            phase1_iters += 1
            st, lam, y, viol = _master(pricer.Z(), c, A, b, phase1=True)
            if math.isnan(viol):
                raise SolverError(f"phase-1 master LP: {st}")
            if viol <= feas_tol:
                break
            w = A.T @ y
            Zc = pricer.Z() @ w
            i, ub, new = pricer.solve(w, [int(np.argmax(Zc))])
            lower = float(y @ b) - ub  # any policy violates the bounds by at least this much (weak duality)
            check_progress(pricer.progress, min(0.5, 0.1 + 0.02 * it), f"phase 1: violation {viol:.3g}")
            if lower > feas_tol or not new or pricer.columns[i].z @ w <= Zc.max() + 1e-12 * scale \
                    or it >= MAX_COLGEN_ITERATIONS:
                info.update(min_violation=viol, violation_lower_bound=lower, phase1_iterations=phase1_iters)
                return _infeasible(pricer, maximize, bounds, method, it, info)
    # ---- phase 2: column generation with the Lagrangian bound
    best_ub = math.inf
    value = math.nan
    status = Status.OPTIMAL
    simplex_duals = False
    while True:
        it += 1
        if simplex_duals:
            lam, y, value = _master_simplex(pricer.Z(), c, A, b)
        else:
            st, lam, y, value = _master(pricer.Z(), c, A, b, phase1=False)
            if math.isnan(value):
                raise SolverError(f"phase-2 master LP: {st}")
        w = c + A.T @ y
        Zw = pricer.Z() @ w
        i, ub, new = pricer.solve(w, list(np.argsort(-Zw)[:2]))
        best_ub = min(best_ub, ub - float(y @ b))
        gap = best_ub - value
        check_progress(pricer.progress, min(0.95, 0.5 + 0.02 * it), f"column generation: gap {gap:.3g}")
        if _colgen_certificate(pricer, c, lam, gap)[0] <= tol * max(1.0, abs(value)):  # as the answer's below
            break
        if not new or pricer.columns[i].z @ w <= Zw.max() + 1e-13 * scale:
            if not simplex_duals and len(bounds):
                # Stalled on the interior-point duals (near-degenerate master): retry with the exact vertex
                # duals of the simplex method before concluding that only DP accuracy limits the gap.
                simplex_duals = True
                continue
            status = Status.INACCURATE  # the pricing cannot improve: DP accuracy limits the certificate
            break
        if it >= MAX_COLGEN_ITERATIONS:
            status = Status.MAX_ITERATIONS
            break
    Z = pricer.Z()
    lam = _basic_mixture(Z, c, A, b, scale)
    supp = np.flatnonzero(lam > 0)
    z = lam @ Z
    value = float(c @ z)
    gap = max(0.0, best_ub - value)
    certified, evals = _colgen_certificate(pricer, c, lam, gap)
    status = certify(status, certified, tol, max(1.0, abs(value)))
    mixture = tuple(MixtureComponent(float(lam[i]), objective_dict(Z[i]), pricer.policy(int(i))) for i in supp)
    policy = mix_policies(pricer.om, [pricer.columns[int(i)].choice for i in supp], lam[supp])
    info.update(dp_solves=pricer.solves, dp_sweeps=pricer.sweeps, columns=len(pricer.columns),
                dp_inaccurate_solves=pricer.dp_inaccurate,
                phase1_iterations=phase1_iters, dp_time=pricer.dp_time, evaluation_time=pricer.eval_time)
    slack = tuple(float(z[OBJECTIVES.index(o)] - v) * (1 if op == ">=" else -1) for o, op, v in bounds)
    bound = Bound("lagrangian", certified, {"gap": gap, "evaluation_error": evals})
    return ConstrainedResult(status, pricer.om.T, maximize, tuple(bounds), sense * value, objective_dict(z), mixture,
                             policy, sense * best_ub, bound, (), method, it, 0.0, info, slack=slack)


def _constrained_lp(pricer: Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], tol: float
                    ) -> ConstrainedResult:
    """The occupancy LP of ``M_T`` with the bounds as extra rows; the mixture from colgen seeded by its duals."""
    om = pricer.om
    check_progress(pricer.progress, 0.0, "building the occupancy LP")
    D, active = option_transitions(om)  # CSR chains from the joint matrices when the DP uses the factors
    n_opt = om.n_options
    S = om.model.n_states
    R = {"G": om.RG.reshape(n_opt, S)[:, active], "I": om.RI.reshape(n_opt, S)[:, active],
         "K": (om.RF - om.RI).reshape(n_opt, S)[:, active]}
    sense = SENSE[maximize]
    A, b = _rows(bounds)
    extra: list[tuple[np.ndarray, float]] = []
    for j in range(len(bounds)):
        row = np.zeros_like(R[maximize])
        for k, name in enumerate(OBJECTIVES):
            row = row + A[j, k] * R[name]
        extra.append((row, float(b[j])))
    check_progress(pricer.progress, 0.1, "solving the occupancy LP (Clarabel)")
    sol = solve_occupancy_lp(D, sense * R[maximize], om.model.mu0[active], extra=extra, tol=tol)
    if sol.status is Status.INFEASIBLE:
        return _infeasible(pricer, maximize, bounds, "lp", sol.iterations, {"lp_time": sol.solve_time})
    if not sol.status.ok:
        raise SolverError(f"occupancy LP: {sol.status.value}")
    rho = sol.rho  # (n_opt, n_active)
    z = np.array([float((R[name] * rho).sum()) for name in OBJECTIVES])
    # The mixture of deterministic policies: column generation started from the LP's Lagrange multipliers.
    c = np.zeros(3)
    c[OBJECTIVES.index(maximize)] = sense
    w_lp = c + A.T @ sol.duals if len(bounds) else c
    cg = _constrained_colgen(pricer, maximize, bounds, tol, init_weights=[w_lp], method="lp")
    if cg.status is Status.INFEASIBLE:  # the LP said feasible: within tolerance of the boundary
        return cg
    full = np.zeros((S, n_opt))
    full[active] = rho.T
    fallback = cg.mixture[int(np.argmax([m.probability for m in cg.mixture]))].policy.choice
    lp_policy = _policy_from_occupancy(om, full, fallback)
    # Certified gap from the LP's own duals (weak duality: dual objective alpha.V - sum_j y_j lo_j).
    lp_gap = float(sol.residuals["gap"])
    # The reported answer is the mixture's (so value, objectives, mixture and policy agree exactly, also in the
    # objectives the optimum leaves free); the LP certifies it and keeps its own policy as ``lp_policy``.
    ub = min(sol.value + lp_gap, sense * cg.dual_bound)  # in the maximisation orientation
    value = cg.value
    gap = max(0.0, ub - sense * value)
    res = dict(sol.residuals)
    evals = float(cg.bound.residuals.get("evaluation_error", 0.0))
    res.update(gap=gap, lp_gap=lp_gap, colgen_gap=cg.bound.residuals.get("gap", math.nan), evaluation_error=evals)
    gap += value_error_of(c, evals)  # the mixture's value is known to its evaluation error (as in colgen)
    worst = max(gap, float(res.get("primal_residual", 0.0)), float(res.get("dual_residual", 0.0)))
    status = certify(Status.OPTIMAL, worst, tol, max(1.0, abs(value)))
    info = dict(cg.info)
    info.update(lp_time=sol.solve_time, lp_iterations=sol.iterations, lp_variables=int(rho.size),
                lp_value=sense * float(sol.value), lp_objectives=objective_dict(z),
                mixture_vs_lp=float(np.abs(np.array([cg.objectives[k] for k in OBJECTIVES]) - z).max()))
    return ConstrainedResult(status, om.T, maximize, tuple(bounds), value, dict(cg.objectives), cg.mixture,
                             cg.policy, sense * ub, Bound("lp-gap", gap, res), (), "lp", sol.iterations, 0.0, info,
                             lp_policy=lp_policy, slack=cg.slack)




__all__ = ["BoundValue", "ConstrainedResult", "MixtureComponent", "constrained", "mix_policies"]
