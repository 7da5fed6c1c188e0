"""Exact Pareto fronts of ``M_T`` (SPEC §5): the upper-right boundary of the convex hull of the deterministic
policies' objective vectors (``pricing``): dichotomic (Aneja–Nair) search for two objectives and optimistic linear
support for three, both with the outer approximation that certifies the error; each round's weights are priced in
parallel on an ``Executor`` (``pricing.price_weights``).

Pareto weights are over the chosen objectives in their direction (the weight of ``K`` multiplies ``-K``),
normalised to sum to 1.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ..attention.options import OptionModel
from ..backends.base import Progress, check_progress
from ..common.checks import certify, check_tol
from ..common.errors import InvalidOptionError
from ..common.results import Status, jsonable
from ..run.executor import Executor, LocalExecutor
from .evaluation import OBJECTIVES
from .policy import OptionPolicy
from .pricing import TIMING_KEYS, Pricer, price_block_size, price_weights, search_dp_tol

PARETO_METHODS: tuple[str, ...] = ("auto", "dichotomic", "ols")

_T = TypeVar("_T")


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
            "info": {k: v for k, v in self.info.items() if k not in TIMING_KEYS},
            "timings": {"solve_time": self.solve_time, "time_per_vertex": self.solve_time / n if n else None,
                        **{k: v for k, v in self.info.items() if k in TIMING_KEYS}}})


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
    """Shared state of the Pareto searches: points in the maximisation orientation, solved halfspaces; over the
    objectives of its pricer (``Pricer``'s ``G, I, K``, or a temporal task's ``P, K``)."""

    def __init__(self, pricer: Any, objectives: tuple[str, ...], executor: Executor | None = None,
                 om_handle: Any = None) -> None:
        self.pricer = pricer
        self.executor = executor
        self.om_handle = om_handle  # executor.share(M_T), once per search
        self.idx = [pricer.objectives.index(o) for o in objectives]
        self.sign = np.array([pricer.sense[o] for o in objectives])
        self.d = len(objectives)
        self.points: list[int] = []  # column indices kept as points
        self.halfspaces: list[tuple[np.ndarray, float]] = []  # (w, UB): w . zz <= UB for all achievable zz
        self._env: tuple[int, np.ndarray, np.ndarray] | None = None

    def zz(self, col: int) -> np.ndarray:
        return self.pricer.columns[col].z[self.idx] * self.sign

    def c_of(self, w: np.ndarray) -> np.ndarray:
        c = np.zeros(len(self.pricer.objectives))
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
        blocks (``pricing.price_weights``); a weight with a zero component (its point refined
        lexicographically) is solved here, after them.  The answers, the columns and the halfspaces they add
        are taken in the order of ``ws``: the same whatever the executor and whatever order its tasks finish in.

        ``ceilings[k]``: the search only needs to know whether ``max w . zz`` exceeds it; a weight whose warm
        columns give a certified upper start may then be answered by a bound alone (column -1, ``price``).
        """
        pr = self.pricer
        par = [k for k, w in enumerate(ws) if (w > 0.0).all()] if pr.parallel else []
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
    pricer = Pricer(om, dp_tol=search_dp_tol(tol), progress=progress)
    return front_search(pricer, objs, tol, method, max_solves, executor, t0)


def front_search(pricer: Any, objectives: tuple[str, ...], tol: float, method: str, max_solves: int,
                 executor: Executor | None = None, t0: float | None = None) -> ParetoResult:
    """The one Pareto search (``pareto``'s, SPEC §5) over any pricer (``pricing.Pricer``'s interface): the
    objectives' optima, then dichotomic search or OLS with the outer approximation, certified.  ``pareto`` runs it
    on ``M_T``'s ``(G, I, K)``; ``solver.queries.temporal.task_pareto`` on a task's undiscounted ``(P, K)``.
    A pricer that is not ``parallel`` solves every weight of a round in this process (no executor is made)."""
    t0 = time.perf_counter() if t0 is None else t0
    if not pricer.parallel:
        return _pareto_search(_Front(pricer, objectives), objectives, tol, method, max_solves, t0)
    ex: Executor = LocalExecutor() if executor is None else executor
    try:
        front = _Front(pricer, objectives, ex, ex.share(pricer.om))
        return _pareto_search(front, objectives, tol, method, max_solves, t0)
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
    finds a point improving on it by more than the tolerance ``gap_tol`` (what ``Pricer.fit_evaluation`` leaves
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
        vertices.append(ParetoVertex(pricer.objective_dict(col.z), tuple(float(col.z[j]) for j in front.idx),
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
    return ParetoResult(status, front.pricer.om.T, objs,
                        tuple("min" if pricer.sense[o] < 0 else "max" for o in objs),
                        tuple(vertices), tuple(faces), outer, error, error / scale, tol, method, pricer.solves,
                        pricer.sweeps, elapsed, info)



__all__ = ["ParetoFace", "ParetoResult", "ParetoVertex", "front_search", "pareto"]
