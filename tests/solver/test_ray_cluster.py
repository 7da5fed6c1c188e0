"""The Ray executor on a real two-node cluster (one CPU each) that the test starts itself.

The cluster, the driver and everything else run inside a network namespace with only ``lo`` (``tests.ray_support``),
so no traffic can reach any other address; Ray's token authentication stays on.  The scenario below runs there
(this file re-executes itself with ``scenario``) and prints its findings as JSON; the test asserts on them:

- a batch of (model, query) items, a weight grid, a sweep over ``T`` and a Pareto-style map (``price_weights``)
  give the same answers on the cluster as on the local executor, to the last bit (timings aside);
- the Pareto search with its rounds priced on the cluster gives the local front, to the last bit;
- a service job (``POST /v1/batch`` with ``ATTNPLAN_EXECUTOR=ray``) runs its items on the cluster, and jobs of
  the planning routes (a Pareto front, a budget query) run there too, with the local service's results;
- a driver with a wrong token is refused;
- a worker node killed mid-batch (``kill -9`` of its whole process tree) loses no item: Ray restarts its actors on
  the surviving node and retries their calls, and every item ends ``succeeded`` with the local answer.

Skipped, with the reason printed, only where Ray is not installed or the namespace cannot be made.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.ray_support import LocalCluster, run_scenario, scenario_main, strip_timings

SCENARIO_TIMEOUT_S = 900.0  # the whole scenario, cluster start to stop (about 2 minutes on an idle machine)
TINY = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0], "agents": [[2, 2]]}


def tiny(cost: float) -> dict[str, Any]:
    spec = copy.deepcopy(TINY)
    spec["sensing_costs"] = [cost, cost]
    spec["name"] = f"tiny-c{cost:g}"
    return spec


def batch_items() -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    for cost in (1.0, 3.0, 6.0):
        items.append({"query": "solve", "model": tiny(cost), "T": 3, "weights": [0.6, 0.4], "id": f"solve-{cost:g}"})
        items.append({"query": "constrained", "model": tiny(cost), "T": 3, "maximize": "G",
                      "bounds": [["K", "<=", 8.0]], "id": f"budget-{cost:g}"})
    items.append({"query": "sustaining_bound", "model": tiny(2.0), "T_max": 6})
    items.append({"query": "pareto", "preset": "paper-4x4", "T": 2, "tol": 1e-3})
    items.append({"query": "solve", "model": {"kind": "capture", "rows": 0}, "T": 1})  # invalid: fails alone
    return items


def slow_runner(planner: Any, query: str, params: dict[str, Any]) -> dict[str, Any]:
    """``run_query`` plus the node it ran on, made to last long enough for a node to die under it."""
    import ray

    from solver.batch import run_query

    out = run_query(planner, query, params)
    time.sleep(1.5)
    return {"answer": out, "node": ray.get_runtime_context().get_node_id()}


SERVICE_ITEMS = [{"query": "solve", "model": tiny(1.0), "T": 2, "weights": [0.6, 0.4]},
                 {"query": "constrained", "model": tiny(2.0), "T": 2, "maximize": "G",
                  "bounds": [{"objective": "K", "op": "<=", "value": 9.0}]},
                 {"query": "sustaining_bound", "model": tiny(2.0), "T_max": 4}]


# ================================================================================ inside the namespace
# Jobs of the planning routes (?mode=async): on the cluster with ATTNPLAN_EXECUTOR=ray, the Pareto job's rounds
# priced on its CPUs; their results must be the local service's.
SERVICE_JOBS = [("/v1/pareto", {"preset": "paper-4x4", "T": 2, "objectives": ["G", "I"], "tol": 1e-4}),
                ("/v1/constrained", {"model": tiny(2.0), "T": 2, "maximize": "G",
                                     "bounds": [{"objective": "K", "op": "<=", "value": 9.0}]})]


def _wait_job(c: Any, r: Any, deadline: float) -> dict[str, Any]:
    job = r.json()
    while job["status"] in ("queued", "running") and time.monotonic() < deadline:
        time.sleep(0.2)
        job = c.get(r.headers["location"]).json()
    return dict(job)


def route_jobs(c: Any, deadline: float) -> list[dict[str, Any]]:
    """Submit every job of SERVICE_JOBS at once, then wait for all of them."""
    posted = [c.post(f"{route}?mode=async", json=body) for route, body in SERVICE_JOBS]
    return [{"submit": r.status_code, **_wait_job(c, r, deadline)} for r in posted]


def job_result(job: dict[str, Any]) -> Any:
    """A job's result without what differs between runs or services (timings, whether the planner was warm)."""
    res = dict(job.get("result") or {})
    res.pop("cache_hit", None)
    return strip_timings(res)


def service_job(tmp: Path, address: str) -> dict[str, Any]:
    """A batch job and jobs of the planning routes through the REST service configured with
    ATTNPLAN_EXECUTOR=ray, against the same items run by the service's runner on the local executor and the same
    jobs on a service with the local executor."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.executor import service_runner
    from service.routes.batch import BatchRequest
    from service.settings import Settings
    from solver.batch import BatchItem, run_batch
    from solver.run.executor import LocalExecutor

    settings = Settings(data_dir=tmp / "service", solver_workers=1, warm_presets=[], executor="ray",
                        ray_address=address)
    out: dict[str, Any] = {}
    with TestClient(create_app(settings)) as c:
        deadline = time.monotonic() + 300
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        r = c.post("/v1/batch", json={"items": SERVICE_ITEMS})
        out["service_submit"] = r.status_code
        job = _wait_job(c, r, deadline)
        t_jobs = time.monotonic()
        ray_jobs = route_jobs(c, deadline)
        out["route_jobs_s"] = time.monotonic() - t_jobs
    local_settings = Settings(data_dir=tmp / "service-local", solver_workers=1, warm_presets=[])
    with TestClient(create_app(local_settings)) as c:
        deadline = time.monotonic() + 300
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        local_jobs = route_jobs(c, deadline)
    out["route_jobs"] = [{k: j.get(k) for k in ("submit", "kind", "status", "message")} for j in ray_jobs]
    out["route_jobs_local"] = [{k: j.get(k) for k in ("submit", "kind", "status", "message")} for j in local_jobs]
    out["route_jobs_equal"] = [job_result(a) == job_result(b) and a.get("result") is not None
                               for a, b in zip(ray_jobs, local_jobs)]
    out["route_pareto_vertices"] = (ray_jobs[0].get("result") or {}).get("n_vertices")
    out["service_status"] = job["status"]
    res = job.get("result") or {}
    out["service_executor"] = res.get("executor")
    out["service_counts"] = res.get("counts")
    req = BatchRequest.model_validate({"items": SERVICE_ITEMS})
    local_items = [BatchItem(i.query, i.model, i.model_dump(exclude={"model", "model_id", "preset", "query", "id"}))
                   for i in req.items]
    ref = run_batch(local_items, LocalExecutor(), runner=service_runner)
    out["service_equal"] = [strip_timings(o["result"]) for o in res.get("items", [])] == \
        [strip_timings(o.result) for o in ref.items]
    return out


def scenario(tmp: Path) -> dict[str, Any]:
    from solver import Planner, build_capture, preset_model
    from solver.batch import run_batch, sweep_T, weight_grid
    from solver.model.gridworld import CaptureSpec
    from solver.run.executor import LocalExecutor, RayExecutor, price_weights

    out: dict[str, Any] = {}
    t0 = time.monotonic()
    cluster = LocalCluster(tmp)
    try:
        cluster.start_head()
        worker = cluster.add_node()
        import ray

        ray.init(address=cluster.address, namespace="attnplan", log_to_driver=False)
        out["cluster_up_s"] = cluster.wait_nodes(2) + 0.0
        out["cluster_up_total_s"] = time.monotonic() - t0
        out["cpus"] = ray.cluster_resources().get("CPU")
        bad = subprocess.run([sys.executable, "-c", f"import ray; ray.init(address={cluster.address!r})"],
                             env={**{k: v for k, v in cluster.env.items() if k != "RAY_AUTH_TOKEN_PATH"},
                                  "RAY_AUTH_TOKEN": "0" * 64},
                             capture_output=True, text=True, timeout=120)
        out["wrong_token_refused"] = bad.returncode != 0
        out["wrong_token_message"] = (bad.stderr.strip().splitlines() or [""])[-1][:300]

        ex = RayExecutor(cluster.address)
        local = LocalExecutor()
        items = batch_items()
        rb = run_batch(items, ex)
        lb = run_batch(items, local)
        out["batch_counts"] = rb.counts
        out["batch_equal"] = strip_timings(rb.to_dict()["items"]) == strip_timings(lb.to_dict()["items"])
        out["batch_statuses"] = [o.status for o in rb.items]
        out["batch_invalid_pointer"] = rb.items[-1].error["pointer"] if rb.items[-1].error else None

        om = Planner(build_capture(CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0),
                                               agents=((2, 2), (0, 2))))).option_model(3)
        import numpy as np

        C = [np.array([w, 1.0 - w, 0.0]) for w in np.linspace(0.0, 1.0, 7)] + [np.array([0.5, 0.0, -0.5])]
        pr = price_weights(ex, ex.share(om), C, 1e-10)
        pl = price_weights(local, om, C, 1e-10)
        out["price_equal"] = all(np.array_equal(a.choice, b.choice) and np.array_equal(a.z, b.z) and a.ub == b.ub
                                 and np.array_equal(a.V, b.V) for a, b in zip(pr, pl))
        out["price_n"] = len(pr)
        # The Pareto search with its rounds priced on the cluster: the local front, to the last bit.
        from solver.queries.multi import pareto
        from tests.solver.test_executor import front_signature

        paper = Planner(preset_model("paper-4x4")).option_model(2)
        t_front = time.monotonic()
        fronts = [(pareto(m, objs, tol=tol, executor=ex), pareto(m, objs, tol=tol, executor=local))
                  for m, objs, tol in ((om, ("G", "I", "K"), 1e-3), (paper, ("G", "I"), 1e-4))]
        out["pareto_s"] = time.monotonic() - t_front
        out["pareto_equal"] = [front_signature(a) == front_signature(b) for a, b in fronts]
        out["pareto_vertices"] = [len(a.vertices) for a, _ in fronts]
        out["pareto_ok"] = [a.status.ok for a, _ in fronts]
        gr, gl = weight_grid(om, (0.1, 0.5, 0.9), ex), weight_grid(om, (0.1, 0.5, 0.9), local)
        out["grid_equal"] = strip_timings(gr.to_dict()) == strip_timings(gl.to_dict())
        sr, sl = sweep_T(om, 5, ex), sweep_T(om, 5, local)
        out["sweep_equal"] = strip_timings(sr.to_dict()) == strip_timings(sl.to_dict())

        # A service job on the cluster: POST /v1/batch with ATTNPLAN_EXECUTOR=ray (the solver process is the driver).
        out.update(service_job(tmp, cluster.address))

        # A worker node dies mid-batch: every item must still complete, with the local answer.
        loss_items = [{"query": "solve", "model": tiny(c), "T": 2, "weights": [0.7, 0.3]}
                      for c in (0.5, 1.5, 2.5, 3.5, 4.5, 5.5)]
        worker_id = next(n["NodeID"] for n in ray.nodes()
                         if n["Alive"] and "node:__internal_head__" not in n["Resources"])
        killed: dict[str, Any] = {}

        def kill_after_first(fraction: float, message: str) -> bool:
            if not killed and fraction > 0:  # the first item is done: both nodes are at work
                killed["at"] = fraction
                killed["pending_items"] = round((1 - fraction) * len(loss_items))
                LocalCluster.kill_node(worker)
                killed["alive_after"] = cluster.alive_nodes()
            return True

        t_loss = time.monotonic()
        rl = run_batch(loss_items, ex, runner=slow_runner, progress=kill_after_first)
        out["loss_s"] = time.monotonic() - t_loss
        ll = run_batch(loss_items, local)
        out["loss_counts"] = rl.counts
        out["loss_errors"] = [o.error for o in rl.items if o.error]
        out["loss_killed"] = killed
        out["loss_equal"] = [strip_timings(o.result["answer"]) for o in rl.items if o.result] == \
            [strip_timings(o.result) for o in ll.items]
        out["loss_nodes"] = [o.result["node"] == worker_id for o in rl.items if o.result]
        # the head marks the killed node dead after its health checks time out: wait for it, bounded in time
        deadline = time.monotonic() + 90.0
        while cluster.alive_nodes() != 1 and time.monotonic() < deadline:
            time.sleep(0.5)
        out["alive_at_end"] = cluster.alive_nodes()
        ex.close()
        local.close()
        ray.shutdown()
    finally:
        cluster.stop()
    out["total_s"] = time.monotonic() - t0
    return out


# ==================================================================================== the test
@pytest.mark.slow
def test_two_node_cluster_batch_pareto_map_and_node_loss() -> None:
    found = run_scenario("tests.solver.test_ray_cluster", SCENARIO_TIMEOUT_S, "attnplan-ray-")
    print(json.dumps(found, indent=1))
    assert found["cpus"] == 2.0
    assert found["wrong_token_refused"], found["wrong_token_message"]
    n = len(batch_items())
    assert found["batch_counts"] == {"succeeded": n - 1, "failed": 1, "cancelled": 0}
    assert found["batch_invalid_pointer"] == f"/{n - 1}/model/rows"
    assert found["batch_equal"]
    assert found["price_equal"] and found["price_n"] == 8
    assert found["grid_equal"] and found["sweep_equal"]
    killed = found["loss_killed"]
    assert killed and killed["pending_items"] >= 1  # the node died with items left to run
    assert found["loss_counts"] == {"succeeded": 6, "failed": 0, "cancelled": 0}
    assert found["loss_equal"]
    assert found["alive_at_end"] == 1
    assert found["service_submit"] == 202 and found["service_status"] == "succeeded"
    assert found["service_executor"] == "ray" and found["service_counts"]["succeeded"] == len(SERVICE_ITEMS)
    assert found["service_equal"]
    assert found["pareto_ok"] == [True, True] and found["pareto_equal"] == [True, True]
    assert found["pareto_vertices"][1] >= 10  # paper-4x4 at 1e-4: several rounds of several weights
    jobs, local_jobs = found["route_jobs"], found["route_jobs_local"]
    assert [j["submit"] for j in jobs + local_jobs] == [202] * 4
    assert [j["status"] for j in jobs + local_jobs] == ["succeeded"] * 4
    assert all("Ray cluster" in (j["message"] or "") for j in jobs)  # they ran on the cluster ...
    assert not any("Ray cluster" in (j["message"] or "") for j in local_jobs)  # ... and these did not
    assert found["route_jobs_equal"] == [True, True]
    assert found["route_pareto_vertices"] == found["pareto_vertices"][1]


if __name__ == "__main__":
    scenario_main(scenario, "tests.solver.test_ray_cluster")
