"""Multi-objective queries on ``M_T`` (SPEC §5): constrained optima, exact Pareto fronts, the paper's weight grid.

Everything here works on the objective vectors ``z = (G, I, K)`` at ``mu0`` of policies of ``M_T``.  The
achievable set over randomized stationary policies is the convex hull of the vectors of the *deterministic*
stationary policies (they are the vertices of the occupancy polytope), and a linear functional ``c . z`` is
maximised by one weighted dynamic-programming solve: ``c_G G + c_I I + c_K K`` is the weighted reward
``(c_G, c_I - c_K, c_K)`` over ``(R^G, R^I, R^F)`` because ``K = F - I``.  So

- **constrained** is an LP over that hull: either the occupancy LP of ``M_T`` itself (``method="lp"``), or
  Dantzig–Wolfe column generation (``method="colgen"``): a master LP over the vectors of the deterministic policies
  found so far, whose duals price the next DP solve; the Lagrangian bound certifies the gap.
- **pareto** is the upper-right boundary of the hull: dichotomic (Aneja–Nair) search for two objectives and
  optimistic linear support for three, both with the outer approximation that certifies the error.

Directions: ``G`` and ``I`` are maximised, ``K`` is minimised.  Pareto weights are over the chosen objectives in
their direction (the weight of ``K`` multiplies ``-K``), normalised to sum to 1.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, TypeVar

import numpy as np

from ..attention.options import OptionModel
from ..backends import choose_backend, get_backend
from ..backends.base import Progress, check_progress
from ..backends.dp import occupancy_options, optimal_options
from ..backends.lp import option_transitions, solve_occupancy_lp
from ..common.checks import certify, check_task_weights, check_tol
from ..common.errors import InvalidOptionError, SolverError
from ..common.results import Bound, Status, jsonable
from ..run.executor import (
    Executor,
    LocalExecutor,
    PricedColumn,
    PriceJob,
    price,
    price_block_size,
    price_occupancy_tol,
    price_weights,
)
from .evaluation import OBJECTIVES, OCCUPANCY_TOL, gif_weights
from .policy import OptionPolicy, RandomizedOptionPolicy
from .weighted import option_backend, solve_weighted, sublinear_start, sublinear_weights

SENSE: dict[str, float] = {"G": 1.0, "I": 1.0, "K": -1.0}  # +1 maximised, -1 minimised
OPS: tuple[str, ...] = ("<=", ">=")
METHODS: tuple[str, ...] = ("auto", "lp", "colgen")
PARETO_METHODS: tuple[str, ...] = ("auto", "dichotomic", "ols")
MAX_COLGEN_ITERATIONS = 500
DP_SHARE = 1e-3  # a search's weighted DP solves are certified to this share of its relative tolerance ...
DP_TOL_MAX = 1e-9  # ... and never coarser than this (search_dp_tol)
EVAL_SHARE = 1e-3  # a Pareto search's vertices' evaluation errors are budgeted to this share of its tolerance
PROB_EPS = 1e-10  # occupancy shares below this are LP noise, not randomisation

# Wall-clock entries of ``info``: reported under ``timings`` by ``to_dict`` (they differ between runs).
_T = TypeVar("_T")
_TIMING_KEYS = frozenset({"dp_time", "evaluation_time", "time_per_solve", "lp_time"})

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


# ============================================================================================ pricing
@dataclass(frozen=True, eq=False)
class _Column:
    """A deterministic policy of ``M_T`` with its exact objective vector ``z = (G, I, K)`` at ``mu0``, and the
    weight ``c`` of a solve it is optimal for with that solve's value ``V ~ V*(c)`` (float32: starts only)."""

    choice: np.ndarray
    z: np.ndarray  # (3,)
    eval_bound: float  # each of G, I, F at mu0 is known to this (PricedColumn.eval_bound)
    c: np.ndarray  # (3,)
    V: np.ndarray  # (S,) float32
    bound: float  # ||V*(c) - V||_inf <= bound (that solve's certificate; V before its rounding to float32)


class _Pricer:
    """Weighted DP solves of ``M_T`` for any linear functional of ``(G, I, K)``, with warm starts and a cache."""

    def __init__(self, om: OptionModel, dp_tol: float, progress: Progress | None = None) -> None:
        self.om, self.dp_tol, self.progress = om, dp_tol, progress
        self.occ_tol = price_occupancy_tol(dp_tol)  # l1 accuracy of new policies' occupancies (fit_evaluation)
        self.columns: list[_Column] = []
        self._index: dict[bytes, int] = {}  # choice bytes -> column
        self.solves = 0
        self.sweeps = 0
        self.dp_time = 0.0
        self.eval_time = 0.0
        self.dp_inaccurate = 0
        self.bounded = 0  # weights answered by a ceiling's proof alone (PricedColumn.bounded)
        self.last: tuple[np.ndarray, np.ndarray, float] = (np.zeros(3), np.zeros(om.model.n_states), 0.0)

    def start(self, c: np.ndarray, warm: Sequence[int]) -> np.ndarray | None:
        """The start of value iteration for ``c`` from the columns ``warm`` (``weighted.sublinear_start`` of
        their weights and values)."""
        cols = [self.columns[i] for i in dict.fromkeys(warm)]
        return sublinear_start([col.c for col in cols], [col.V for col in cols], c)

    def upper_start(self, c: np.ndarray, warm: Sequence[int]) -> np.ndarray | None:
        """A certified upper bound of ``V*(c)`` from the columns ``warm``, or ``None``: ``start``'s combination with
        each column's certificate, its float32 rounding and the distance from ``c`` to the combined weight
        (``|V*(c) - V*(c')| <= sum_j |c_j - c'_j| max |z_j|``) added."""
        cols = [self.columns[i] for i in dict.fromkeys(warm)]
        lam = sublinear_weights([col.c for col in cols], c)
        if lam is None:
            return None
        C = np.array([col.c for col in cols])
        U = np.full(self.om.model.n_states, float(np.abs(c - lam @ C) @ self._zmax))
        for lk, col in zip(lam, cols, strict=True):
            if lk > 0:
                V = col.V.astype(float)
                U += lk * (V + 2.0 ** -23 * np.abs(V) + col.bound)
        return U

    @cached_property
    def _reward_max(self) -> np.ndarray:
        """The largest option reward ``|R^G|``, ``|R^I|``, ``|R^F|`` over options and states."""
        om = self.om
        return np.array([float(np.abs(A).max(initial=0.0)) for A in (om.RG, om.RI, om.RF)])

    @cached_property
    def _zmax(self) -> np.ndarray:
        """Bounds of ``|G|``, ``|I|``, ``|K|`` per state over every policy (largest option reward / (1 - gamma))."""
        rg, ri, rf = self._reward_max
        return np.array([rg, ri, rf + ri]) / (1.0 - self.om.gamma)

    @property
    def _rmax(self) -> float:
        """The largest of ``_reward_max``: a column's ``eval_bound`` is at most its occupancy's l1 error times this
        (``evaluation.occupancy_objectives``)."""
        return float(self._reward_max.max())

    def evaluation_error(self) -> float:
        """The largest ``eval_bound`` of the columns found so far."""
        return max((col.eval_bound for col in self.columns), default=0.0)

    def fit_evaluation(self, tol_abs: float) -> float:
        """Budget a search's absolute tolerance between its gaps and its points' evaluation errors (the one rule):
        the occupancies of the policies found from now on are made accurate enough that twice their evaluation
        error (``K = F - I``) stays within ``EVAL_SHARE`` of ``tol_abs`` (never finer than ``OCCUPANCY_TOL``; the
        extremes, evaluated before the scale was known, may have a larger one), and the returned gap tolerance is
        what is left after the largest of them: a front whose gaps are all within it is certified within
        ``tol_abs``.  (A segment whose new point improves on it by less than the gap tolerance is closed with the
        DP's certified bound, which may exceed it by that solve's DP accuracy, ``search_dp_tol``: the certificate
        then reports it.)"""
        if self._rmax > 0:
            self.occ_tol = min(self.occ_tol, max(OCCUPANCY_TOL, EVAL_SHARE * tol_abs / (2.0 * self._rmax)))
        worst = max(self.occ_tol * self._rmax, self.evaluation_error())  # of the columns so far and to come
        return max(0.5 * tol_abs, tol_abs - 2.0 * worst)

    def solve(self, c: np.ndarray, warm: Sequence[int] = ()) -> tuple[int, float, bool]:
        """Maximise ``c . z``: returns (column index, certified upper bound on ``max c . z``, new column?)."""
        job = PriceJob(c, self.start(c, warm), tuple(self.columns[i].choice for i in warm))
        p = price(self.om, self.dp_tol, [job], occ_tol=self.occ_tol)[0]
        return self.record(c, warm, p)

    def lexicographic(self, c2: np.ndarray, col: int) -> tuple[int, bool]:
        """Among the policies optimal for the last solve's ``c`` (column ``col`` is one), one maximising ``c2``.

        The DP runs on the sub-MDP of the options tied for ``c`` (``optimal_options``); returns (column, new?).
        With ``c2 > 0`` on the objectives ``c`` leaves free, no achievable point weakly dominates the answer.
        The answer is optimal for ``c`` too, so its column keeps ``c`` and that solve's value as its start.
        """
        c, V, bound = self.last
        allowed = optimal_options(self.om, gif_weights(c), V, bound)
        p = price(self.om, self.dp_tol, [PriceJob(c2, self.start(c2, [col]), (self.columns[col].choice,))],
                  allowed=allowed, occ_tol=self.occ_tol)[0]
        i, _, new = self.record(c, [col], replace(p, V=V, dp_bound=bound), lexicographic=True)
        return i, new

    def record(self, c: np.ndarray, warm: Sequence[int], p: PricedColumn, lexicographic: bool = False
               ) -> tuple[int, float, bool]:
        """A priced weight into the pricer (the one place: counts, certificate checks, the column cache):
        (column index, upper bound on ``max c . z``, new column?); a ``bounded`` answer has no column (-1)."""
        self.solves += 1
        self.sweeps += int(p.iterations)
        self.dp_time += p.dp_s
        self.eval_time += p.eval_s
        if p.bounded:
            self.bounded += 1
            return -1, p.ub, False
        if not p.status.ok:
            raise SolverError(f"weighted DP solve failed ({p.status.value}) for weights {gif_weights(c)}")
        if p.status is Status.INACCURATE:  # the certificate below uses the DP's own bound either way
            self.dp_inaccurate += 1
        if not lexicographic:
            self.last = (np.array(c, dtype=float), p.V, p.dp_bound)
        key = p.choice.tobytes()
        i = warm[p.known] if p.known >= 0 else self._index.get(key, -1)
        new = i < 0
        if new:
            self.columns.append(_Column(p.choice.copy(), np.asarray(p.z, dtype=float), p.eval_bound,
                                        np.array(c, dtype=float), p.V.astype(np.float32), p.dp_bound))
            i = self._index[key] = len(self.columns) - 1
        return i, max(p.ub, float(np.asarray(c, dtype=float) @ self.columns[i].z)), new

    def Z(self, idx: Sequence[int] | None = None) -> np.ndarray:
        cols = self.columns if idx is None else [self.columns[i] for i in idx]
        return np.array([col.z for col in cols]).reshape(-1, 3)

    def policy(self, i: int) -> OptionPolicy:
        return OptionPolicy(self.om.model, tuple(self.om.option_labels()), self.columns[i].choice)


def _as_dict(z: np.ndarray) -> dict[str, float]:
    return {name: float(z[j]) for j, name in enumerate(OBJECTIVES)}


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
    best_achievable
        When infeasible: per bounded objective (key ``"K <="`` etc.) the best value any policy achieves (max for
        ``>=``, min for ``<=``).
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
    best_achievable: dict[str, float]
    method: str
    iterations: int
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)
    lp_policy: RandomizedOptionPolicy | None = None  # method "lp": the stationary policy of the LP's occupancy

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
            "info": {k: v for k, v in self.info.items() if k not in _TIMING_KEYS},
            "timings": {k: v for k, v in self.info.items() if k in _TIMING_KEYS},
        })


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
    pricer = _Pricer(om, dp_tol=search_dp_tol(tol), progress=progress)
    if method == "lp":
        res = _constrained_lp(pricer, maximize, bnds, tol)
    else:
        res = _constrained_colgen(pricer, maximize, bnds, tol)
    return replace(res, solve_time=time.perf_counter() - t0)


def search_dp_tol(tol: float) -> float:
    """The relative accuracy of a search's weighted DP solves (Pareto, column generation): ``DP_SHARE`` of the
    search's own tolerance, never coarser than ``DP_TOL_MAX`` (the one rule)."""
    return min(DP_TOL_MAX, tol * DP_SHARE)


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


def _best_achievable(pricer: _Pricer, bounds: Sequence[tuple[str, str, float]]) -> dict[str, float]:
    """Per bounded objective, its best value over all policies (max for ``>=``, min for ``<=``)."""
    out: dict[str, float] = {}
    for obj, op, _ in bounds:
        j = OBJECTIVES.index(obj)
        s = 1.0 if op == ">=" else -1.0
        c = np.zeros(3)
        c[j] = s
        warm = [int(np.argmax(pricer.Z() @ c))] if pricer.columns else []
        i, ub, _ = pricer.solve(c, warm)
        key = f"{obj} {op}"
        out[key] = float(pricer.columns[i].z[j])
    return out


def _infeasible(pricer: _Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], method: str,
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


def _colgen_certificate(pricer: _Pricer, c: np.ndarray, lam: np.ndarray, gap: float) -> tuple[float, float]:
    """Column generation's certificate of a mixture ``lam`` over the columns: its Lagrangian ``gap`` plus the
    error of its value, known to its columns' evaluation error (sup norm over G, I, F; ``K = F - I`` doubles it),
    so a gap below that error proves nothing.  Returns ``(certificate, evaluation error)``; the one rule of the
    loop's stopping test and of the answer's bound."""
    evals = max((pricer.columns[int(i)].eval_bound for i in np.flatnonzero(np.asarray(lam) > 0)), default=0.0)
    return gap + value_error_of(c, evals), evals


def _constrained_colgen(pricer: _Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], tol: float,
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
    mixture = tuple(MixtureComponent(float(lam[i]), _as_dict(Z[i]), pricer.policy(int(i))) for i in supp)
    policy = mix_policies(pricer.om, [pricer.columns[int(i)].choice for i in supp], lam[supp])
    info.update(dp_solves=pricer.solves, dp_sweeps=pricer.sweeps, columns=len(pricer.columns),
                dp_inaccurate_solves=pricer.dp_inaccurate,
                phase1_iterations=phase1_iters, dp_time=pricer.dp_time, evaluation_time=pricer.eval_time,
                bound_slack={f"{o} {op} {v!r}": float(z[OBJECTIVES.index(o)] - v) * (1 if op == ">=" else -1)
                             for o, op, v in bounds})
    bound = Bound("lagrangian", certified, {"gap": gap, "evaluation_error": evals})
    return ConstrainedResult(status, pricer.om.T, maximize, tuple(bounds), sense * value, _as_dict(z), mixture,
                             policy, sense * best_ub, bound, {}, method, it, 0.0, info)


def _constrained_lp(pricer: _Pricer, maximize: str, bounds: Sequence[tuple[str, str, float]], tol: float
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
    extra = [(sum(A[j, k] * R[name] for k, name in enumerate(OBJECTIVES)), float(b[j])) for j in range(len(bounds))]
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
                lp_value=sense * float(sol.value), lp_objectives=_as_dict(z),
                mixture_vs_lp=float(np.abs(np.array([cg.objectives[k] for k in OBJECTIVES]) - z).max()))
    return ConstrainedResult(status, om.T, maximize, tuple(bounds), value, dict(cg.objectives), cg.mixture,
                             cg.policy, sense * ub, Bound("lp-gap", gap, res), {}, "lp", sol.iterations, 0.0, info,
                             lp_policy=lp_policy)


# ============================================================================================ Pareto
@dataclass(frozen=True, eq=False)
class ParetoVertex:
    """One vertex of the Pareto boundary: its exact objective vector, deterministic policy and weight region."""

    objectives: dict[str, float]  # G, I, K at mu0
    point: tuple[float, ...]  # the chosen objectives, in their own units
    policy: OptionPolicy
    weight_region: tuple[tuple[float, ...], ...]  # vertices of the set of weights selecting this vertex
    weight_interval: tuple[float, float] | None  # two objectives: [lo, hi] of the first objective's weight

    @property
    def option_at_x0(self) -> dict[str, Any]:
        return self.policy.at_initial()

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"objectives": self.objectives, "point": list(self.point),
                         "weight_interval": None if self.weight_interval is None else list(self.weight_interval),
                         "weight_region": [list(w) for w in self.weight_region],
                         "option_at_x0": self.option_at_x0})


@dataclass(frozen=True)
class ParetoFace:
    """Vertices tied at one corner weight: every mixture of them lies on the front (a segment for 2 objectives)."""

    weight: tuple[float, ...]
    vertices: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"weight": list(self.weight), "vertices": list(self.vertices)})


@dataclass(frozen=True, eq=False)
class ParetoResult:
    """The exact Pareto front of ``M_T`` for the chosen objectives (SPEC §5).

    ``vertices`` are ordered by the first objective, best first (two objectives: from the first objective's
    optimum to the second's).  ``outer`` holds every solved weight ``w`` with the certified bound
    ``w . z <= offset`` for every achievable ``z`` (in the objectives' directions): the outer approximation.
    ``error`` is the certified largest weighted distance between the reported front and the true one.
    """

    status: Status
    T: int
    objectives: tuple[str, ...]
    directions: tuple[str, ...]
    vertices: tuple[ParetoVertex, ...]
    faces: tuple[ParetoFace, ...]
    outer: tuple[tuple[tuple[float, ...], float], ...]
    error: float
    relative_error: float
    tol: float
    method: str
    n_solves: int
    iterations: int
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def points(self) -> np.ndarray:
        """Vertices as an array ``(n, len(objectives))`` in the objectives' own units."""
        return np.array([v.point for v in self.vertices]).reshape(-1, len(self.objectives))

    def to_dict(self) -> dict[str, Any]:
        n = len(self.vertices)
        return jsonable({
            "status": self.status.value, "T": self.T, "objectives": list(self.objectives),
            "directions": list(self.directions), "n_vertices": n,
            "vertices": [v.to_dict() for v in self.vertices], "faces": [f.to_dict() for f in self.faces],
            "outer": [{"weight": list(w), "offset": off} for w, off in self.outer],
            "error": self.error, "relative_error": self.relative_error, "tol": self.tol, "method": self.method,
            "n_solves": self.n_solves, "iterations": self.iterations, "solve_time": self.solve_time,
            "info": {k: v for k, v in self.info.items() if k not in _TIMING_KEYS},
            "timings": {"solve_time": self.solve_time, "time_per_vertex": self.solve_time / n if n else None,
                        **{k: v for k, v in self.info.items() if k in _TIMING_KEYS}}})


def _parse_objectives(objectives: Any) -> tuple[str, ...]:
    if isinstance(objectives, (str, bytes)) or not isinstance(objectives, Sequence):
        raise InvalidOptionError("/objectives", "a list of 2 or 3 of 'G', 'I', 'K'")
    objs = tuple(objectives)
    for i, o in enumerate(objs):
        if o not in OBJECTIVES:
            raise InvalidOptionError(f"/objectives/{i}", f"unknown objective {o!r}; choose from {list(OBJECTIVES)}")
    if len(set(objs)) != len(objs):
        raise InvalidOptionError("/objectives", "objectives must be distinct")
    if not 2 <= len(objs) <= 3:
        raise InvalidOptionError("/objectives", f"2 or 3 objectives (of G, I, K), got {len(objs)}")
    return objs


class _Front:
    """Shared state of the Pareto searches: points in the maximisation orientation, solved halfspaces."""

    def __init__(self, pricer: _Pricer, objectives: tuple[str, ...], executor: Executor | None = None,
                 om_handle: Any = None) -> None:
        self.pricer = pricer
        self.executor = executor
        self.om_handle = om_handle  # executor.share(M_T), once per search
        self.idx = [OBJECTIVES.index(o) for o in objectives]
        self.sign = np.array([SENSE[o] for o in objectives])
        self.d = len(objectives)
        self.points: list[int] = []  # column indices kept as points
        self.halfspaces: list[tuple[np.ndarray, float]] = []  # (w, UB): w . zz <= UB for all achievable zz
        self._env: tuple[int, np.ndarray, np.ndarray] | None = None

    def zz(self, col: int) -> np.ndarray:
        return self.pricer.columns[col].z[self.idx] * self.sign

    def c_of(self, w: np.ndarray) -> np.ndarray:
        c = np.zeros(3)
        c[self.idx] = w * self.sign
        return c

    def solve(self, w: np.ndarray, warm: Sequence[int]) -> tuple[int, float]:
        """The point maximising ``w . zz`` and the bound ``UB >= max w . zz`` (kept as a halfspace).

        Where ``w`` leaves objectives free (zero weights, e.g. at each objective's own optimum) the point is
        refined lexicographically: among the optimal policies for ``w``, one maximising the sum of the free
        objectives, so that no achievable point weakly dominates it (a front holds non-dominated points only).
        """
        col, ub, _ = self.pricer.solve(self.c_of(w), warm)
        self.halfspaces.append((w.copy(), ub))
        free = w <= 0.0
        if free.any() and not free.all():
            col, _ = self.pricer.lexicographic(self.c_of(free.astype(float)), col)
        return col, ub

    def solve_round(self, ws: Sequence[np.ndarray], warms: Sequence[Sequence[int]], fraction: float,
                    message: str, ceilings: Sequence[float] | None = None) -> list[tuple[int, float]]:
        """``solve`` for every weight of a round, the strictly positive ones priced at once on the executor in
        blocks (``solver.run.executor.price_weights``); a weight with a zero component (its point refined
        lexicographically) is solved here, after them.  The answers, the columns and the halfspaces they add
        are taken in the order of ``ws``: the same whatever the executor and whatever order its tasks finish in.

        ``ceilings[k]``: the search only needs to know whether ``max w . zz`` exceeds it; a weight whose warm
        columns give a certified upper start may then be answered by a bound alone (column -1, ``price``).
        """
        pr = self.pricer
        par = [k for k, w in enumerate(ws) if (w > 0.0).all()]
        out: dict[int, tuple[int, float]] = {}
        if par:
            cs = [self.c_of(ws[k]) for k in par]
            caps: list[float | None] = [None] * len(par)
            starts = []
            for n, (k, c) in enumerate(zip(par, cs, strict=True)):
                upper = pr.upper_start(c, warms[k]) if ceilings is not None else None
                if upper is not None:
                    caps[n] = ceilings[k] if ceilings is not None else None
                starts.append(upper if upper is not None else pr.start(c, warms[k]))
            known = [[pr.columns[i].choice for i in warms[k]] for k in par]
            assert self.executor is not None

            def tick(done: int, total: int) -> None:
                check_progress(pr.progress, fraction, f"{message}: {done} of {total} weights priced")

            priced = price_weights(self.executor, self.om_handle, cs, pr.dp_tol, starts, known,
                                   block=price_block_size(pr.om, len(cs), self.executor.parallelism),
                                   progress=None if pr.progress is None else tick,
                                   ceilings=caps, occ_tol=pr.occ_tol)
            for k, c, p in zip(par, cs, priced, strict=True):
                col, ub, _ = pr.record(c, warms[k], p)
                self.halfspaces.append((ws[k].copy(), ub))
                out[k] = (col, ub)
        for k, w in enumerate(ws):
            if k not in out:
                out[k] = self.solve(w, warms[k])
        return [out[k] for k in range(len(ws))]

    def ZZ(self, cols: Sequence[int] | None = None) -> np.ndarray:
        cols = self.points if cols is None else cols
        return np.array([self.zz(c) for c in cols]).reshape(-1, self.d)

    def outer_bound(self, w: np.ndarray) -> float:
        """``max w . zz`` over the outer approximation ``{zz : w_i . zz <= UB_i}`` (bounded once the simplex
        vertices are solved).

        Its LP dual is ``min sum_i lambda_i UB_i`` over ``lambda >= 0`` with ``sum_i lambda_i w_i = w`` (so
        ``sum lambda = 1``: every weight is on the simplex).  For two objectives that is the lower convex
        envelope of the points ``(w_i[0], UB_i)`` at ``w[0]``, computed exactly; for three, an LP (HiGHS, tight
        tolerances).
        """
        if self.d == 2:
            hx, hy = self._envelope()
            return float(np.interp(w[0], hx, hy))
        from scipy.optimize import linprog

        W = np.array([h[0] for h in self.halfspaces])
        u = np.array([h[1] for h in self.halfspaces])
        res = linprog(-w, A_ub=W, b_ub=u, bounds=[(None, None)] * self.d, method="highs",
                      options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
        return float(-res.fun) if res.status == 0 else math.inf

    def _envelope(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower convex hull of ``(w_i[0], UB_i)`` (cached until the next solve)."""
        if self._env is not None and self._env[0] == len(self.halfspaces):
            return self._env[1], self._env[2]
        pts = sorted((float(h[0][0]), float(h[1])) for h in self.halfspaces)
        hull: list[tuple[float, float]] = []
        for x, y in pts:
            if hull and abs(hull[-1][0] - x) <= 1e-15:  # same weight solved twice: keep the smaller bound
                if y < hull[-1][1]:
                    hull.pop()
                else:
                    continue
            while len(hull) >= 2:
                (x1, y1), (x2, y2) = hull[-2], hull[-1]
                if (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1) <= 0:  # hull[-1] on or above the chord
                    hull.pop()
                else:
                    break
            hull.append((x, y))
        hx = np.array([p[0] for p in hull])
        hy = np.array([p[1] for p in hull])
        self._env = (len(self.halfspaces), hx, hy)
        return hx, hy


def _clip(poly: np.ndarray, h: np.ndarray, eps: float) -> np.ndarray:
    """Sutherland–Hodgman: the part of a convex polygon (cyclic vertex list, or a segment) where ``h . w >= 0``."""
    if poly.shape[0] == 0:
        return poly
    val = poly @ h
    if (val >= -eps).all():
        return poly
    if (val < -eps).all():
        return poly[:0]
    out: list[np.ndarray] = []
    n = poly.shape[0]
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        vp, vq = val[i], val[(i + 1) % n]
        if vp >= -eps:
            out.append(p)
        if (vp >= -eps) != (vq >= -eps) and n > 1:
            tpar = vp / (vp - vq)
            out.append(p + tpar * (q - p))
    if not out:
        return poly[:0]
    arr = np.array(out)
    keep = [0] + [i for i in range(1, len(arr)) if np.abs(arr[i] - arr[i - 1]).max() > 1e-13]
    arr = arr[keep]
    if len(arr) > 1 and np.abs(arr[-1] - arr[0]).max() <= 1e-13:
        arr = arr[:-1]
    return arr


def _regions(ZZ: np.ndarray, eps: float = 1e-13) -> list[np.ndarray]:
    """For each point, the vertices of the set of simplex weights at which it maximises ``w . zz``."""
    d = ZZ.shape[1]
    simplex = np.eye(d)
    out = []
    for i in range(ZZ.shape[0]):
        poly = simplex.copy()
        for j in range(ZZ.shape[0]):
            if j != i:
                poly = _clip(poly, ZZ[i] - ZZ[j], eps * max(1.0, float(np.abs(ZZ[i] - ZZ[j]).max())))
                if poly.shape[0] == 0:
                    break
        out.append(poly)
    return out


def _full_dimensional(poly: np.ndarray, d: int) -> bool:
    """Whether a region of the weight simplex has positive (d-1)-dimensional measure."""
    if poly.shape[0] < d:
        return False
    diff = poly[1:] - poly[0]
    return bool(np.linalg.matrix_rank(diff, tol=1e-9) >= d - 1)


def pareto(om: OptionModel, objectives: Sequence[str] = ("G", "I"), tol: float = 1e-6,
           progress: Progress | None = None, method: str = "auto", max_solves: int = 100_000,
           executor: Executor | None = None) -> ParetoResult:
    """Every vertex of the Pareto boundary of the achievable objective set of ``M_T`` (SPEC §5).

    Parameters
    ----------
    om
        The option model ``M_T``.
    objectives
        Two or three distinct names of ``G``, ``I`` (maximised) and ``K`` (minimised).
    tol
        Relative tolerance: a face is accepted when no policy improves on it by more than
        ``tol * max(1, max |objective|)`` in its weighted direction (certified by the DP bound).
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.
    method
        ``"auto"`` (dichotomic for two objectives, OLS for three), ``"dichotomic"`` or ``"ols"``.
    max_solves
        Safety cap on weighted solves (status ``max_iterations`` when reached).
    executor
        Where each round's weighted solves run (``solver.run.executor``): ``None`` is ``LocalExecutor()``, one
        after another in this process; ``LocalExecutor(workers=n)`` or ``RayExecutor(address)`` price a round's
        weights in parallel.  The search is the same on every executor, so is the front, to the last bit.

    Returns
    -------
    ParetoResult
        The vertices (each with its deterministic policy and the weights selecting it), the faces between them,
        the outer approximation and the certified error, the number of weighted solves and time per vertex.

    Notes
    -----
    Each weighted solve is one DP solve of ``M_T`` with weights on ``(R^G, R^I, R^F)``, warm-started from the
    per-state values of the vertices adjacent to the weight (their pointwise maximum is a lower bound of the
    new optimum).  Two objectives: dichotomic search (Aneja & Nair 1979) between adjacent vertices along the
    normal of the segment joining them.  Three: optimistic linear support (Roijers et al.): the largest gap
    between the current front and the outer approximation is attained at a corner weight of the current front,
    so solving every corner until none can improve by more than the tolerance gives the front, certified.

    Both run in rounds: a round prices every open segment (dichotomic) or every corner weight whose optimistic
    gap exceeds the tolerance (OLS), all at once, then adds the points found in a fixed order; the next round
    is made of the segments and corners the new points open.  The extremes (each objective's optimum,
    refined lexicographically) and any weight with a zero component are solved in this process.
    """
    t0 = time.perf_counter()
    objs = _parse_objectives(objectives)
    tol = check_tol(tol)
    if method not in PARETO_METHODS:
        raise InvalidOptionError("/method", f"unknown method {method!r}; choose one of {list(PARETO_METHODS)}")
    if method == "auto":
        method = "dichotomic" if len(objs) == 2 else "ols"
    if method == "dichotomic" and len(objs) != 2:
        raise InvalidOptionError("/method", "dichotomic search is for two objectives; use 'ols'")
    pricer = _Pricer(om, dp_tol=search_dp_tol(tol), progress=progress)
    ex: Executor = LocalExecutor() if executor is None else executor
    try:
        front = _Front(pricer, objs, ex, ex.share(om))
        return _pareto_search(front, objs, tol, method, max_solves, t0)
    finally:
        if executor is None:
            ex.close()


def _pareto_search(front: _Front, objs: tuple[str, ...], tol: float, method: str, max_solves: int, t0: float
                   ) -> ParetoResult:
    progress = front.pricer.progress
    d = len(objs)
    for j in range(d):  # the simplex vertices: each objective's optimum (bounds the outer approximation)
        check_progress(progress, 0.01 * j, f"optimum of {objs[j]}")
        w = np.eye(d)[j]
        warm = [front.points[0]] if front.points else []
        col, _ = front.solve(w, warm)
        if col not in front.points:
            front.points.append(col)
    scale = max(1.0, float(np.abs(front.ZZ()).max()))
    tol_abs = tol * scale
    gap_tol = front.pricer.fit_evaluation(tol_abs)
    status = Status.OPTIMAL
    if method == "dichotomic":
        status = _dichotomic(front, gap_tol, max_solves)
    else:
        status = _ols(front, gap_tol, max_solves)
    return _pareto_result(front, objs, status, tol, tol_abs, scale, method, t0)


def _open_round(front: _Front, todo: list[_T], max_solves: int, rounds: int, search: str, what: str
                ) -> tuple[list[_T], bool, float, str]:
    """The one rule of a search round: keep what the solve budget still allows (``capped`` when something had to
    be left), report progress; returns ``(todo, capped, fraction, message)``."""
    room = max_solves - front.pricer.solves
    capped = len(todo) > room
    todo = todo[:max(room, 0)]
    fraction = min(0.95, 0.05 + 0.9 * (1.0 - 0.5 ** rounds))
    message = f"{search}: {len(front.points)} points, round {rounds}: {len(todo)} {what}"
    check_progress(front.pricer.progress, fraction, message)
    return todo, capped, fraction, message


def _dichotomic(front: _Front, gap_tol: float, max_solves: int) -> Status:
    """Aneja–Nair search between adjacent points, along the normal of the segment joining them, in rounds:
    every open segment of a round is priced at once (``_Front.solve_round``), and each segment whose solve
    finds a point improving on it by more than the tolerance ``gap_tol`` (what ``_Pricer.fit_evaluation`` leaves
    of the absolute tolerance) opens its two halves for the next round.

    A segment is accepted without a solve when the outer approximation (the halfspaces of the solves of the
    rounds so far) already bounds any improvement along its normal by the tolerance."""
    a, b = front.points[0], front.points[-1]
    segments = [(a, b)] if a != b else []  # ordered from the first objective's optimum to the second's
    rounds = 0
    while segments:
        todo: list[tuple[int, int, np.ndarray, float]] = []
        for ia, ib in segments:
            za, zb = front.zz(ia), front.zz(ib)
            w = np.array([zb[1] - za[1], za[0] - zb[0]])
            if w.min() < 0 or w.sum() <= 0:  # not a front segment (one end dominates the other)
                continue
            w = w / w.sum()
            base = max(float(w @ za), float(w @ zb))
            if front.outer_bound(w) - base <= gap_tol:  # the outer approximation already certifies the segment
                continue
            todo.append((ia, ib, w, base))
        if not todo:
            break
        rounds += 1
        todo, capped, fraction, message = _open_round(front, todo, max_solves, rounds, "Pareto", "open segments")
        found = front.solve_round([w for _, _, w, _ in todo], [[ia, ib] for ia, ib, _, _ in todo], fraction,
                                  message, ceilings=[base + gap_tol for _, _, _, base in todo])
        segments = []
        for (ia, ib, w, base), (col, ub) in zip(todo, found):
            if ub - base <= gap_tol:
                continue
            if float(w @ front.zz(col)) - base > gap_tol and col not in front.points:
                front.points.append(col)
                segments += [(ia, col), (col, ib)]
        if capped or front.pricer.solves >= max_solves:
            return Status.MAX_ITERATIONS
    return Status.OPTIMAL


def _ols(front: _Front, gap_tol: float, max_solves: int) -> Status:
    """Optimistic linear support in rounds: every corner weight whose optimistic gap exceeds the tolerance is
    solved at once (``_Front.solve_round``), the points found added in the corners' order, until no corner
    is left (sequential OLS solves the largest gap first; a round solves them all).

    The weight region of every point (where it maximises ``w . zz``) is kept as a polygon and clipped
    incrementally when a point is added; the corner weights are the regions' vertices.
    """
    d = front.d
    regions: dict[int, np.ndarray] = {}

    def add(col: int) -> None:
        zn = front.zz(col)
        poly = np.eye(d)
        for c2 in front.points:
            h = zn - front.zz(c2)
            poly = _clip(poly, h, 1e-13 * max(1.0, float(np.abs(h).max())))
            r = regions[c2]
            if r.shape[0] and (r @ h > 1e-13 * max(1.0, float(np.abs(h).max()))).any():
                regions[c2] = _clip(r, -h, 1e-13 * max(1.0, float(np.abs(h).max())))
        front.points.append(col)
        regions[col] = poly

    initial, front.points = list(front.points), []
    for col in initial:
        add(col)
    solved: set[tuple[float, ...]] = set()
    cache: dict[tuple[float, ...], tuple[int, float]] = {}  # corner -> (#halfspaces when computed, bound)
    rounds = 0
    while True:
        ZZ = front.ZZ()
        polys = [r for r in regions.values() if r.shape[0]]
        if not polys:
            return Status.OPTIMAL
        W = np.unique(np.round(np.concatenate(polys), 12), axis=0)
        VS = (W @ ZZ.T).max(axis=1)
        todo: list[int] = []  # the corners of this round, in the (sorted) order of W
        for k in range(W.shape[0]):
            key = tuple(W[k])
            if key in solved:
                continue
            if key not in cache:
                cache[key] = (len(front.halfspaces), front.outer_bound(W[k]))
            if cache[key][1] - VS[k] > gap_tol and cache[key][0] != len(front.halfspaces):
                # a stale optimistic bound (bounds only shrink as halfspaces are added): refresh it
                cache[key] = (len(front.halfspaces), front.outer_bound(W[k]))
            if cache[key][1] - VS[k] > gap_tol:
                todo.append(k)
        if not todo:
            return Status.OPTIMAL
        rounds += 1
        todo, capped, fraction, message = _open_round(front, todo, max_solves, rounds, "Pareto (OLS)", "corners")
        ws = [W[k] / W[k].sum() for k in todo]
        warms = [[front.points[i] for i in np.argsort(-(ZZ @ W[k]))[:3]] for k in todo]
        found = front.solve_round(ws, warms, fraction, message,
                                  ceilings=[(VS[k] + gap_tol) / W[k].sum() for k in todo])
        for k, (col, ub) in zip(todo, found):
            w = W[k]
            key = tuple(w)
            solved.add(key)
            cache[key] = (len(front.halfspaces), ub)
            # improving on the front as it stands now (points found earlier in the round included); a corner
            # answered by its ceiling (col -1) cannot: the front only grew since the ceiling was set
            if col >= 0 and col not in front.points \
                    and float(w @ front.zz(col)) - float((front.ZZ() @ w).max()) > gap_tol:
                add(col)
        if capped or front.pricer.solves >= max_solves:
            return Status.MAX_ITERATIONS


def _front_2d(ZZ: np.ndarray, eps: float) -> tuple[list[int], list[np.ndarray]]:
    """Vertices of the upper-right hull of 2-D points (first objective's optimum first) and their weight
    regions ``[(lo, 1 - lo), (hi, 1 - hi)]`` (weights over the two objectives, summing to 1)."""
    order = sorted(range(ZZ.shape[0]), key=lambda i: (-ZZ[i, 0], -ZZ[i, 1]))
    pareto_idx: list[int] = []
    for i in order:  # strictly better in the second objective than everything with a larger first one
        if not pareto_idx or ZZ[i, 1] > ZZ[pareto_idx[-1], 1] + eps:
            if pareto_idx and ZZ[i, 0] >= ZZ[pareto_idx[-1], 0] - eps:
                pareto_idx.pop()  # the previous one is (weakly) dominated within eps
            pareto_idx.append(i)
    hull: list[int] = []
    for i in pareto_idx:  # monotone chain: keep left turns only (the front bulges up and right)
        while len(hull) >= 2:
            a, b, c = ZZ[hull[-2]], ZZ[hull[-1]], ZZ[i]
            ac = c - a
            dist = (ac[0] * (b - a)[1] - ac[1] * (b - a)[0]) / max(1e-300, float(np.hypot(*ac)))
            if dist > -eps:  # b on or below the chord a-c: not a vertex
                hull.pop()
            else:
                break
        hull.append(i)
    normals = []
    for a, b in zip(hull, hull[1:]):
        w = np.array([ZZ[b, 1] - ZZ[a, 1], ZZ[a, 0] - ZZ[b, 0]])
        normals.append(float(w[0] / w.sum()))
    his = [1.0] + normals
    los = normals + [0.0]
    regs = [np.array([[lo, 1.0 - lo], [hi, 1.0 - hi]]) for lo, hi in zip(los, his)]
    return hull, regs


def _pareto_result(front: _Front, objs: tuple[str, ...], status: Status, tol: float, tol_abs: float, scale: float,
                   method: str, t0: float) -> ParetoResult:
    pricer = front.pricer
    d = front.d
    cols = list(dict.fromkeys(front.points))
    ZZ = front.ZZ(cols)
    # Deduplicate equal vectors (different policies, same point), then keep points whose weight region is full
    # dimensional: exactly the vertices of the front that some strictly positive weight selects uniquely.
    uniq: list[int] = []
    for i in range(len(cols)):
        if not uniq or np.abs(ZZ[uniq] - ZZ[i]).max(axis=1).min() > 1e-12 * scale:
            uniq.append(i)
    if d == 2:
        hull, regs = _front_2d(ZZ[uniq], 1e-10 * scale)
        keep = [uniq[k] for k in hull]
    else:
        regs = _regions(ZZ[uniq])
        full = [k for k in range(len(uniq)) if _full_dimensional(regs[k], d)]
        order = sorted(full, key=lambda k: tuple(-ZZ[uniq[k]]))
        keep = [uniq[k] for k in order]
        regs = [regs[k] for k in order]
    KZ = ZZ[keep]
    vertices = []
    for k, i in enumerate(keep):
        col = pricer.columns[cols[i]]
        reg = regs[k]
        interval = None
        if d == 2:
            interval = (float(reg[:, 0].min()), float(reg[:, 0].max()))
        vertices.append(ParetoVertex(_as_dict(col.z), tuple(float(col.z[j]) for j in front.idx),
                                     pricer.policy(cols[i]), tuple(tuple(float(x) for x in v) for v in reg),
                                     interval))
    # Faces: the corner weights of the final front with the vertices tied there; and the certified error.
    corners = np.unique(np.round(np.array([v for r in regs for v in r]).reshape(-1, d), 12), axis=0)
    faces = []
    error = 0.0
    for w in corners:
        vals = KZ @ w
        best = float(vals.max()) if vals.size else -math.inf
        if d > 2:
            tied = tuple(int(k) for k in np.flatnonzero(vals >= best - 1e-9 * scale))
            if len(tied) >= 2:
                faces.append(ParetoFace(tuple(float(x) for x in w), tied))
        error = max(error, front.outer_bound(w) - best)
    if d == 2:  # the segments between consecutive vertices, at the normal weight of each
        faces = [ParetoFace((float(regs[k][0, 0]), float(regs[k][0, 1])), (k, k + 1)) for k in range(len(keep) - 1)]
    # the vertices' objectives are known to their evaluation error (K = F - I to twice it; weights sum to 1)
    error = max(0.0, error) + 2.0 * max((pricer.columns[cols[i]].eval_bound for i in keep), default=0.0)
    status = certify(status, error, tol, scale)
    elapsed = time.perf_counter() - t0
    info = {"points_found": len(cols), "dp_time": pricer.dp_time, "evaluation_time": pricer.eval_time,
            "dp_sweeps": pricer.sweeps, "time_per_solve": elapsed / max(1, pricer.solves),
            "scale": scale, "tol_abs": tol_abs, "dp_inaccurate_solves": pricer.dp_inaccurate,
            "bounded_solves": pricer.bounded}
    outer = tuple((tuple(float(x) for x in w), float(u)) for w, u in front.halfspaces)
    return ParetoResult(status, front.pricer.om.T, objs, tuple("min" if SENSE[o] < 0 else "max" for o in objs),
                        tuple(vertices), tuple(faces), outer, error, error / scale, tol, method, pricer.solves,
                        pricer.sweeps, elapsed, info)


# ============================================================================================ weight grid
@dataclass(frozen=True, eq=False)
class WeightGridPoint:
    """One weighted solve of the paper's sweep."""

    w_G: float
    w_I: float
    status: Status
    objectives: dict[str, float]  # G, I, K, weighted
    option_at_x0: dict[str, Any]
    policy: OptionPolicy

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"w_G": self.w_G, "w_I": self.w_I, "status": self.status.value,
                         "objectives": self.objectives, "option_at_x0": self.option_at_x0})


@dataclass(frozen=True, eq=False)
class WeightGridResult:
    """The paper's weight sweep at one ``T``: points, not a front (SPEC §5)."""

    T: int
    points: tuple[WeightGridPoint, ...]
    solve_time: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"T": self.T, "points": [p.to_dict() for p in self.points], "solve_time": self.solve_time})


def weight_grid(om: OptionModel, w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
                progress: Progress | None = None, backend: str = "dp", tol: float = 1e-9) -> WeightGridResult:
    """The paper's sweep: one weighted solve ``(w_G, 1 - w_G)`` per value, each summarised.

    Parameters
    ----------
    om
        The option model ``M_T``.
    w_G
        Task weights in ``[0, 1]``; ``w_I = 1 - w_G``.
    progress
        ``progress(fraction, message)``.
    backend, tol
        Passed to ``solve_weighted``; each solve starts from the previous point's values when the backend takes
        a starting value (any start converges, and the bound is certified after the solve).
    """
    t0 = time.perf_counter()
    vals = check_task_weights(w_G)
    warm = get_backend(option_backend(om, backend)).capabilities.warm_start
    pts = []
    V0: np.ndarray | None = None
    for i, w in enumerate(vals):
        check_progress(progress, i / max(1, len(vals)), f"w_G = {w:g}")
        r = solve_weighted(om, (w, 1.0 - w), backend=backend, tol=tol, V0=V0)
        if warm and r.status.ok:
            V0 = r.weighted_values
        pts.append(WeightGridPoint(w, 1.0 - w, r.status, dict(r.objectives), r.option_at_x0, r.policy))
    return WeightGridResult(om.T, tuple(pts), time.perf_counter() - t0)


__all__ = ["ConstrainedResult", "MixtureComponent", "ParetoFace", "ParetoResult", "ParetoVertex", "WeightGridPoint",
           "WeightGridResult", "constrained", "mix_policies", "pareto", "weight_grid"]
