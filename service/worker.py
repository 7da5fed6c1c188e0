"""Code that runs inside a solver process: resolve the model, keep Planner objects in an LRU, call one solver
function per task, and return its typed answer.  No numerics here: every number comes from ``solver``.

A task is a ``service.tasks.Task`` (op, model source, the op's typed params); the answer a
``service.answers.Answer``: ``Solved`` (the op's result, a planning query's as its response model, and its
``Meta``), ``Failed`` (a ``TaskError`` naming its kind and JSON pointer) or ``Deferred``.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from typing import Any

from cachetools import LRUCache
from pydantic import ValidationError

from . import controller_ops
from . import executor as cluster
from .answers import Answer, Deferred, Failed, Meta, Solved, TaskError, typed_result
from .tasks import (
    PARAMS,
    BatchParams,
    ConstrainedParams,
    ControllerParams,
    DescribeParams,
    Params,
    ParetoParams,
    PolicyParams,
    SimulateParams,
    SleepParams,
    SolveParams,
    SustainParams,
    Task,
    TaskBudgetParams,
    TaskM0Params,
    TaskParetoParams,
    TaskSimulateParams,
    TaskSustainParams,
    TaskWeightedParams,
    cache_scope,
)

log = logging.getLogger("attnplan.worker")

ProgressFn = Callable[[float, str], "bool | None"]


class _Where(Exception):
    """Wraps an error with the request location it belongs to."""

    def __init__(self, where: str, exc: BaseException) -> None:
        super().__init__(str(exc))
        self.where, self.exc = where, exc


# ----------------------------------------------------------------------------------- solver access
def _solver() -> Any:
    import solver

    return solver


def spec_identity(spec: dict[str, Any]) -> str:
    """The model id: ``solver.model.spec.spec_id``, the hash of the spec's canonical form."""
    from solver.model.spec import spec_id

    return str(spec_id(spec))


def _limits(limits: dict[str, int]) -> Any:
    """A ``solver.model.spec.Limits`` from the service's settings."""
    from solver.model.spec import Limits

    return Limits(**limits)


def _load_model(spec: dict[str, Any], limits: dict[str, int]) -> Any:
    """``solver.load_model`` with the service's limits."""
    from solver.common.errors import InvalidModelError

    if not isinstance(spec, dict):
        raise InvalidModelError("", "a model spec is a JSON object")
    return _solver().load_model(spec, limits=_limits(limits))


def _dict(res: Any) -> dict[str, Any]:
    from solver.common.results import jsonable

    return dict(jsonable(res.to_dict()))


# ------------------------------------------------------------------------------------ the cache
class PlannerCache:
    """Planner objects by model id, least recently used evicted first (build once, query many)."""

    def __init__(self, size: int, limits: dict[str, int], convention: str = "decision-full") -> None:
        self.size, self.limits, self.convention = size, limits, convention
        self._lru: LRUCache[str, Any] = LRUCache(size)
        self._preset_ids: dict[str, str] = {}

    def resolve(self, source: dict[str, Any]) -> tuple[str, str, dict[str, Any] | None]:
        """(model id, cache key, spec or None if the planner is already cached) of a task's model source."""
        if source.get("preset") is not None:
            name = source["preset"]
            key = str(cache_scope(source))
            if name in self._preset_ids and key in self._lru:
                return self._preset_ids[name], key, None
            spec = _solver().preset_spec(name)
            self._preset_ids[name] = spec_identity(spec)
            return self._preset_ids[name], key, spec
        spec = source["spec"]
        mid = source.get("id") or spec_identity(spec)
        key = str(cache_scope(source, mid))
        return mid, key, (None if key in self._lru else spec)

    def get(self, source: dict[str, Any], factored: bool = False) -> tuple[str, Any, bool]:
        """(model id, Planner, cache hit); ``factored``: the model kept factored instead (``FactoredHost``, for
        the online planner: nothing state-sized is built, so the state limit does not apply)."""
        where = source.get("where", "/model")
        try:
            mid, key, spec = self.resolve(source)
            if factored:
                key += "#factored"
                if key in self._lru:
                    return mid, self._lru[key], True
                if spec is None:  # the planner is cached: the spec is read again
                    spec = _solver().preset_spec(source["preset"]) if source.get("preset") is not None \
                        else source["spec"]
                planner: Any = _factored_host(spec, self.limits, self.convention)
            elif spec is None:
                return mid, self._lru[key], True
            else:
                planner = _solver().Planner(_load_model(spec, self.limits), convention=self.convention)
        except Exception as exc:  # noqa: BLE001 - every failure to read the client's model is the client's
            raise _Where(where, exc) from exc
        self._lru[key] = planner
        return mid, planner, False


def _factored_host(spec: dict[str, Any], limits: dict[str, int], convention: str) -> Any:
    """``solver.batch.FactoredHost`` of a spec kept factored under the service's caps on its tables (no state
    limit: ``solver.model.spec.factored_limits``)."""
    from solver.batch import FactoredHost
    from solver.common.errors import InvalidModelError
    from solver.model.spec import factored_limits, factored_model

    if not isinstance(spec, dict):
        raise InvalidModelError("", "a model spec is a JSON object")
    return FactoredHost(factored_model(spec, limits=factored_limits(_limits(limits))), convention)


def _online(task: Task) -> bool:
    """A task of the online planner (a controller or episodes): its model is kept factored
    (``PlannerCache.get(factored=True)``)."""
    return isinstance(task.params, ControllerParams | SimulateParams) and task.params.online is not None


def summary_of(planner: Any) -> dict[str, Any]:
    return dict(planner.model.summary())


def estimate_work(summary: dict[str, Any], op: str, params: Params) -> float:
    """Work estimate ``states x T x modes`` (times the extra factor of the query kind).  Online episodes enumerate
    no state: their particle-steps, ``episodes x decisions x simulations x depth`` with ``depth`` the rollouts'
    (default ``solver.queries.online.default_depth``) and an episode's decisions taken as ``depth / T``, counted
    ten units each (a particle-step costs about ten times a state of a DP sweep)."""
    online = getattr(params, "online", None)
    if online is not None:
        from solver.common.params import QUERY_PARAMS
        from solver.queries.online import default_depth

        T = float(getattr(params, "T", 1) or 1)
        depth = float(online.get("depth") or default_depth(float(summary["gamma"])))
        sims = float(online.get("simulations", QUERY_PARAMS["online"]["simulations"].default))
        return 10.0 * float(getattr(params, "episodes", 1)) * max(1.0, depth / T) * sims * depth
    states = float(summary.get("n_states", 1))
    modes = float(max(1, len(summary.get("modes", [])) or 1))
    T = float(getattr(params, "T", None) or getattr(params, "T_max", None) or 1)
    factor = {"pareto": 4.0, "constrained": 4.0, "sustaining_bound": 1.0, "task_pareto": 4.0, "task_budget": 4.0,
              "simulate": 1.0 + float(getattr(params, "episodes", 0)) / 1000.0}.get(op, 1.0)
    return states * T * modes * factor


# ------------------------------------------------------------------------------------- the ops
def _policy_view(policy: Any, params: PolicyParams) -> dict[str, Any]:
    """Option at x0, lookups of the listed states, and an optional table, on the user's values."""
    out: dict[str, Any] = {"option_at_x0": None, "lookups": [], "table": None, "table_truncated": False}
    if policy is None:
        return out
    out["option_at_x0"] = _jsonable(policy.at_initial())
    lookups = []
    for i, state in enumerate(params.lookups or []):
        try:
            lookups.append({"state": state, "option": _jsonable(policy.lookup(state))})
        except Exception as exc:  # noqa: BLE001
            field = getattr(exc, "field", "")
            field = field[len("/state"):] if field.startswith("/state") else ""
            raise _Where(f"/lookups/{i}" + field, exc) from exc
    out["lookups"] = lookups
    limit = params.table_limit
    if limit:
        rows = policy.table(limit=limit + 1)
        out["table_truncated"] = len(rows) > limit
        out["table"] = _jsonable(rows[:limit])
    return out


def _check_lookups(planner: Any, params: Params) -> None:
    """Each listed state names a state of the model (``CompiledMDP.state_index``, the rule ``policy.lookup``
    applies), checked before the query runs: a bad lookup is a 422 before any solve, not after it."""
    for i, state in enumerate(getattr(params, "lookups", None) or []):
        try:
            planner.model.state_index(state)
        except Exception as exc:  # noqa: BLE001
            field = getattr(exc, "field", "")
            field = field[len("/state"):] if field.startswith("/state") else ""
            raise _Where(f"/lookups/{i}" + field, exc) from exc


def _jsonable(x: Any) -> Any:
    from solver.common.results import jsonable

    return jsonable(x)


def _weights(params: SolveParams | SustainParams | SimulateParams | TaskWeightedParams | TaskSustainParams
             | TaskSimulateParams) -> tuple[float, float]:
    w = params.weights
    return float(w[0]), float(w[1])


def op_describe(planner: Any, params: DescribeParams, progress: ProgressFn) -> dict[str, Any]:
    return {}  # the model's summary is in every answer's meta; its canonical spec is added by _run_on


def _canonical(spec: Any) -> Any:
    """The canonical form of a spec (defaults written out), as stored for GET /v1/models/{id}."""
    from solver.model.spec import canonical_spec

    return canonical_spec(spec) if spec is not None else None


def op_solve(planner: Any, params: SolveParams, progress: ProgressFn) -> dict[str, Any]:
    return solve_view(planner.solve(T=params.T, weights=_weights(params), backend=params.backend,
                                    tol=params.tol, progress=progress), params)


def solve_view(res: Any, params: SolveParams) -> dict[str, Any]:
    """The answer of a weighted solve (a ``solver.queries.weighted.AttentionResult``), solved alone or in a block."""
    out = _dict(res)
    # Lists of typed items from the solver's structured values (a generated client reads them as attributes).
    out["option_usage"] = [u._asdict() for u in res.policy.usage_items()]
    out["policy"] = _policy_view(res.policy, params)
    return out


def op_constrained(planner: Any, params: ConstrainedParams, progress: ProgressFn) -> dict[str, Any]:
    res = planner.constrained(T=params.T, maximize=params.maximize,
                              bounds=[(b["objective"], b["op"], b["value"]) for b in params.bounds],
                              method=params.method, tol=params.tol, progress=progress)
    out = _dict(res)
    for item, component in zip(out["mixture"], res.mixture):
        item["policy"] = _policy_view(component.policy, params)  # each deterministic policy, on the user's values
    out["best_achievable"] = [_jsonable(b._asdict()) for b in res.achievable]
    if res.slack:  # per bound, in the order of the bounds
        out["info"]["bound_slack"] = [{**b, "slack": _jsonable(s)} for b, s in zip(out["bounds"], res.slack,
                                                                                   strict=True)]
    out["policy"] = _policy_view(res.policy, params)
    return out


def op_pareto(planner: Any, params: ParetoParams, progress: ProgressFn) -> dict[str, Any]:
    res = planner.pareto(T=params.T, objectives=tuple(params.objectives), tol=params.tol, progress=progress,
                         executor=cluster.pricing_executor())
    out = _dict(res)
    for vd, v in zip(out["vertices"], res.vertices):
        vd["policy"] = _policy_view(v.policy, params)  # each vertex's deterministic policy, on the user's values
    return out


def op_sustaining_bound(planner: Any, params: SustainParams, progress: ProgressFn) -> dict[str, Any]:
    res = planner.sustaining_bound(T_max=params.T_max, tol=params.tol, weights=_weights(params),
                                   progress=progress)
    return _dict(res)


def op_simulate(planner: Any, params: SimulateParams, progress: ProgressFn) -> dict[str, Any]:
    if params.online is not None:  # ``planner`` is the model kept factored (``solver.batch.FactoredHost``)
        return _dict(planner.simulate(T=params.T, weights=_weights(params), episodes=params.episodes,
                                      seed=params.seed, online=params.online, progress=progress))
    res = planner.simulate(T=params.T, weights=_weights(params), episodes=params.episodes, seed=params.seed,
                           progress=progress)
    return {"kind": "estimate", **_dict(res)}


# --------------------------------------------------------------------- temporal tasks (SPEC §9)
def _task_weights(weights: list[float]) -> list[float]:
    """A task query's (w_P, w_K) as the answer states them (normalised: the library's rule, ``_weights``)."""
    s = float(weights[0]) + float(weights[1])
    return [float(weights[0]) / s, float(weights[1]) / s] if s > 0 else [float(w) for w in weights]


def _task_solved(res: Any) -> dict[str, Any]:
    """A ``TaskResult``'s answer fields (``schemas._TaskSolved``), its decision at x0 apart."""
    out = _dict(res)
    out.pop("decision_at_x0")
    out["timings"] = {"solve_time": res.solve_time}
    return out


def op_task_m0(planner: Any, params: TaskM0Params, progress: ProgressFn) -> dict[str, Any]:
    res = planner.task_m0(params.objective, tol=params.tol, progress=progress)
    return {**_task_solved(res), "objective": params.objective, "decision_at_x0": _jsonable(res.policy.at_initial())}


def op_task_weighted(planner: Any, params: TaskWeightedParams, progress: ProgressFn) -> dict[str, Any]:
    res = planner.task_weighted(params.T, _weights(params), tol=params.tol, progress=progress)
    return {**_task_solved(res), "option_at_x0": _jsonable(res.policy.at_initial()),
            "policy": _policy_view(res.policy, params)}


def _vertex_weights(r: Any) -> list[float]:
    return [float(r.weights.get("P", 0.0)), -float(r.weights.get("K", 0.0))]


def op_task_pareto(planner: Any, params: TaskParetoParams, progress: ProgressFn) -> dict[str, Any]:
    f = planner.task_pareto(params.T, tol=params.tol, progress=progress)
    vertices = [{"P": v.objectives["P"], "K": v.objectives["K"], "weights": _vertex_weights(v),
                 "option_at_x0": v.policy.at_initial(), "policy": _policy_view(v.policy, params)} for v in f.vertices]
    return dict(_jsonable({"status": f.status, "T": params.T, "tol": params.tol, "error": f.error,
                           "n_vertices": len(vertices), "vertices": vertices,
                           "outer": [{"w_P": wp, "w_K": wk, "bound": b} for wp, wk, b in f.outer],
                           "n_solves": f.solves, "solve_time": f.solve_time,
                           "timings": {"solve_time": f.solve_time}}))


def op_task_budget(planner: Any, params: TaskBudgetParams, progress: ProgressFn) -> dict[str, Any]:
    b = planner.task_budget(params.T, params.budget, tol=params.tol, progress=progress)
    mixture = [{"probability": p, "P": v.objectives["P"], "K": v.objectives["K"],
                "option_at_x0": v.policy.at_initial(), "policy": _policy_view(v.policy, params)} for p, v in b.mixture]
    return dict(_jsonable({"status": b.status, "T": params.T, "budget": b.budget, "P": b.P, "K": b.K,
                           "error": b.front.error, "mixture": mixture,
                           "timings": {"solve_time": b.front.solve_time}}))


def op_task_sustain(planner: Any, params: TaskSustainParams, progress: ProgressFn) -> dict[str, Any]:
    res = planner.task_sustain(_weights(params), T_max=params.T_max, increment=params.increment, progress=progress)
    curve = [{"T": r.T, "status": r.status, "value": r.value, "upper": r.upper, "objectives": r.objectives}
             for r in res.curve]
    return dict(_jsonable({"status": res.status, "T": res.T, "converged": res.converged, "T_max": params.T_max,
                           "increment": params.increment, "weights": _task_weights(params.weights),
                           "curve": curve}))


def op_task_simulate(planner: Any, params: TaskSimulateParams, progress: ProgressFn) -> dict[str, Any]:
    res, sim = planner.simulate_task(params.T, _weights(params), episodes=params.episodes, seed=params.seed,
                                     tol=params.tol, horizon=params.horizon, progress=progress)
    d = _dict(sim)
    trace = [{**step, "option": None if step["option"] is None else {"mode": step["option"][0],
                                                                       "t": step["option"][1]}}
             for step in d["trace"]]
    estimates = {k: {"mean": d[k][0], "ci95": d[k][1:]} for k in ("P", "K", "steps")}
    return {"kind": "estimate", "T": params.T, "weights": _task_weights(params.weights), "episodes": sim.episodes,
            "seed": params.seed, "horizon": d["horizon"], "estimates": estimates,
            "computed": {"P": _jsonable(res.objectives["P"]), "K": _jsonable(res.objectives["K"])},
            "unfinished": d["unfinished"], "trace": trace, "solve_time": res.solve_time,
            "timings": {"solve_time": res.solve_time}}


def op_sleep(params: SleepParams, progress: ProgressFn) -> dict[str, Any]:
    """Test hook (``ATTNPLAN_TEST_HOOKS``): sleep, reporting progress every 50 ms; ``ignore_cancel`` never stops;
    ``crash_marker``: the process dies at once (``"always"``, or the first time, when the marker file is absent);
    ``journal``: append ``tag`` to that file on completion (benchmarks/fault_service.py counts executions)."""
    from solver.common.errors import CancelledError

    seconds = float(params.seconds)
    crash = params.crash_marker
    if crash == "always" or (crash and not os.path.exists(crash)):  # die like a segfault (kill -9 of a solver)
        if crash != "always":
            open(crash, "w").close()  # the next attempt finds the marker and sleeps
        os._exit(137)
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < seconds:
        if progress(elapsed / seconds, "sleeping") is False and not params.ignore_cancel:
            raise CancelledError("cancelled by the caller")
        time.sleep(0.05)
    if params.journal:  # the fault script counts completed executions per tag
        with open(params.journal, "a") as f:
            f.write(f"{params.tag}\n")
    return {"slept": seconds}


# op -> the function answering it on a planner: (planner, the op's params, progress) -> the op's JSON result
OPS: dict[str, Callable[[Any, Any, ProgressFn], dict[str, Any]]] = {
    "describe": op_describe, "solve": op_solve, "constrained": op_constrained, "pareto": op_pareto,
    "sustaining_bound": op_sustaining_bound, "simulate": op_simulate,
    "task_m0": op_task_m0, "task_weighted": op_task_weighted, "task_pareto": op_task_pareto,
    "task_budget": op_task_budget, "task_sustain": op_task_sustain, "task_simulate": op_task_simulate,
    **controller_ops.OPS,  # the runtime controller's calls (service/controller_ops.py)
}


# --------------------------------------------------------------------------------- task runner
def _error(exc: BaseException, where: str) -> TaskError:
    from solver.common.errors import CancelledError, InvalidModelError, ModelTooLargeError, PlannerError

    if isinstance(exc, InvalidModelError):
        return TaskError("too_large" if isinstance(exc, ModelTooLargeError) else "invalid", exc.reason, where,
                         exc.field)
    if isinstance(exc, CancelledError):
        return TaskError("cancelled", str(exc))
    if isinstance(exc, PlannerError):
        return TaskError("solver", f"{type(exc).__name__}: {exc}")
    return TaskError("internal", f"{type(exc).__name__}: {exc}",
                     traceback=tuple(traceback.format_exception(exc)[-3:]))


def _to_cluster(task: Task) -> bool:
    """A planning job that the configured executor runs on the Ray cluster (``op_job_on_cluster``)."""
    return task.job and task.op in cluster.CLUSTER_OPS and not _online(task) and cluster.on_cluster()


def run_task(cache: PlannerCache, task: Task, progress: ProgressFn) -> Answer:
    """Run one task; never raises (errors come back as data)."""
    t0 = time.perf_counter()
    params = task.params
    try:
        if isinstance(params, SleepParams):
            return Solved(op_sleep(params, progress))
        if isinstance(params, BatchParams):  # many models: the items' planners live on the executor (``op_batch``)
            return Solved(op_batch(params, progress, cache.limits))
        if _to_cluster(task):  # ATTNPLAN_EXECUTOR=ray (``op_batch``)
            answer = op_job_on_cluster(task, progress, cache.limits)
            if answer is not None:
                return answer
    except Exception as exc:  # noqa: BLE001
        return Failed(_error(exc, ""))
    return run_tasks(cache, [task], progress, t0)[0]


def run_tasks(cache: PlannerCache, tasks: list[Task], progress: ProgressFn,
              t0: float | None = None, on_answer: Callable[[int, Answer], None] | None = None
              ) -> list[Answer]:
    """Tasks on one model (one ``coalesce_key`` when more than one), answer ``i`` for ``tasks[i]`` exactly as it
    would be alone: the model is loaded once, the batch's weighted solves are solved as the columns of one block
    where that answers each column bit for bit as alone (``_solve_block``), then each task's answer is shaped
    (and any other task run) in turn.  A task in a block gets the answer it gets alone on the planner as the block
    found it (a lone solve's warm start comes from the weights solved before it; a block's columns all start
    from the weights solved before the block).  ``on_answer(i, answer)`` is called as each answer is ready (the
    solver process sends it at once, so a request does not wait for batch-mates that run after it).  Never
    raises."""
    def emit(i: int, answer: Answer) -> Answer:
        if on_answer is not None:
            on_answer(i, answer)
        return answer

    if tasks[0].op == "sleep" or (len(tasks) > 1 and any(_to_cluster(t) for t in tasks)):
        # each on its own path (the test hook's sleeps, jobs for the cluster), one after the other
        return [emit(i, run_task(cache, task, progress)) for i, task in enumerate(tasks)]
    t0 = time.perf_counter() if t0 is None else t0
    where = (tasks[0].source or {}).get("where", "/model")
    try:
        mid, planner, hit = cache.get(tasks[0].source or {}, factored=_online(tasks[0]))
    except _Where as w:
        err = _error(w.exc, w.where)
        if err.kind == "internal":
            # The loader choked on the client's document without a clean InvalidModelError: still the
            # client's mistake (422), never a 500; the message says what the loader tripped over.
            err = TaskError("invalid", err.reason, where)
        return [emit(i, Failed(err)) for i in range(len(tasks))]
    except Exception as exc:  # noqa: BLE001
        return [emit(i, Failed(_error(exc, ""))) for i in range(len(tasks))]
    t_model = time.perf_counter() - t0
    shared = Meta(model_id=mid, cache_hit=hit, model_s=t_model, batch_size=len(tasks) if len(tasks) > 1 else None)
    t_block = time.perf_counter()
    solved = _solve_block(planner, tasks, progress)
    share = (time.perf_counter() - t_block) / max(1, len(solved))  # each column's part of the block's time
    out = []
    for i, task in enumerate(tasks):
        meta = replace(shared, block_size=len(solved)) if i in solved else shared
        out.append(emit(i, _run_on(planner, task, progress, meta, time.perf_counter(), solved.get(i),
                                   share if i in solved else 0.0)))
    return out


def _solve_block(planner: Any, tasks: list[Task], progress: ProgressFn) -> dict[int, Any]:
    """The weighted solves of a batch (one ``coalesce_key``: one ``M_T``, backend and tolerance) solved by one
    ``Planner.solve_many`` call, each sparse product serving every column: task index -> its result (or the
    ``CancelledError`` that stopped the block).  Only where the option model answers a block's columns bit for
    bit as alone (``OptionModel.exact_block_columns``, the solver's rule); tasks with invalid weights, or that
    become jobs (``_estimate``), stay out, and if the block fails otherwise every task runs alone (and gets its
    own error): what is not returned here runs alone in ``_run_on``."""
    from solver.common.checks import normalise_weights
    from solver.common.errors import CancelledError

    solves = [t.params for t in tasks if isinstance(t.params, SolveParams)]
    if len(tasks) < 2 or len(solves) < len(tasks):
        return {}
    params = solves[0]
    members: list[int] = []
    try:
        if not planner.option_model(params.T, progress).exact_block_columns:
            return {}
        for i, one in enumerate(solves):
            try:
                normalise_weights(_weights(one))
            except Exception:  # noqa: BLE001 - answered alone, with its own error
                continue
            est = _estimate(planner, tasks[i])
            if est is None or est <= float(tasks[i].async_threshold or 0.0):  # not one to become a job
                members.append(i)
        if len(members) < 2:
            return {}
        results = planner.solve_many(params.T, [_weights(solves[i]) for i in members],
                                     backend=params.backend, tol=params.tol, progress=progress)
    except CancelledError as exc:  # the pool cancels a batch's work only when none of its tasks waits any more
        return {i: exc for i in (members or range(len(tasks)))}
    except Exception:  # noqa: BLE001 - each task alone then says what is wrong with it
        return {}
    return dict(zip(members, results, strict=True))


def _estimate(planner: Any, task: Task) -> float | None:
    """The task's work estimate if it has an ``async_threshold`` (else None); above the threshold the task is
    answered ``Deferred`` (the route then makes it a job)."""
    if task.async_threshold is None:
        return None
    return estimate_work(summary_of(planner), task.op, task.params)


def _run_on(planner: Any, task: Task, progress: ProgressFn, meta: Meta,
            t_start: float, solved: Any = None, solved_s: float = 0.0) -> Answer:
    """One task's op on its loaded planner (``run_tasks``); ``solved``: its weighted solve's result from a block
    (``_solve_block``, which took ``solved_s`` of its time), else the op runs here.  Never raises."""
    op = task.op
    params = task.params
    where = (task.source or {}).get("where", "/model")
    try:
        _check_lookups(planner, params)  # every field is checked before the work starts (or becomes a job)
        est = _estimate(planner, task)
        if est is not None:
            meta = replace(meta, estimate=est)
            if est > float(task.async_threshold or 0.0):
                return Deferred(est, meta)
        spec = None
        try:
            if isinstance(solved, BaseException):
                raise solved
            if solved is None:
                out = OPS[op](planner, params, progress)
            else:  # a column of _solve_block's, which takes weighted solves only
                assert isinstance(params, SolveParams)
                out = solve_view(solved, params)
            if op == "describe":
                spec = _canonical((task.source or {}).get("spec"))
        except _Where:
            raise
        except Exception as exc:  # noqa: BLE001
            # An error naming a query parameter (e.g. /T, /bounds/0) points into the query; any other field
            # is a part of the model, so it is prefixed by where the model sat in the request.
            field = str(getattr(exc, "field", "") or "")
            head = field.lstrip("/").split("/", 1)[0]
            raise _Where("" if (not field or head in type(params).names()) else where, exc) from exc
        meta = replace(meta, summary=summary_of(planner), solve_s=time.perf_counter() - t_start + solved_s)
        try:
            return Solved(typed_result(op, out, meta), meta, spec)
        except ValidationError as exc:  # the solver's answer does not fit its response model: its error, said
            log.error("the %s answer does not fit its response model: %s", op, exc)
            return Failed(TaskError("solver_error", f"the solver's answer does not fit the {op} response model "
                                    f"({exc.error_count()} errors)"), meta)
    except _Where as w:
        return Failed(_error(w.exc, w.where))
    except Exception as exc:  # noqa: BLE001
        return Failed(_error(exc, ""))


# ------------------------------------------------------------------------- jobs on the cluster
def _actor_cache(limits: dict[str, int]) -> Any:
    """The warm state of a model id on a planner actor: a one-model ``PlannerCache``."""
    return PlannerCache(1, limits)


def _run_on_actor(cache: Any, task: Task, progress: Any = None) -> Answer:
    """A job's task on a planner actor: ``run_task`` as the solver process runs it, a Pareto search's rounds
    priced on the cluster through the actor's own connection; its progress goes to ``progress`` (a ``_Reporter``
    of the job's box)."""
    from solver.run.executor import RayExecutor

    if cluster.pricing_executor() is None:
        cluster.price_on(RayExecutor())  # Ray is initialised in an actor: its connection is reused
    return run_task(cache, task, progress or _keep_going)


def op_job_on_cluster(task: Task, progress: Any, limits: dict[str, int]) -> Answer | None:
    """Run a planning job on the planner actor of its model id and wait for it (bounded polls reporting
    progress); a cancel request cancels the call and, recursively, the tasks it started (a Pareto round's).
    ``None`` when the model cannot be named (its spec is not even hashable): the solver process then runs the
    task and reports the client's mistake as it always does."""
    from solver.common.errors import CancelledError
    from solver.run.executor import TaskFailed

    source = dict(task.source or {})
    try:
        if source.get("preset") is not None:
            from solver import preset_spec

            key = spec_identity(preset_spec(source["preset"]))
        else:
            key = source.get("id") or spec_identity(source["spec"])
    except Exception:  # noqa: BLE001 - a model that cannot even be named: the solver process reports why
        return None
    ex, _ = cluster.executor_for("ray", cluster.configured()[1])
    box = cluster.Box(on_ray=getattr(ex, "name", "") == "ray")
    # "job:" keeps these states (a PlannerCache, kept warm for the model's next jobs: the actors' LRU of 8) apart
    # from a batch's (a PlannerState, dropped after the batch's last item of the model)
    scope = cache_scope(source, key) if source.get("preset") is None else key  # a tenant's model: its own actor
    call = ex.submit_keyed(f"job:{scope}", partial(_actor_cache, limits), _run_on_actor,
                           replace(task, job=False), box.reporter())
    where = f"on the Ray cluster (planner actor of model {key[:12]})"
    try:
        while True:
            done, _ = ex.wait([call], timeout=cluster.POLL_S)
            if done:
                break
            try:
                fraction, said = box.latest()
            except Exception:  # noqa: BLE001 - the box is unreachable for a moment: report what is known
                fraction, said = 0.0, ""
            if progress(fraction, f"{said}, {where}" if said else f"running {where}") is False:
                box.cancel()  # the actor's progress callback stops the job at its next report ...
                ex.cancel(call)  # ... or the call is removed from the actor's queue before it starts
                raise CancelledError("cancelled by the caller")
        progress(1.0, f"done {where}")
        answer: Answer = call.result()
        return answer
    except TaskFailed as exc:
        if exc.cancelled:
            raise CancelledError("cancelled by the caller") from None
        raise


def _keep_going(fraction: float, message: str = "") -> bool:
    """An item's own progress is not reported (the batch reports items done); cancelling is per item."""
    return True


def service_runner(planner: Any, query: str, params: dict[str, Any]) -> dict[str, Any]:
    """One batch item: the route's own solver op (``OPS``) on the query's typed params, so an item's result is
    what ``POST /v1/<query>`` answers (without the envelope of model id, cache flag and timings)."""
    return dict(OPS[query](planner, PARAMS[query].of(params), _keep_going))


def op_batch(params: BatchParams, progress: Any, limits: dict[str, int]) -> dict[str, Any]:
    """The ``batch`` task of a job: every item on the configured executor, per-item statuses and results;
    ``progress`` (the job's) after each item, and its cancel request cancels the items left."""
    from solver.batch import BatchItem, run_batch
    from solver.model.spec import Limits

    items = [BatchItem(i["query"], i["spec"], i["params"], i.get("id")) for i in params.items]
    ex, close = cluster.executor_for(*cluster.configured())
    try:
        res = run_batch(items, ex, runner=service_runner, limits=Limits(**limits), progress=progress)
    finally:
        if close:
            ex.close()
    if res.counts["cancelled"] and progress(1.0, "batch cancelled") is False:
        from solver.common.errors import CancelledError

        raise CancelledError("the batch was cancelled")
    return dict(res.to_dict())


def _die_with_parent() -> None:
    """A solver process must not outlive its server (e.g. after ``kill -9``): watch the parent pid."""
    parent = os.getppid()
    try:  # Linux: the kernel kills us when the parent dies
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def worker_main(conn: Any, config: dict[str, Any]) -> None:
    """Entry point of a solver process: warm the presets, then answer tasks until the pipe closes.

    Messages in: ``("task", id, task)``, ``("tasks", id, [task, ...])`` (a batch of one ``coalesce_key``),
    ``("cancel", id)`` (read by the progress callback while a task runs), ``None`` (stop).  Messages out:
    ``("ready", {"threads": n})``, ``("progress", (id, fraction, message))``, ``("part", (id, i, answer))`` (answer
    ``i`` of a batch, as soon as it is ready), ``("done", (id, answer))`` (``None`` for a batch).
    """
    logging.basicConfig(level=logging.WARNING)
    if config.get("threads") is not None:
        _solver().set_threads(int(config["threads"]))
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the server, which stops us in order
    cache = PlannerCache(config["cache_size"], config["limits"])
    cluster.configure(config.get("executor", "local"), config.get("ray_address"))
    for module in config.get("preload", ()):  # the LP backend's imports take seconds: pay them before the first query
        try:
            importlib.import_module(module)
        except ImportError:
            pass
    for name in config.get("warm_presets", []):
        try:  # build the planner and its option model for the preset's own query
            _, planner, _ = cache.get({"preset": name, "where": "/preset"})
            query: dict[str, Any] = _solver().preset_query(name)
            Ts = query.get("T", [1])
            planner.solve(T=max(Ts) if isinstance(Ts, list) else int(Ts),
                          weights=tuple(query.get("weights", (0.7, 0.3))))
        except Exception:  # noqa: BLE001 - a preset that fails to build is reported by /readyz, not fatal
            log.exception("could not warm preset %s", name)
    conn.send(("ready", {"threads": _solver().mode_threads()}))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        if msg[0] not in ("task", "tasks"):  # a late cancel of a task that already finished
            continue
        kind, task_id, task = msg
        held = kind == "task" and task.job and config.get("hold")  # the test hook (settings.test_hold)
        progress = _Progress(conn, task_id, hold=str(held) if held else None)
        answer: Any = None
        try:
            if kind == "task":
                answer = run_task(cache, task, progress)
            else:  # each answer goes out as soon as it is ready; "done" then closes the batch
                def send_part(i: int, one: Answer, tid: str = task_id) -> None:
                    conn.send(("part", (tid, i, one)))

                run_tasks(cache, task, progress, on_answer=send_part)
        except (OSError, EOFError):
            return
        try:
            conn.send(("done", (task_id, answer)))
        except (OSError, EOFError):
            return


HOLD_MAX_S = 120.0  # the test hook's longest hold (settings.test_hold)


class _Progress:
    """The solver's progress callback: forwards progress (at most every 0.2 s) and reports a cancel request."""

    def __init__(self, conn: Any, task_id: str, hold: str | None = None) -> None:
        self.conn, self.task_id = conn, task_id
        self.cancelled = False
        self.last = 0.0
        self.hold = hold  # the test hook: wait at the first report until this file exists (or a cancel comes)

    def _poll(self) -> None:
        try:
            while not self.cancelled and self.conn.poll(0):
                msg = self.conn.recv()
                if msg is None or (msg[0] == "cancel" and msg[1] == self.task_id):
                    self.cancelled = True
        except (EOFError, OSError):
            self.cancelled = True

    def _held(self) -> None:
        """Wait (at most ``HOLD_MAX_S``) until the hold file exists or the task is cancelled; once per task."""
        hold, self.hold = self.hold, None
        deadline = time.monotonic() + HOLD_MAX_S
        while hold and not os.path.exists(hold) and time.monotonic() < deadline:
            self._poll()
            if self.cancelled:
                return
            time.sleep(0.02)

    def __call__(self, fraction: float, message: str = "") -> bool:
        if self.hold is not None:
            self._held()
        self._poll()
        if self.cancelled:
            return False
        now = time.monotonic()
        if now - self.last > 0.2:
            self.last = now
            try:
                self.conn.send(("progress", (self.task_id, float(fraction), str(message))))
            except (OSError, ValueError):
                pass
        return True
