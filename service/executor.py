"""The service's side of ``solver.run.executor`` (runs inside a solver process): where jobs run
(``ATTNPLAN_EXECUTOR``: ``local`` in the solver process itself, or ``ray`` on the cluster at
``ATTNPLAN_RAY_ADDRESS``), this process's one connection to the cluster, and the progress box between a solver
process and the planner actor that runs one of its jobs.  It knows no task: the task code that runs on the
cluster (a batch's items, the planning jobs sent whole, ``op_job_on_cluster``) is ``service.worker``'s, which
imports this module (never the other way round).

With ``ray``, a job of a planning route (``CLUSTER_OPS``) is one call to the planner actor of its model id
(``Executor.submit_keyed``, as a batch's items are), which runs the solver process's own task code: the answer
is the one the solver process would have given.  A Pareto job's search then prices its rounds on the cluster's
CPUs (``pricing_executor``: the actor's own connection to the cluster).  The job itself stays in the store,
so a replica that restarts re-queues it as any job.
"""

from __future__ import annotations

import threading
import time
from typing import Any

_lock = threading.Lock()
_ray_executor: Any = None  # one connection to the cluster per solver process (ray.init once)
_config: dict[str, Any] = {"executor": "local", "ray_address": None}
_in_cluster: dict[str, Any] = {"executor": None}  # inside a planner actor: the executor a Pareto search prices on

# The planning jobs that run on the cluster with ATTNPLAN_EXECUTOR=ray (the batch runs there item by item): the
# discounted queries and the temporal task's (SPEC §9).
CLUSTER_OPS = ("solve", "constrained", "pareto", "sustaining_bound", "simulate", "task_m0", "task_weighted",
               "task_pareto", "task_budget", "task_sustain", "task_simulate")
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


def configured() -> tuple[str, str | None]:
    """(executor kind, Ray address) of this solver process."""
    return str(_config["executor"]), _config["ray_address"]


def on_cluster() -> bool:
    """Whether this solver process sends its planning jobs to a Ray cluster."""
    return bool(_config["executor"] == "ray")


def price_on(executor: Any) -> None:
    """Inside a planner actor: the executor its Pareto searches price their rounds on (``pricing_executor``)."""
    _in_cluster["executor"] = executor


def pricing_executor() -> Any:
    """Where a Pareto search prices its rounds: on the cluster when it runs in a planner actor (a job sent there
    by ``op_job_on_cluster``), else ``None`` (``solver.queries.pareto.pareto``'s default, this process)."""
    return _in_cluster["executor"]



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


class Box:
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

    def __init__(self, box: Box) -> None:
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
