"""The service's side of ``solver.executor`` (runs inside a solver process): which executor a batch job uses
(``ATTNPLAN_EXECUTOR``: ``local`` in the solver process itself, or ``ray`` on the cluster at
``ATTNPLAN_RAY_ADDRESS``) and the per-item runner that shapes answers as the synchronous routes do.

No numerics here: every number comes from ``solver`` (``solver.batch.run_batch`` and the Planner).
"""

from __future__ import annotations

import threading
from typing import Any

_lock = threading.Lock()
_ray_executor: Any = None  # one connection to the cluster per solver process (ray.init once)
_config: dict[str, Any] = {"executor": "local", "ray_address": None}


def configure(executor: str = "local", ray_address: str | None = None) -> None:
    """Set at the start of a solver process from the settings (``ATTNPLAN_EXECUTOR``, ``ATTNPLAN_RAY_ADDRESS``)."""
    _config.update(executor=executor, ray_address=ray_address)


def executor_for(kind: str, address: str | None) -> tuple[Any, bool]:
    """(executor, close it after the batch?): a fresh local executor, or this process's Ray executor."""
    from solver.executor import LocalExecutor, RayExecutor

    if kind != "ray":
        return LocalExecutor(), True
    global _ray_executor
    with _lock:
        if _ray_executor is None:
            _ray_executor = RayExecutor(address)
        return _ray_executor, False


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
    from solver.spec import Limits

    items = [BatchItem(i["query"], i["spec"], i["params"], i.get("id")) for i in params["items"]]
    ex, close = executor_for(_config["executor"], _config["ray_address"])
    try:
        res = run_batch(items, ex, runner=service_runner, limits=Limits(**limits), progress=progress)
    finally:
        if close:
            ex.close()
    if res.counts["cancelled"] and progress(1.0, "batch cancelled") is False:
        from solver.errors import CancelledError

        raise CancelledError("the batch was cancelled")
    return {"result": res.to_dict()}
