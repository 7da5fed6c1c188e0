"""Queries that are parallel at the level of whole solves, run on an ``Executor`` (solver/run/executor.py).

- ``run_batch(items, executor)``: a list of (model, query) items; per item a status and a result.  Items of the
  same model (same ``spec_id``) go to one warm planner (``Executor.submit_keyed``: an actor per model id on Ray),
  which is dropped when its last item is done; different models run in parallel.
- ``weight_grid(om, w_G, executor)``: the paper's weight sweep, one task per weight, the option model shared once.
- ``sweep_T(om, T_max, executor)``: the weighted value for every ``T = 1..T_max`` (one task per ``T``) and the
  sustaining bound read off the curve.
- ``simulate_episodes(fm, planner, episodes, executor)``: many evaluation episodes of an online planner at once,
  ranges of ``chunk`` episodes as tasks (the planner shared once): ``simulate(fm, planner)``'s answer, to the bit.
(``solver.queries.pricing.price_weights``, below ``solver.queries.pareto`` in the pipeline, is the Pareto search's
parallel step.)

Every function here gives the same answer on every executor (the same deterministic function runs on the same
input); only where it runs differs.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from .attention.options import OptionModel
from .backends.base import Progress
from .common.checks import check_int, check_task_weights, check_tol, normalise_weights
from .common.errors import CancelledError, InvalidModelError, InvalidOptionError, PlannerError
from .common.params import QUERY_PARAMS
from .common.results import Status, jsonable
from .model.factored import FactoredMDP
from .model.presets import preset_spec
from .model.spec import Limits, compile_spec, factored_limits, factored_model, spec_id
from .planner import Planner
from .queries.grid import WeightGridPoint, WeightGridResult
from .queries.policy import OptionPolicy
from .queries.simulate import MAX_EPISODES, EpisodeReturns, SimulationResult, horizon_for, run_episodes, summarise
from .queries.weighted import solve_weighted
from .run.executor import Executor, LocalExecutor, Task, TaskFailed

# The query kinds of a batch item: the Planner method each one calls (its keyword parameters are the item's).
QUERIES: dict[str, str] = {"solve": "solve", "constrained": "constrained", "pareto": "pareto",
                           "sustaining_bound": "sustaining_bound", "simulate": "simulate",
                           "weight_grid": "weight_grid"}
SOURCE_KEYS = ("model", "preset")
ITEM_STATUSES = ("succeeded", "failed", "cancelled")
POLL_S = 0.2

Runner = Callable[[Planner, str, dict[str, Any]], dict[str, Any]]


# ============================================================================================ items
@dataclass(frozen=True)
class BatchItem:
    """One (model, query) pair of a batch: ``spec`` is the model's full spec (a preset is resolved to its spec),
    ``query`` a key of ``QUERIES``, ``params`` its keyword parameters (e.g. ``{"T": 4, "weights": [0.7, 0.3]}``)."""

    query: str
    spec: Mapping[str, Any]
    params: Mapping[str, Any] = field(default_factory=dict)
    id: str | None = None


def query_parameters(query: str) -> list[str]:
    """Keyword parameters accepted by a query kind (the Planner method's, without ``progress``, ``policy`` and
    ``executor``: an item runs where the batch puts it; a simulation also takes ``online``, the online planner's
    parameters, and then runs on the model kept factored: ``FactoredHost.simulate``)."""
    method = getattr(Planner, QUERIES[query])
    names = [p for p in inspect.signature(method).parameters if p not in ("self", "progress", "policy", "executor")]
    return names + ["online"] if query == "simulate" else names


def parse_item(raw: Any, where: str = "") -> BatchItem:
    """A ``BatchItem`` from its JSON form ``{"query": "solve", "preset": "paper-4x4" | "model": {...}, "T": 4,
    ..., "id": "optional label"}``; errors name the field as a pointer under ``where``."""
    if not isinstance(raw, dict):
        raise InvalidModelError(where or "/", "a batch item is a JSON object")
    query = raw.get("query")
    if query not in QUERIES:
        raise InvalidOptionError(f"{where}/query", f"unknown query {query!r}; choose one of {list(QUERIES)}")
    sources = [k for k in SOURCE_KEYS if k in raw]
    if len(sources) != 1:
        raise InvalidModelError(where or "/", f"give exactly one of {list(SOURCE_KEYS)} (got {sources})")
    if "preset" in raw:
        if not isinstance(raw["preset"], str):
            raise InvalidModelError(f"{where}/preset", "a preset name is a string")
        try:
            spec = preset_spec(raw["preset"])
        except InvalidModelError as exc:
            raise InvalidModelError(f"{where}/preset", exc.reason) from None
    else:
        spec = raw["model"]
        if not isinstance(spec, dict):
            raise InvalidModelError(f"{where}/model", "a model spec is a JSON object")
    item_id = raw.get("id")
    if item_id is not None and not isinstance(item_id, str):
        raise InvalidModelError(f"{where}/id", "an item id is a string")
    allowed = query_parameters(query)
    params = {k: v for k, v in raw.items() if k not in ("query", "id", *SOURCE_KEYS)}
    for k in params:
        if k not in allowed:
            raise InvalidOptionError(f"{where}/{k}", f"unknown parameter of {query!r}; known: {allowed}")
    return BatchItem(query, spec, params, item_id)


# ========================================================================================== outcomes
@dataclass(frozen=True)
class ItemOutcome:
    """What became of one item: ``status`` one of ``ITEM_STATUSES``; ``result`` (the query's ``to_dict()``) when
    it succeeded, else ``error`` ``{"kind", "pointer", "reason"}``."""

    index: int
    id: str | None
    status: str
    model_id: str | None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    run_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"index": self.index, "id": self.id, "status": self.status, "model_id": self.model_id,
                         "result": self.result, "error": self.error, "run_s": self.run_s})


@dataclass(frozen=True)
class BatchResult:
    """Answer of a batch: one outcome per item, in the items' order."""

    items: tuple[ItemOutcome, ...]
    executor: str
    solve_time: float

    @property
    def counts(self) -> dict[str, int]:
        return {s: sum(1 for o in self.items if o.status == s) for s in ITEM_STATUSES}

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"items": [o.to_dict() for o in self.items], "counts": self.counts,
                         "executor": self.executor, "solve_time": self.solve_time})


def error_of(exc: BaseException, where: str = "") -> dict[str, Any]:
    """An exception as an item error: the client's mistakes with the pointer of the field, the rest by kind."""
    if isinstance(exc, InvalidModelError):
        field_ = exc.field if exc.field not in ("", "/") else ""
        return {"kind": "invalid", "pointer": where + field_, "reason": exc.reason}
    if isinstance(exc, TaskFailed):
        return {"kind": "cancelled" if exc.cancelled else "lost", "pointer": "", "reason": exc.reason}
    if isinstance(exc, CancelledError):
        return {"kind": "cancelled", "pointer": "", "reason": str(exc)}
    kind = "solver" if isinstance(exc, PlannerError) else "internal"
    return {"kind": kind, "pointer": "", "reason": f"{type(exc).__name__}: {exc}"}


# ====================================================================================== the workers
class FactoredHost:
    """A model kept factored (``solver.model.spec.factored_model``: nothing state-sized) where a batch item or a
    service op expects a planner: ``model``, the sensing ``convention``, and ``simulate`` with ``online`` (the
    online planner's episodes, SPEC §10), so an item of the online planner runs as any other."""

    def __init__(self, model: FactoredMDP, convention: str = "decision-full") -> None:
        self.model, self.convention = model, convention

    def online_planner(self, T: int, weights: Sequence[float], seed: int, online: Mapping[str, Any]) -> Any:
        """The ``OnlinePlanner`` of a request's ``online`` parameters; an error of one of them names
        ``/online/<name>``."""
        from .queries.online import OnlinePlanner

        if not isinstance(online, Mapping):
            raise InvalidOptionError("/online", "the online planner's parameters are an object")
        try:
            return OnlinePlanner(self.model, T=T, weights=weights, convention=self.convention, seed=seed, **online)
        except TypeError as exc:  # an unknown parameter
            raise InvalidOptionError("/online", f"unknown parameter of the online planner ({exc})") from None
        except InvalidOptionError as exc:  # a planner parameter sits under /online in the request
            if exc.field.lstrip("/").split("/", 1)[0] in online:
                raise InvalidOptionError("/online" + exc.field, exc.reason) from None
            raise

    def simulate(self, T: int, weights: Sequence[float] = (0.7, 0.3), episodes: int = 1000, seed: int = 0,
                 horizon: int | None = None, online: Mapping[str, Any] | None = None,
                 progress: Progress | None = None) -> SimulationResult:
        """``simulate(fm, planner)`` of the online planner of ``online`` (its draws seeded by ``seed`` too)."""
        from .queries.simulate import simulate

        if online is None:
            raise InvalidOptionError("/online", "a model kept factored is simulated by the online planner: give "
                                                "its parameters (\"online\": {...})")
        pl = self.online_planner(T, weights, seed, online)
        return simulate(self.model, pl, weights=weights, episodes=episodes, seed=seed, horizon=horizon,
                        progress=progress)


def wants_factored(query: str, params: Mapping[str, Any]) -> bool:
    """The one rule of which items keep their model factored (never compiled): simulations of the online
    planner (``simulate`` with ``online``)."""
    return query == "simulate" and params.get("online") is not None


@dataclass
class PlannerState:
    """The warm state of one model id: its planner and its model kept factored (``FactoredHost``), each built on
    first use by the items that need it, or why it could not be."""

    spec: Mapping[str, Any]
    limits: Limits | None = None
    convention: str = "decision-full"
    built: dict[bool, tuple[Any, dict[str, Any] | None]] = field(default_factory=dict)

    def get(self, factored: bool = False) -> tuple[Any, dict[str, Any] | None]:
        """(the planner or the ``FactoredHost``, None) or (None, the error of building it) (never raises)."""
        if factored not in self.built:
            try:
                obj: Any = FactoredHost(factored_model(self.spec, limits=factored_limits(self.limits)),
                                        self.convention) if factored \
                    else Planner(compile_spec(self.spec, limits=self.limits), convention=self.convention)
                self.built[factored] = (obj, None)
            except Exception as exc:  # noqa: BLE001 - reported per item
                self.built[factored] = (None, error_of(exc, "/model"))
        return self.built[factored]

    @property
    def planner(self) -> Planner | None:
        return self.get(False)[0]

    @property
    def error(self) -> dict[str, Any] | None:
        return self.get(False)[1]


def build_planner(spec: Mapping[str, Any], limits: Limits | None = None, convention: str = "decision-full"
                  ) -> PlannerState:
    """The warm state of a spec (built lazily: ``PlannerState.get``; never raises: a bad model is reported by
    every item)."""
    return PlannerState(spec, limits, convention)


def run_query(planner: Planner, query: str, params: dict[str, Any]) -> dict[str, Any]:
    """The default runner: the Planner method of the query kind, its result as JSON (``to_dict``)."""
    method = getattr(planner, QUERIES[query])
    try:
        res = method(**params)
    except TypeError as exc:  # a missing required parameter (unknown ones were refused by parse_item)
        missing = [p for p, v in inspect.signature(method).parameters.items()
                   if v.default is inspect.Parameter.empty and p not in params]
        if missing:
            raise InvalidOptionError(f"/{missing[0]}", f"required by {query!r}") from exc
        raise
    return dict(jsonable(res.to_dict()))


def _run_item(state: PlannerState, runner: Runner, query: str, params: dict[str, Any]) -> dict[str, Any]:
    """Body of one batch task, on the worker holding the model's planner (or its model kept factored, for the
    online planner's items: ``wants_factored``); errors come back as data."""
    t0 = time.perf_counter()
    target, error = state.get(wants_factored(query, params))
    if target is None:
        return {"ok": False, "error": error, "run_s": 0.0}
    try:
        return {"ok": True, "result": runner(target, query, dict(params)), "run_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - one item's failure is that item's status
        return {"ok": False, "error": error_of(exc), "run_s": time.perf_counter() - t0}


# ========================================================================================== the batch
def run_batch(items: Sequence[BatchItem | dict[str, Any]], executor: Executor | None = None,
              runner: Runner = run_query, limits: Limits | None = None, progress: Progress | None = None,
              convention: str = "decision-full") -> BatchResult:
    """Run every (model, query) item; each ends ``succeeded``, ``failed`` (with its error) or ``cancelled``.

    Parameters
    ----------
    items
        ``BatchItem`` objects or their JSON form (``parse_item``); an invalid item fails alone, with the
        pointer ``/<index>/<field>``.
    executor
        Where the items run (default: a ``LocalExecutor``, one item after another in this process).
    runner
        ``runner(planner, query, params) -> dict``: what an item computes (default ``run_query``: the query's
        ``to_dict()``; the service passes its own, which shapes answers as its routes do).  Must be picklable
        for a remote executor.
    limits
        Size limits checked before each model is built.
    progress
        ``progress(fraction of items done, message)``, called every ``POLL_S`` while items run; returning
        ``False`` cancels the items left (they end ``cancelled``).
    convention
        Sensing convention of every planner.
    """
    t0 = time.perf_counter()
    own = executor is None
    ex: Executor = LocalExecutor() if executor is None else executor
    n = len(items)
    outcomes: list[ItemOutcome | None] = [None] * n
    tasks: dict[Task, tuple[int, BatchItem, str]] = {}
    left: dict[str, int] = {}
    try:
        for i, raw in enumerate(items):
            try:
                item = raw if isinstance(raw, BatchItem) else parse_item(raw, f"/{i}")
            except InvalidModelError as exc:  # its pointer already starts with /i
                outcomes[i] = ItemOutcome(i, raw.get("id") if isinstance(raw, dict) else None, "failed", None,
                                          error=error_of(exc))
                continue
            try:
                mid = spec_id(item.spec)
            except InvalidModelError as exc:
                source = "/preset" if isinstance(raw, dict) and "preset" in raw else "/model"
                outcomes[i] = ItemOutcome(i, item.id, "failed", None, error=error_of(exc, f"/{i}{source}"))
                continue
            init = partial(build_planner, item.spec, limits, convention)
            task = ex.submit_keyed(mid, init, _run_item, runner, item.query, dict(item.params))
            tasks[task] = (i, item, mid)
            left[mid] = left.get(mid, 0) + 1
        pending = list(tasks)
        cancelled = False
        while pending:
            done, pending = ex.wait(pending, timeout=POLL_S)
            for task in done:
                i, item, mid = tasks[task]
                outcomes[i] = _outcome(task, i, item, mid)
                left[mid] -= 1
                if left[mid] == 0:
                    ex.release(mid)
            if progress is not None:  # every poll, so that a cancel request is seen while items run
                finished = sum(o is not None for o in outcomes)
                if progress(finished / max(1, n), f"batch: {finished} of {n} items done") is False:
                    cancelled = True
            if cancelled:
                for task in pending:
                    ex.cancel(task)
                for task in pending:
                    i, item, mid = tasks[task]
                    outcomes[i] = ItemOutcome(i, item.id, "cancelled", mid,
                                              error={"kind": "cancelled", "pointer": "", "reason": "batch cancelled"})
                for mid in {tasks[t][2] for t in pending}:
                    ex.release(mid)
                pending = []
    finally:
        if own:
            ex.close()
    assert all(o is not None for o in outcomes)
    return BatchResult(tuple(o for o in outcomes if o is not None), ex.name, time.perf_counter() - t0)


def _outcome(task: Task, i: int, item: BatchItem, mid: str) -> ItemOutcome:
    try:
        answer = task.result()
    except Exception as exc:  # noqa: BLE001 - the executor lost the task (or it was cancelled)
        err = error_of(exc)
        return ItemOutcome(i, item.id, "cancelled" if err["kind"] == "cancelled" else "failed", mid, error=err)
    if answer["ok"]:
        return ItemOutcome(i, item.id, "succeeded", mid, result=answer["result"], run_s=float(answer["run_s"]))
    err = dict(answer["error"])
    if err.get("kind") == "invalid":
        err["pointer"] = f"/{i}" + str(err.get("pointer", ""))
    status = "cancelled" if err.get("kind") == "cancelled" else "failed"
    return ItemOutcome(i, item.id, status, mid, error=err, run_s=float(answer["run_s"]))


# ===================================================================================== sweeps on M_T
@dataclass(frozen=True)
class WeightedPoint:
    """A weighted solve of ``M_T`` as a task returns it: no policy object (it would carry the model back), the
    choice vector instead."""

    T: int
    weights: tuple[float, float]
    status: Status
    objectives: dict[str, float]
    option_at_x0: dict[str, Any]
    choice: np.ndarray
    values: np.ndarray  # Vhat of the returned policy per flat state
    value_error: float
    iterations: int


def _weighted_point(om: OptionModel, T: int, backend: str, tol: float, w: tuple[float, float]) -> WeightedPoint:
    """One cold weighted solve of ``M_T`` (a task: the shared option model arrives resolved)."""
    r = solve_weighted(om.with_T(T), w, backend=backend, tol=tol)
    return WeightedPoint(r.T, r.weights, r.status, dict(r.objectives), r.option_at_x0, r.policy.choice,
                         r.weighted_values, float(r.bound.value_error), int(r.iterations))


def weight_grid(om: OptionModel, w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
                executor: Executor | None = None, backend: str = "dp", tol: float = 1e-9) -> WeightGridResult:
    """The paper's weight sweep (``solver.queries.grid.weight_grid``) with one task per weight.

    Each point is a cold solve (no warm start from the previous point, which would serialise the sweep), so
    its numbers agree with ``multi.weight_grid`` within the certified bounds, and with every executor exactly.
    """
    t0 = time.perf_counter()
    vals = check_task_weights(w_G)
    tol = check_tol(tol)
    ex = LocalExecutor() if executor is None else executor
    try:
        shared = ex.share(om)
        pts = ex.map(_grid_task,
                     [(om.T, backend, tol, (w, 1.0 - w)) for w in vals], shared)
    finally:
        if executor is None:
            ex.close()
    labels = tuple(om.option_labels())
    points = tuple(WeightGridPoint(w, 1.0 - w, p.status, p.objectives, p.option_at_x0,
                                   OptionPolicy(om.model, labels, p.choice)) for w, p in zip(vals, pts))
    return WeightGridResult(om.T, points, time.perf_counter() - t0)


def _grid_task(om: OptionModel, args: tuple[int, str, float, tuple[float, float]]) -> WeightedPoint:
    T, backend, tol, w = args
    return _weighted_point(om, T, backend, tol, w)


@dataclass(frozen=True)
class TSweepResult:
    """The weighted value of ``M_T`` for every ``T`` of a sweep, and the sustaining bound read off it.

    ``T`` is the smallest ``T`` with ``Vhat_{T+1} - Vhat_T <= tol`` at every state (``converged``), else the
    last ``T`` of the sweep.  Each point is a cold solve, one task per ``T``.
    """

    T: int
    converged: bool
    tol: float
    weights: tuple[float, float]
    points: tuple[WeightedPoint, ...]
    max_increments: tuple[float, ...]  # max_x Vhat_{T+1}(x) - Vhat_T(x), for T = 1 .. len(points) - 1
    solve_time: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"T": self.T, "converged": self.converged, "tol": self.tol, "weights": list(self.weights),
                         "values": [{"T": p.T, "status": p.status.value, "objectives": p.objectives,
                                     "option_at_x0": p.option_at_x0, "value_error": p.value_error}
                                    for p in self.points],
                         "max_increments": list(self.max_increments), "solve_time": self.solve_time})


def sweep_T(om: OptionModel, T_max: int = 20, executor: Executor | None = None,
            weights: Sequence[float] = (0.7, 0.3), tol: float = 1e-6, dp_tol: float = 1e-10) -> TSweepResult:
    """Weighted solves of ``M_1 .. M_{T_max}`` in parallel (the option model is extended to ``T_max`` once and
    shared; each task truncates it), then the sustaining bound of ``solver.queries.sustain`` read off the curve.

    Parameters
    ----------
    om
        An option model of the sub-policies (any ``T``).
    T_max
        Largest ``T`` solved.
    executor
        Where the solves run (default: this process).
    weights
        ``(w_G, w_I)``.
    tol
        Absolute tolerance on the element-wise increment of ``Vhat``.
    dp_tol
        Relative accuracy of each weighted solve.
    """
    t0 = time.perf_counter()
    T_max = check_int(T_max, "/T_max")
    tol = check_tol(tol, relative=False)
    w = normalise_weights(weights)
    full = om.with_T(T_max)
    ex = LocalExecutor() if executor is None else executor
    try:
        pts = ex.map(_sweep_task,
                     [(T, dp_tol, w) for T in range(1, T_max + 1)], ex.share(full))
    finally:
        if executor is None:
            ex.close()
    incs = tuple(float((b.values - a.values).max()) for a, b in zip(pts, pts[1:]))
    found = next((T for T, inc in enumerate(incs, start=1) if inc <= tol), None)
    return TSweepResult(found if found is not None else T_max, found is not None, tol, w, tuple(pts), incs,
                        time.perf_counter() - t0)


def _sweep_task(om: OptionModel, args: tuple[int, float, tuple[float, float]]) -> WeightedPoint:
    T, dp_tol, w = args
    return _weighted_point(om, T, "dp", dp_tol, w)




# ============================================================================== online evaluation episodes
EPISODE_CHUNK = QUERY_PARAMS["online"]["chunk"].default  # episodes per task (fixed by the call, not the executor)


def _episode_range(planner: Any, args: tuple[int, int, int, int]) -> EpisodeReturns:
    """One task of ``simulate_episodes``: episodes ``first .. first + count - 1`` of the planner in its own model
    (a shallow copy, so the decisions it records are this task's alone)."""
    import copy

    first, count, seed, horizon = args
    pl = copy.copy(planner)
    return run_episodes(pl.model, pl, count, seed=seed, horizon=horizon, first=first)


def simulate_episodes(fm: FactoredMDP, planner: Any, episodes: int = QUERY_PARAMS["online"]["episodes"].default,
                      seed: int = QUERY_PARAMS["online"]["seed"].default, horizon: int | None = None,
                      executor: Executor | None = None, chunk: int = EPISODE_CHUNK,
                      progress: Progress | None = None) -> SimulationResult:
    """``simulate(fm, planner, ...)`` with its episodes run as tasks on an executor (SPEC §10).

    In a factored model episode ``e`` draws from the generator of ``(seed, e)`` and its decisions are keyed
    ``(e, time)``, so a range of episodes gives the same returns wherever it runs: the ranges of ``chunk``
    episodes (the last one shorter) are concatenated in episode order and summarised once, the answer of
    ``simulate`` at the planner's weights to the last bit (timings aside) on every executor, for every number of
    workers and every ``chunk``.  The planner is shared once (``Executor.share``).  ``progress(fraction of ranges
    done, message)`` returning ``False`` cancels the ranges left.
    """
    t0 = time.perf_counter()
    if not isinstance(fm, FactoredMDP) or getattr(planner, "model", None) is not fm:
        raise InvalidOptionError("/policy", "simulate_episodes runs an online planner in its own factored model "
                                            "(planner.model)")
    E = check_int(episodes, "/episodes", 1, MAX_EPISODES)
    seed = check_int(seed, "/seed", 0)
    chunk = check_int(chunk, "/chunk", 1)
    h = horizon_for(fm) if horizon is None else check_int(horizon, "/horizon")
    own = executor is None
    ex: Executor = LocalExecutor() if executor is None else executor
    ranges = [(first, min(chunk, E - first), seed, h) for first in range(0, E, chunk)]
    try:
        shared = ex.share(planner)
        tasks = [ex.submit(_episode_range, shared, r) for r in ranges]
        pending = list(tasks)
        while pending:
            _, pending = ex.wait(pending, timeout=POLL_S)
            done = len(tasks) - len(pending)
            if progress is not None and progress(done / len(tasks), f"episodes: {done} of {len(tasks)} ranges "
                                                                    f"done") is False:
                for t in pending:
                    ex.cancel(t)
                raise CancelledError("cancelled by the caller")
        parts = [t.result() for t in tasks]
    finally:
        if own:
            ex.close()
    return summarise(fm, planner, parts, planner.weights, seed, h, time.perf_counter() - t0)


__all__ = ["EPISODE_CHUNK", "QUERIES", "BatchItem", "BatchResult", "ItemOutcome", "TSweepResult", "WeightedPoint",
           "build_planner", "parse_item", "run_batch", "run_query", "simulate_episodes", "sweep_T",
           "weight_grid"]
