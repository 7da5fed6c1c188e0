"""POST /v1/batch: many (model, query) items as one job; per-item statuses and results; progress; cancel.

The reference for an item's result is the synchronous route answering the same body (itself tested against the
solver and Storm elsewhere): the batch must give the same numbers.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from service.schemas import ParetoResponse
from service.tasks import Task

from .support import SLOW, SLOW_T, TINY, assert_problem, service_client, wait_job

VOLATILE = ("timings", "solve_time", "model_id", "cache_hit", "iterations", "sweeps_warm", "sweeps_cold",
            "sweeps_saved", "values")


def _stable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _stable(v) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_stable(v) for v in x]
    return x


def test_batch_job_answers_every_item_as_its_route_does(client) -> None:
    cheap = {**TINY, "sensing_costs": [2.0, 2.0]}
    items = [{"query": "solve", "model": TINY, "T": 2, "weights": [0.6, 0.4], "id": "first"},
             {"query": "constrained", "model": TINY, "T": 2, "maximize": "G",
              "bounds": [{"objective": "K", "op": "<=", "value": 9.0}]},
             {"query": "solve", "model": cheap, "T": 1},
             {"query": "solve", "model": {**TINY, "gamma": 7}, "T": 1}]  # a bad model fails alone
    r = client.post("/v1/batch", json={"items": items})
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == "batch"
    job = wait_job(client, r.headers["location"], timeout=120)
    assert job["status"] == "succeeded", job
    assert job["progress"] == pytest.approx(1.0)
    res = job["result"]
    assert res["counts"] == {"succeeded": 3, "failed": 1, "cancelled": 0}
    assert res["executor"] == "local"
    outcomes = res["items"]
    assert [o["status"] for o in outcomes] == ["succeeded", "succeeded", "succeeded", "failed"]
    assert outcomes[0]["id"] == "first" and outcomes[0]["model_id"] == outcomes[1]["model_id"]
    assert outcomes[3]["error"]["kind"] == "invalid" and outcomes[3]["error"]["pointer"] == "/3/model/gamma"
    for item, outcome in zip(items[:3], outcomes[:3]):
        body = {k: v for k, v in item.items() if k not in ("query", "id")}
        sync = client.post(f"/v1/{item['query']}", json=body)
        assert sync.status_code == 200, sync.text
        assert _stable(outcome["result"]) == _stable(sync.json())


@pytest.mark.parametrize("items, pointer", [
    ([{"query": "solve", "model": TINY, "T": True}], "/items/0/solve/T"),
    ([{"query": "solve", "preset": "paper-9x9", "T": 1}], "/items/0/preset"),
    ([{"query": "solve", "model": TINY, "T": 1}, {"query": "solve", "model": TINY, "T": 99}], "/items/1/T"),
    ([{"query": "solve", "model": TINY, "T": 1, "colour": 1}], "/items/0/solve/colour"),
], ids=["strict-type", "unknown-preset", "limit", "unknown-field"])
def test_bad_items_are_422_naming_the_item(client, items, pointer) -> None:
    body = assert_problem(client.post("/v1/batch", json={"items": items}), 422)
    pointers = [e["pointer"] for e in body.get("errors", [])]
    assert any(p.startswith(pointer) or p == pointer for p in pointers), body


def test_unknown_query_and_empty_batch_are_422(client) -> None:
    assert_problem(client.post("/v1/batch", json={"items": [{"query": "integrate", "model": TINY}]}), 422)
    assert_problem(client.post("/v1/batch", json={"items": []}), 422, "/items")


def test_delete_cancels_the_items_left(tmp_path) -> None:
    """A batch job cancelled while its items run: the batch's first progress poll is held by the test hook
    (``ATTNPLAN_TEST_HOLD``, never released here) until the cancel arrives, so the items the first poll left
    running or queued are always there to cancel, however fast the solver."""
    with service_client(tmp_path, solver_workers=1, test_hold=str(tmp_path / "never")) as client:
        _cancel_a_running_batch(client)


def _cancel_a_running_batch(client: Any) -> None:
    items = [{"query": "solve", "model": {**SLOW, "sensing_costs": [float(c)] * 3}, "T": SLOW_T}
             for c in range(1, 5)]
    r = client.post("/v1/batch", json={"items": items})
    assert r.status_code == 202, r.text
    loc = r.headers["location"]
    wait_job(client, loc, until=("running",))
    d = client.delete(loc)
    assert d.status_code == 202, d.text
    job = wait_job(client, loc, timeout=60)
    assert job["status"] == "cancelled" and job["reason"] == "cancelled"
    assert client.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


def test_a_job_sent_to_the_cluster_answers_as_the_solver_process(monkeypatch) -> None:
    """With ATTNPLAN_EXECUTOR=ray a planning job is one keyed call (the planner actor of its model id) running the
    solver process's own task code, its Pareto rounds priced on the executor it finds there.  Here the cluster is
    stood in for by local executors (tests/solver/test_ray_cluster.py runs the real one): the route is the same
    and so must be the answer."""
    import solver.run.executor as solver_executor
    from service import executor as service_executor
    from service.worker import PlannerCache, run_task
    from solver.run.executor import LocalExecutor

    keyed, pricing = LocalExecutor(), LocalExecutor(workers=2)
    monkeypatch.setattr(service_executor, "executor_for", lambda kind, address: (keyed, False))
    monkeypatch.setattr(solver_executor, "RayExecutor", lambda *a, **k: pricing)
    monkeypatch.setitem(service_executor._config, "executor", "ray")
    monkeypatch.setitem(service_executor._in_cluster, "executor", None)
    two_agents = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                  "agents": [[2, 2], [0, 2]]}
    task = Task("pareto", {"spec": two_agents, "where": "/model"}, {"T": 2, "objectives": ["G", "I"], "tol": 1e-4},
                job=True)
    messages: list[str] = []
    try:
        sent = run_task(PlannerCache(2, {}), task, lambda f, m: messages.append(m) is None)
        here = run_task(PlannerCache(2, {}), replace(task, job=False), lambda f, m: True)
        assert sent.ok and here.ok, (sent, here)
        assert isinstance(sent.result, ParetoResponse) and isinstance(here.result, ParetoResponse)
        assert _stable(sent.result.model_dump()) == _stable(here.result.model_dump()) and len(sent.result.vertices) >= 5
        assert sent.meta.model_id == here.meta.model_id
        # one keyed state: the model's, in its tenant's scope (here the anonymous tenant '')
        assert list(keyed._states) == [f"job:model:/{sent.meta.model_id}"]
        assert service_executor._in_cluster["executor"] is pricing  # the search found the pricing executor
        assert any("Ray cluster" in m for m in messages)
        bad_source = {"spec": {**two_agents, "gamma": 7}, "where": "/model"}
        bad = run_task(PlannerCache(2, {}), replace(task, source=bad_source), lambda f, m: True)
        assert not bad.ok and bad.error.kind == "invalid" and bad.error.where == "/model"
    finally:
        keyed.close()
        pricing.close()


def test_a_cluster_job_reports_progress_and_stops_when_cancelled(monkeypatch, tmp_path) -> None:
    """ATTNPLAN_EXECUTOR=ray (issue 11): the planner actor running a job puts its progress in the job's progress
    box, which the solver process polls and forwards, so a job's progress moves before it is done; a cancel request
    goes the other way and stops the running job at its next report.  The cluster is stood in for by a local
    executor here (tests/service/test_ray_progress.py runs the same on a real cluster).  The test hook's sleep
    (progress every 50 ms, honours a cancel, ``journal``: appends its tag when it completes) is the job."""
    from service import executor as service_executor
    from solver.run.executor import LocalExecutor

    keyed = LocalExecutor()
    monkeypatch.setattr(service_executor, "executor_for", lambda kind, address: (keyed, False))
    monkeypatch.setitem(service_executor._in_cluster, "executor", keyed)  # no Ray connection from the "actor"
    try:
        found = progress_and_cancel(tmp_path / "journal")
    finally:
        keyed.close()
    check_progress_and_cancel(found)


def progress_and_cancel(journal: Any) -> dict[str, Any]:
    """Three sleeps of one model key through ``op_job_on_cluster``: one watched to its end, one cancelled once it
    has reported progress, one more after it (the key's calls run in order, so the cancelled one has ended on its
    actor when the third is answered).  What was seen, for ``check_progress_and_cancel``."""
    from service.worker import op_job_on_cluster
    from solver.common.errors import CancelledError

    def sleep(seconds: float, tag: str) -> Task:
        return Task("sleep", {"preset": "paper-4x4"}, {"seconds": seconds, "journal": str(journal), "tag": tag})

    seen: list[tuple[float, str]] = []
    answer = op_job_on_cluster(sleep(1.0, "watched"), lambda f, m: seen.append((f, m)) is None, {})
    asked: list[float] = []

    def cancel_once_moving(fraction: float, message: str) -> bool:
        asked.append(fraction)
        return fraction <= 0.0

    try:
        op_job_on_cluster(sleep(60.0, "cancelled"), cancel_once_moving, {})
        cancelled = False
    except CancelledError:
        cancelled = True
    after = op_job_on_cluster(sleep(0.1, "after"), lambda f, m: True, {})
    def plain(a: Any) -> dict[str, Any]:  # JSON (the Ray scenario prints what it found)
        result = getattr(a, "result", None)
        return {"ok": a.ok, "result": result.model_dump(mode="json") if hasattr(result, "model_dump") else result}

    return {"answer": plain(answer), "seen": seen, "cancelled": cancelled, "asked": asked, "after": plain(after),
            "journal": journal.read_text().split() if journal.exists() else []}


def check_progress_and_cancel(found: dict[str, Any]) -> None:
    assert found["answer"]["ok"] and found["answer"]["result"] == {"slept": 1.0}, found["answer"]
    moving = [(f, m) for f, m in found["seen"] if 0.0 < f < 1.0]
    assert moving, found["seen"]  # progress arrived while the job ran
    assert all(m.startswith("sleeping, on the Ray cluster") for _, m in moving), moving
    assert [f for f, _ in moving] == sorted(f for f, _ in moving)
    assert found["seen"][-1][0] == 1.0 and "Ray cluster" in found["seen"][-1][1]
    assert found["cancelled"] and found["asked"][-1] > 0.0
    assert found["after"]["ok"]
    assert found["journal"] == ["watched", "after"]  # the cancelled sleep stopped: it never completed
