"""The service's side of ``solver.run.executor`` (runs inside a solver process): where jobs run
(``ATTNPLAN_EXECUTOR``: ``local`` in the solver process itself, or ``ray`` on the cluster at
``ATTNPLAN_RAY_ADDRESS``), the per-item runner of a batch that shapes answers as the synchronous routes do, and
the planning jobs sent whole to the cluster (``op_job_on_cluster``).

With ``ray``, a job of a planning route (``CLUSTER_OPS``) is one call to the planner actor of its model id
(``Executor.submit_keyed``, as a batch's items are), which runs ``service.worker.run_task`` itself: the answer
is the one the solver process would have given.  A Pareto job's search then prices its rounds on the cluster's
CPUs (``pricing_executor``: the actor's own connection to the cluster).  The job itself stays in the store,
so a replica that restarts re-queues it as any job.

No numerics here: every number comes from ``solver`` (``solver.batch.run_batch`` and the Planner).
"""

from __future__ import annotations

import threading
import time
from functools import partial
from typing import Any

_lock = threading.Lock()
_ray_executor: Any = None  # one connection to the cluster per solver process (ray.init once)
_config: dict[str, Any] = {"executor": "local", "ray_address": None}
_in_cluster: dict[str, Any] = {"executor": None}  # inside a planner actor: the executor a Pareto search prices on

# The planning jobs that run on the cluster with ATTNPLAN_EXECUTOR=ray (the batch runs there item by item).
CLUSTER_OPS = ("solve", "constrained", "pareto", "sustaining_bound", "simulate")
POLL_S = 0.2
BOX_TIMEOUT_S = 10.0  # a progress box's answer (a tiny actor call on the cluster)


def configure(executor: str = "local", ray_address: str | None = None) -> None:
    """Set at the start of a solver process from the settings (``ATTNPLAN_EXECUTOR``, ``ATTNPLAN_RAY_ADDRESS``)."""
    _config.update(executor=executor, ray_address=ray_address)


def executor_for(kind: str, address: str | None) -> tuple[Any, bool]:
    """(executor, close it after the batch?): a fresh local executor, or this process's Ray executor."""
    from solver.run.executor import LocalExecutor, RayExecutor

    if kind != "ray":
        return LocalExecutor(), True
    global _ray_executor
    with _lock:
        if _ray_executor is None:
            _ray_executor = RayExecutor(address)
        return _ray_executor, False


def on_cluster() -> bool:
    """Whether this solver process sends its planning jobs to a Ray cluster."""
    return bool(_config["executor"] == "ray")


def pricing_executor() -> Any:
    """Where a Pareto search prices its rounds: on the cluster when it runs in a planner actor (a job sent there
    by ``op_job_on_cluster``), else ``None`` (``solver.queries.multi.pareto``'s default, this process)."""
    return _in_cluster["executor"]


def _actor_cache(limits: dict[str, int]) -> Any:
    """The warm state of a model id on a planner actor: a one-model ``PlannerCache``."""
    from .worker import PlannerCache

    return PlannerCache(1, limits)


class ProgressBox:
    """A cluster job's latest progress and its cancel request, between the solver process that waits for the job
    and the planner actor that runs it: a tiny Ray actor of its own (no CPU), since a planner actor answers one
    call at a time and cannot be asked while it runs; on a local stand-in executor the object itself.  Ray ends
    the actor when the last handle is gone (the waiting solver process's and the running call's)."""

    def __init__(self) -> None:
        self.fraction, self.message, self.cancelled = 0.0, "", False

    def put(self, fraction: float, message: str) -> bool:
        """Record the job's progress; whether the job may go on."""
        self.fraction, self.message = float(fraction), str(message)
        return not self.cancelled

    def get(self) -> tuple[float, str]:
        return self.fraction, self.message

    def cancel(self) -> None:
        self.cancelled = True


class _Box:
    """Either side's handle of a job's ``ProgressBox`` (picklable: a Ray actor handle, or the local object)."""

    def __init__(self, on_ray: bool) -> None:
        self.on_ray = on_ray
        if on_ray:
            import ray

            self.box: Any = ray.remote(num_cpus=0)(ProgressBox).remote()
        else:
            self.box = ProgressBox()

    def _call(self, method: str, *args: Any) -> Any:
        if not self.on_ray:
            return getattr(self.box, method)(*args)
        import ray

        return ray.get(getattr(self.box, method).remote(*args), timeout=BOX_TIMEOUT_S)

    def reporter(self) -> _Reporter:
        return _Reporter(self)

    def latest(self) -> tuple[float, str]:
        fraction, message = self._call("get")
        return float(fraction), str(message)

    def cancel(self) -> None:
        self._call("cancel")


class _Reporter:
    """The progress callback of a job on a planner actor: puts its progress in the job's box at most every
    ``POLL_S`` (and always the first time), and stops the job (``False``) once the box holds a cancel request."""

    def __init__(self, box: _Box) -> None:
        self.box, self.last, self.go_on = box, -1.0, True

    def __call__(self, fraction: float, message: str = "") -> bool:
        now = time.monotonic()
        if self.go_on and (self.last < 0 or now - self.last >= POLL_S):
            self.last = now
            try:
                self.go_on = bool(self.box._call("put", fraction, message))
            except Exception:  # noqa: BLE001 - progress is best effort; losing the box must not fail the job
                pass
        return self.go_on


def _run_on_actor(cache: Any, task: dict[str, Any], progress: Any = None) -> dict[str, Any]:
    """A job's task on a planner actor: ``run_task`` as the solver process runs it, a Pareto search's rounds
    priced on the cluster through the actor's own connection; its progress goes to ``progress`` (a ``_Reporter``
    of the job's box)."""
    from solver.run.executor import RayExecutor

    from .worker import run_task

    if _in_cluster["executor"] is None:
        _in_cluster["executor"] = RayExecutor()  # Ray is initialised in an actor: its connection is reused
    return run_task(cache, task, progress or _keep_going)


def op_job_on_cluster(task: dict[str, Any], progress: Any, limits: dict[str, int]) -> dict[str, Any] | None:
    """Run a planning job on the planner actor of its model id and wait for it (bounded polls reporting
    progress); a cancel request cancels the call and, recursively, the tasks it started (a Pareto round's).
    ``None`` when the model cannot be named (its spec is not even hashable): the solver process then runs the
    task and reports the client's mistake as it always does."""
    from solver.common.errors import CancelledError
    from solver.run.executor import TaskFailed

    from .worker import cache_scope, spec_identity

    source = dict(task["source"])
    try:
        if source.get("preset") is not None:
            from solver import preset_spec

            key = spec_identity(preset_spec(source["preset"]))
        else:
            key = source.get("id") or spec_identity(source["spec"])
    except Exception:  # noqa: BLE001 - a model that cannot even be named: the solver process reports why
        return None
    ex, _ = executor_for("ray", _config["ray_address"])
    box = _Box(on_ray=getattr(ex, "name", "") == "ray")
    # "job:" keeps these states (a PlannerCache, kept warm for the model's next jobs: the actors' LRU of 8) apart
    # from a batch's (a PlannerState, dropped after the batch's last item of the model)
    scope = cache_scope(source, key) if source.get("preset") is None else key  # a tenant's model: its own actor
    call = ex.submit_keyed(f"job:{scope}", partial(_actor_cache, limits), _run_on_actor,
                           {k: v for k, v in task.items() if k != "job"}, box.reporter())
    where = f"on the Ray cluster (planner actor of model {key[:12]})"
    try:
        while True:
            done, _ = ex.wait([call], timeout=POLL_S)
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
        return dict(call.result())
    except TaskFailed as exc:
        if exc.cancelled:
            raise CancelledError("cancelled by the caller") from None
        raise


def _keep_going(fraction: float, message: str = "") -> bool:
    """An item's own progress is not reported (the batch reports items done); cancelling is per item."""
    return True


def service_runner(planner: Any, query: str, params: dict[str, Any]) -> dict[str, Any]:
    """One batch item: the route's own solver op (``service.worker.OPS``), so an item's result is what
    ``POST /v1/<query>`` answers (without the envelope of model id, cache flag and timings)."""
    from .worker import OPS

    out = OPS[query](planner, params, _keep_going)
    return dict(out["result"])


def op_batch(params: dict[str, Any], progress: Any, limits: dict[str, int]) -> dict[str, Any]:
    """The ``batch`` task of a job: every item on the configured executor, per-item statuses and results;
    ``progress`` (the job's) after each item, and its cancel request cancels the items left."""
    from solver.batch import BatchItem, run_batch
    from solver.model.spec import Limits

    items = [BatchItem(i["query"], i["spec"], i["params"], i.get("id")) for i in params["items"]]
    ex, close = executor_for(_config["executor"], _config["ray_address"])
    try:
        res = run_batch(items, ex, runner=service_runner, limits=Limits(**limits), progress=progress)
    finally:
        if close:
            ex.close()
    if res.counts["cancelled"] and progress(1.0, "batch cancelled") is False:
        from solver.common.errors import CancelledError

        raise CancelledError("the batch was cancelled")
    return {"result": res.to_dict()}
