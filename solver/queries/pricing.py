"""Pricing, the step every multi-objective search on ``M_T`` repeats (SPEC §5): the best deterministic policy
for a linear functional ``c . z`` of the objective vector ``z = (G, I, K)`` at ``mu0``, with its ``z`` evaluated
exactly.

The achievable set over randomized stationary policies is the convex hull of the vectors of the *deterministic*
stationary policies (they are the vertices of the occupancy polytope), and ``c . z`` is maximised by one weighted
dynamic-programming solve: ``c_G G + c_I I + c_K K`` is the weighted reward ``(c_G, c_I - c_K, c_K)`` over
``(R^G, R^I, R^F)`` because ``K = F - I``.  ``Pricer`` keeps the columns (policies with their vectors) a search has
found, their warm starts and its counts; ``price`` solves a block of weights at once and ``price_weights`` sends
many blocks to an ``Executor`` (the parallel step of a Pareto search).  The searches are ``constrained``
(budget-constrained optima) and ``pareto`` (exact fronts).

Directions: ``G`` and ``I`` are maximised, ``K`` is minimised.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np

from ..attention.options import OptionModel
from ..backends.base import Progress
from ..backends.kernel import below_ceilings, optimal_options, solve_options_many
from ..common.errors import SolverError
from ..common.results import Status
from ..run.executor import Executor, Task
from .evaluation import OBJECTIVES, OCCUPANCY_TOL, gif_weights, occupancy_objectives
from .policy import OptionPolicy
from .weighted import sublinear_start, sublinear_weights

SENSE: dict[str, float] = {"G": 1.0, "I": 1.0, "K": -1.0}  # +1 maximised, -1 minimised
DP_SHARE = 1e-3  # a search's weighted DP solves are certified to this share of its relative tolerance ...
DP_TOL_MAX = 1e-9  # ... and never coarser than this (search_dp_tol)
EVAL_SHARE = 1e-3  # a Pareto search's vertices' evaluation errors are budgeted to this share of its tolerance

# Wall-clock entries of a search's ``info``: reported under ``timings`` by ``to_dict`` (they differ between runs).
TIMING_KEYS = frozenset({"dp_time", "evaluation_time", "time_per_solve", "lp_time"})


# ============================================================================ the Pareto search's step
PRICE_BLOCK = 16  # weights priced as one block at most (16 columns of paper-4x4: 1.4-1.9x less CPU than one by one)
PRICE_BLOCK_ENTRIES = 4_000_000  # and at most this many option values (n_options x S x columns) in a block


@dataclass(frozen=True, eq=False)
class PricedColumn:
    """One weighted DP solve of ``M_T`` for ``c . (G, I, K)``, with its policy's objectives evaluated exactly:
    what ``solver.queries.pricing.Pricer.solve`` computes for one weight (``ub`` certified: ``max c . z <= ub``).

    ``V`` is the DP's value per state (``V*(c)`` to ``dp_bound``): the start of later solves and the ties of a
    lexicographic step.  ``known >= 0`` when the policy is the ``known``-th of the job's known choices (the search
    has it already): then it is not evaluated again (``z`` is NaN) and ``ub`` is the DP's bound alone."""

    status: Status
    choice: np.ndarray
    ub: float
    iterations: int
    z: np.ndarray  # (3,) G, I, K at mu0
    eval_bound: float  # error bound of each of G, I, F at mu0 (evaluation.occupancy_objectives)
    V: np.ndarray
    dp_bound: float
    known: int = -1
    bounded: bool = False  # answered by its ceiling's proof alone: ub <= ceiling, no policy (empty choice)
    dp_s: float = 0.0
    eval_s: float = 0.0


class PriceJob(NamedTuple):
    """One weight to price (``price``)."""

    c: np.ndarray  # the weight over (G, I, K)
    V0: np.ndarray | None = None  # start of value iteration (an upper bound of V*(c) when there is a ceiling)
    known: tuple[np.ndarray, ...] = ()  # choice vectors of policies already evaluated (not evaluated again)
    ceiling: float | None = None  # the caller only needs to know whether max c . z exceeds this


def price_block_size(om: OptionModel, n: int, parallelism: int = 1) -> int:
    """How many of ``n`` weights one pricing task solves as a block (the one rule): ``PRICE_BLOCK``, fewer when the
    block's option values would pass ``PRICE_BLOCK_ENTRIES``; and where a block's columns are bit for bit their
    lone solves (``OptionModel.exact_block_columns``), small enough that the weights make at least
    ``parallelism`` tasks.  Elsewhere the blocks do not depend on the executor, so neither do the answers."""
    b = max(1, min(PRICE_BLOCK, n, PRICE_BLOCK_ENTRIES // max(1, om.n_options * om.model.n_states)))
    if om.exact_block_columns:
        b = min(b, max(1, math.ceil(n / max(1, parallelism))))
    return b


def price(om: OptionModel, dp_tol: float, jobs: Sequence[PriceJob], allowed: np.ndarray | None = None,
          occ_tol: float | None = None) -> list[PricedColumn]:
    """Maximise ``c . z`` over deterministic policies of ``M_T`` for every job (``PriceJob``), as one block: the DP
    solves them as the columns of one block (``solve_options_many``) and the new policies' objectives come from
    their occupancies, again as one block.  ``allowed`` restricts the options (a lexicographic step,
    ``solve_options_many``).

    A job with a ceiling promises that its ``V0`` is an upper bound of ``V*(c)``; when a few Bellman sweeps from it
    prove ``max c . z <= ceiling`` (``kernel.below_ceilings``) the job is answered by that bound alone
    (``bounded``: no policy, no evaluation).  The others go on to the DP from the swept values.

    ``occ_tol``: the l1 accuracy of the new policies' occupancies (``price_occupancy_tol(dp_tol)`` if ``None``),
    so each ``eval_bound`` is at most ``occ_tol`` times the largest option reward."""
    t0 = time.perf_counter()
    jobs = [PriceJob(*j) for j in jobs]
    ws = [gif_weights(np.asarray(j.c, dtype=float)) for j in jobs]
    starts = [j.V0 for j in jobs]
    capped = [i for i, j in enumerate(jobs) if j.ceiling is not None and j.V0 is not None]
    bounded: dict[int, float] = {}
    sweeps = np.zeros(len(jobs), dtype=int)
    if capped and allowed is None:
        U = np.stack([np.asarray(jobs[i].V0, dtype=float) for i in capped], axis=1)
        V, cap_ub, met, count = below_ceilings(om, [ws[i] for i in capped], U,
                                               np.array([jobs[i].ceiling for i in capped], dtype=float))
        for n, i in enumerate(capped):
            if met[n]:
                bounded[i] = float(cap_ub[n])
            else:
                starts[i] = V[:, n]
            sweeps[i] = count[n]
    rest = [i for i in range(len(jobs)) if i not in bounded]
    sols: dict[int, Any] = {}
    if rest:
        solved = solve_options_many(om, [ws[i] for i in rest], tol=dp_tol, V0=[starts[i] for i in rest],
                                    allowed=allowed)
        sols = dict(zip(rest, solved, strict=True))
    dp_s = (time.perf_counter() - t0) / max(1, len(jobs))
    known = {i: next((k for k, ch in enumerate(jobs[i].known) if np.array_equal(sol.choice, ch)), -1)
             for i, sol in sols.items()}
    new = [i for i, sol in sols.items() if sol.status.ok and known[i] < 0]
    t1 = time.perf_counter()
    Z = np.full((len(jobs), 3), np.nan)
    err = np.full(len(jobs), math.nan)
    if new:
        Z[new], err[new] = occupancy_objectives(om, np.stack([sols[i].choice for i in new], axis=1),
                                                tol=price_occupancy_tol(dp_tol) if occ_tol is None else occ_tol)
    eval_s = (time.perf_counter() - t1) / max(1, len(new))
    out = []
    for i, job in enumerate(jobs):
        if i in bounded:
            out.append(PricedColumn(Status.OPTIMAL, np.zeros(0, dtype=int), bounded[i], int(sweeps[i]), Z[i], math.nan,
                                    np.zeros(0), math.nan, bounded=True, dp_s=dp_s))
            continue
        sol = sols[i]
        ub = float(om.model.mu0 @ sol.V) + float(sol.bound)
        if i in new:
            ub = max(ub, float(np.asarray(job.c, dtype=float) @ Z[i]))
        out.append(PricedColumn(sol.status, sol.choice, ub, int(sol.iterations) + int(sweeps[i]), Z[i],
                                float(err[i]), sol.V, float(sol.bound), known[i], dp_s=dp_s,
                                eval_s=eval_s if i in new else 0.0))
    return out


def price_occupancy_tol(dp_tol: float) -> float:
    """The default l1 accuracy of a priced policy's occupancy: as accurate as the DP, never finer than
    ``OCCUPANCY_TOL`` (past it the fixed point only meets rounding)."""
    return max(OCCUPANCY_TOL, dp_tol)


def price_weights(executor: Executor, om_handle: Any, C: Sequence[np.ndarray], dp_tol: float,
                  starts: Sequence[np.ndarray | None] | None = None,
                  known: Sequence[Sequence[np.ndarray]] | None = None, block: int = 1,
                  progress: Callable[[int, int], None] | None = None,
                  ceilings: Sequence[float | None] | None = None, occ_tol: float | None = None
                  ) -> list[PricedColumn]:
    """Price every weight of ``C`` at once: the parallel expansion of a Pareto search's open intervals
    (dichotomic) or corner weights (OLS).

    ``om_handle`` is ``executor.share(om)``, made once per search; ``starts[i]`` is the start of weight ``i``
    (``None`` for cold), ``known[i]`` choice vectors not to evaluate again and ``ceilings[i]`` a ceiling
    (``price``; its start must then be an upper bound).  The weights go to the executor in consecutive blocks of
    ``block`` (``price_block_size``), one task each; ``occ_tol`` as in ``price``.  ``progress(done, total)`` is
    called while the tasks run (every ``POLL_S``); an exception it raises (a cancel) cancels the tasks left and
    propagates.  Answers come back in the order of ``C``, whatever order the tasks finish in.
    """
    jobs = [PriceJob(np.asarray(c, dtype=float), starts[i] if starts is not None else None,
                     tuple(known[i]) if known is not None else (), ceilings[i] if ceilings is not None else None)
            for i, c in enumerate(C)]
    b = max(1, int(block))
    chunks = [jobs[i:i + b] for i in range(0, len(jobs), b)]
    if progress is None:
        return [p for ps in executor.map(_price_task, [(dp_tol, ch, occ_tol) for ch in chunks], om_handle)
                for p in ps]
    tasks = [executor.submit(_price_task, om_handle, (dp_tol, ch, occ_tol)) for ch in chunks]
    size = {id(t): len(ch) for t, ch in zip(tasks, chunks, strict=True)}
    pending: list[Task] = list(tasks)
    try:
        while pending:
            _, pending = executor.wait(pending, timeout=POLL_S)
            progress(len(jobs) - sum(size[id(t)] for t in pending), len(jobs))
        return [p for t in tasks for p in t.result()]
    finally:
        for t in pending:
            executor.cancel(t)


POLL_S = 0.2  # how often a waiting search reports progress (and sees a cancel request)


def _price_task(om: OptionModel, args: tuple[float, Sequence[PriceJob], float | None]) -> list[PricedColumn]:
    dp_tol, jobs, occ_tol = args
    return price(om, dp_tol, jobs, occ_tol=occ_tol)



def search_dp_tol(tol: float) -> float:
    """The relative accuracy of a search's weighted DP solves (Pareto, column generation): ``DP_SHARE`` of the
    search's own tolerance, never coarser than ``DP_TOL_MAX`` (the one rule)."""
    return min(DP_TOL_MAX, tol * DP_SHARE)


# ============================================================================================ pricing
@dataclass(frozen=True, eq=False)
class Column:
    """A deterministic policy of ``M_T`` with its exact objective vector ``z = (G, I, K)`` at ``mu0``, and the
    weight ``c`` of a solve it is optimal for with that solve's value ``V ~ V*(c)`` (float32: starts only)."""

    choice: np.ndarray
    z: np.ndarray  # (3,)
    eval_bound: float  # each of G, I, F at mu0 is known to this (PricedColumn.eval_bound)
    c: np.ndarray  # (3,)
    V: np.ndarray  # (S,) float32
    bound: float  # ||V*(c) - V||_inf <= bound (that solve's certificate; V before its rounding to float32)


class Pricer:
    """Weighted DP solves of ``M_T`` for any linear functional of ``(G, I, K)``, with warm starts and a cache.

    What a Pareto search (``pareto.front_search``) asks of a pricer: ``objectives`` and their ``sense``, ``solve``,
    ``lexicographic``, ``fit_evaluation``, ``columns`` (each with ``z``, ``eval_bound``, ``choice``), ``policy``,
    ``objective_dict``, the counters, and ``parallel``: whether a round's weights may be priced on an executor
    (``price_weights``) from the columns' starts.  ``solver.queries.temporal.TaskPricer`` is the undiscounted one.
    """

    objectives: tuple[str, ...] = OBJECTIVES
    sense: dict[str, float] = SENSE
    parallel = True

    def __init__(self, om: OptionModel, dp_tol: float, progress: Progress | None = None) -> None:
        self.om, self.dp_tol, self.progress = om, dp_tol, progress
        self.occ_tol = price_occupancy_tol(dp_tol)  # l1 accuracy of new policies' occupancies (fit_evaluation)
        self.columns: list[Column] = []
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
            self.columns.append(Column(p.choice.copy(), np.asarray(p.z, dtype=float), p.eval_bound,
                                        np.array(c, dtype=float), p.V.astype(np.float32), p.dp_bound))
            i = self._index[key] = len(self.columns) - 1
        return i, max(p.ub, float(np.asarray(c, dtype=float) @ self.columns[i].z)), new

    def Z(self, idx: Sequence[int] | None = None) -> np.ndarray:
        cols = self.columns if idx is None else [self.columns[i] for i in idx]
        return np.array([col.z for col in cols]).reshape(-1, 3)

    def policy(self, i: int) -> OptionPolicy:
        return OptionPolicy(self.om.model, tuple(self.om.option_labels()), self.columns[i].choice)

    def objective_dict(self, z: np.ndarray) -> dict[str, float]:
        return objective_dict(z)


def objective_dict(z: np.ndarray) -> dict[str, float]:
    return {name: float(z[j]) for j, name in enumerate(OBJECTIVES)}


