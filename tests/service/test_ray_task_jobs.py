"""Jobs of the temporal task's routes (SPEC §9) on a real Ray cluster: with ``ATTNPLAN_EXECUTOR=ray`` each of the six
task queries (``task-m0``, ``-weighted``, ``-pareto``, ``-budget``, ``-sustain``, ``-simulate``) submitted with
``?mode=async`` runs on the planner actor of its model (``service.executor.CLUSTER_OPS``), and its result is the one
a service with the local executor gives, to the last bit (timings aside).

One node (one CPU) that the test starts itself, inside a network namespace with only ``lo`` (``tests.ray_support``;
Ray's token authentication on).  The scenario runs there (this file re-executes itself with ``scenario``) and prints
its findings as JSON; the test asserts on them.  Skipped, with the reason printed, only where Ray is not installed,
the namespace cannot be made or MONA (which builds the task's automaton) is missing.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import pytest

from tests.ray_support import LocalCluster, run_scenario, scenario_main

from .test_temporal import TASK_MODEL

SCENARIO_TIMEOUT_S = 600.0  # cluster start to stop (about a minute on an idle machine)
# the six task queries on the 3x3 task (72 x 3 product states): the budget lies between the front's two cheapest
# vertices at T = 2 (K = 26.00 and 26.11), so its answer is a mixture
TASK_JOBS = [("/v1/task-m0", {"objective": "probability"}),
             ("/v1/task-weighted", {"T": 2, "weights": [0.8, 0.2]}),
             ("/v1/task-pareto", {"T": 2, "tol": 1e-4}),
             ("/v1/task-budget", {"T": 2, "budget": 26.05, "tol": 1e-4}),
             ("/v1/task-sustain", {"T_max": 3}),
             ("/v1/task-simulate", {"T": 2, "episodes": 300, "seed": 1, "horizon": 40})]


def task_jobs(tmp: Path, executor: str, address: str | None) -> list[dict[str, Any]]:
    """Every job of TASK_JOBS through a service with the given executor, submitted at once, then waited for."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from tests.solver.test_ray_cluster import _wait_job

    extra: dict[str, Any] = {"executor": "ray", "ray_address": address} if executor == "ray" else {}
    settings = Settings(data_dir=tmp / f"service-{executor}", solver_workers=1, warm_presets=[], **extra)
    with TestClient(create_app(settings)) as c:
        deadline = time.monotonic() + 300
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        posted = [c.post(f"{route}?mode=async", json={"model": TASK_MODEL, **body}) for route, body in TASK_JOBS]
        return [{"submit": r.status_code, **_wait_job(c, r, deadline)} for r in posted]


def scenario(tmp: Path) -> dict[str, Any]:
    from tests.solver.test_ray_cluster import job_result

    cluster = LocalCluster(tmp, cpus_per_node=1)
    try:
        cluster.start_head()
        import ray

        ray.init(address=cluster.address, namespace="attnplan", log_to_driver=False)
        cluster.wait_nodes(1)
        ray.shutdown()  # the service's solver process is the driver
        on_ray = task_jobs(tmp, "ray", cluster.address)
    finally:
        cluster.stop()
    local = task_jobs(tmp, "local", None)
    view = ("submit", "kind", "status", "message")
    return {"ray": [{k: j.get(k) for k in view} for j in on_ray], "local": [{k: j.get(k) for k in view} for j in local],
            "equal": [job_result(a) == job_result(b) and a.get("result") is not None for a, b in zip(on_ray, local)],
            "budget_mixture": len((on_ray[3].get("result") or {}).get("mixture") or []),
            "simulate_horizon": (on_ray[5].get("result") or {}).get("horizon")}


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("mona") is None, reason="MONA (Debian 'mona') is not installed")
def test_task_jobs_run_on_the_cluster_with_the_local_answers() -> None:
    found = run_scenario("tests.service.test_ray_task_jobs", SCENARIO_TIMEOUT_S, "attnplan-ray-task-")
    print(json.dumps(found, indent=1))
    kinds = [route.removeprefix("/v1/").replace("-", "_") for route, _ in TASK_JOBS]
    for side in ("ray", "local"):
        jobs = found[side]
        assert [j["submit"] for j in jobs] == [202] * len(TASK_JOBS), jobs
        assert [j["status"] for j in jobs] == ["succeeded"] * len(TASK_JOBS), jobs
        assert [j["kind"] for j in jobs] == kinds
    assert all("Ray cluster" in (j["message"] or "") for j in found["ray"])  # they ran on the cluster ...
    assert not any("Ray cluster" in (j["message"] or "") for j in found["local"])  # ... and these did not
    assert found["equal"] == [True] * len(TASK_JOBS)
    assert found["budget_mixture"] == 2 and found["simulate_horizon"] == 40


if __name__ == "__main__":
    scenario_main(scenario, "tests.service.test_ray_task_jobs")
