"""Progress and cancellation of the service's jobs on a real Ray cluster (issue 11: progress stayed at 0 until a
job was done).

One node (one CPU) that the test starts itself, inside a network namespace with only ``lo`` (``tests.ray_support``;
Ray's token authentication on).  The scenario runs there (this file re-executes itself with ``scenario``) and prints
its findings as JSON; the test asserts on them:

- ``service.worker.op_job_on_cluster`` with ``ATTNPLAN_EXECUTOR=ray``: a job's progress, put by the planner actor
  in the job's progress box (a tiny Ray actor), reaches the solver process while the job runs; a cancel request
  stops the running job at its next report (the checks of ``tests/service/test_batch.py``'s local stand-in);
- through the REST service with ``ATTNPLAN_EXECUTOR=ray``: a Pareto job's stored progress moves strictly between
  0 and 1 while it runs on the cluster, and the job succeeds.

Skipped, with the reason printed, only where Ray is not installed or the namespace cannot be made.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from tests.ray_support import LocalCluster, run_scenario, scenario_main

from .test_batch import check_progress_and_cancel, progress_and_cancel

SCENARIO_TIMEOUT_S = 600.0  # cluster start to stop (well under a minute on an idle machine)
PARETO_JOB = {"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"], "tol": 1e-5}


def service_pareto(tmp: Path, address: str, deadline: float) -> dict[str, Any]:
    """A Pareto job through the service on the cluster, its progress read while it runs."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    settings = Settings(data_dir=tmp / "service", solver_workers=1, warm_presets=[], executor="ray",
                        ray_address=address)
    out: dict[str, Any] = {}
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        while not c.get("/readyz").status_code == 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        r = c.post("/v1/pareto?mode=async", json=PARETO_JOB)
        out["submit"] = r.status_code
        seen: list[tuple[str, float, str]] = []
        job = r.json()
        while job["status"] in ("queued", "running") and time.monotonic() < deadline:
            time.sleep(0.1)
            job = c.get(r.headers["location"]).json()
            seen.append((job["status"], float(job["progress"] or 0.0), str(job["message"] or "")))
        out["status"] = job["status"]
        out["vertices"] = len((job.get("result") or {}).get("vertices") or [])
        out["seen"] = seen
    return out


def scenario(tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    cluster = LocalCluster(tmp, cpus_per_node=2)  # a planner actor and the Pareto job's pricing tasks
    try:
        cluster.start_head()
        import ray

        ray.init(address=cluster.address, namespace="attnplan", log_to_driver=False)
        cluster.wait_nodes(1)
        from service import executor as service_executor

        service_executor.configure("ray", cluster.address)  # what a solver process does with the settings
        out["direct"] = progress_and_cancel(tmp / "journal")
        ex, _ = service_executor.executor_for("ray", cluster.address)
        ex.close()  # frees its planner actors' CPUs for the service's solver process
        out["service"] = service_pareto(tmp, cluster.address, time.monotonic() + 300.0)
    finally:
        cluster.stop()
    return out


@pytest.mark.slow
def test_cluster_jobs_report_progress_and_stop_when_cancelled() -> None:
    found = run_scenario("tests.service.test_ray_progress", SCENARIO_TIMEOUT_S, "attnplan-ray-progress-")
    print(json.dumps({"direct_progress": [f for f, _ in found["direct"]["seen"]],
                      "service_progress": sorted({f for _, f, _ in found["service"]["seen"]})}))
    check_progress_and_cancel(found["direct"])
    svc = found["service"]
    assert svc["submit"] == 202 and svc["status"] == "succeeded", svc
    running = [(f, m) for s, f, m in svc["seen"] if s == "running"]
    assert any(0.0 < f < 1.0 and "Ray cluster" in m for f, m in running), svc["seen"]
    assert svc["vertices"] >= 10


if __name__ == "__main__":
    scenario_main(scenario, "tests.service.test_ray_progress")
