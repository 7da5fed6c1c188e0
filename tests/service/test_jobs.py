"""GET and DELETE /v1/jobs/{id}: status, progress, result; cancellation of queued and running jobs."""

from __future__ import annotations

import time

import pytest

from .support import SLOW, SLOW_T, TINY, assert_problem, service_client, sleep_job, wait_job


def test_unknown_job_is_404(client) -> None:
    assert_problem(client.get("/v1/jobs/0123abcd"), 404)
    assert_problem(client.delete("/v1/jobs/0123abcd"), 404)
    assert_problem(client.get("/v1/jobs/not-hex!"), 422)


def test_job_result_and_finished_job_cannot_be_cancelled(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
    assert r.status_code == 202
    job = wait_job(client, r.headers["location"])
    assert job["status"] == "succeeded" and job["result"]["status"] == "optimal"
    assert job["finished"] >= job["started"] >= job["created"]
    assert_problem(client.delete(r.headers["location"]), 409)


def test_rejected_job_carries_the_problem(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": {**TINY, "gamma": 7}, "T": 1})
    assert r.status_code == 202
    job = wait_job(client, r.headers["location"])
    assert job["status"] == "rejected" and job["reason"] == "invalid" and job["attempts"] == 1
    assert job["error"]["status"] == 422
    assert job["error"]["errors"][0]["pointer"] == "/model/gamma"


def test_cancel_running_solve(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": SLOW, "T": SLOW_T})
    assert r.status_code == 202
    loc = r.headers["location"]
    wait_job(client, loc, until=("running",))
    d = client.delete(loc)
    if d.status_code == 409:
        pytest.skip("the solve finished before it could be cancelled (a faster solver: use a larger SLOW)")
    assert d.status_code == 202, d.text
    assert d.json()["cancel_requested"] is True
    job = wait_job(client, loc, timeout=20)
    assert job["status"] == "cancelled" and job["reason"] == "cancelled"
    assert client.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


@pytest.mark.parametrize("ignore_cancel", [False, True], ids=["cooperative", "killed-after-grace"])
def test_cancel_running_job(client, ignore_cancel) -> None:
    loc = sleep_job(client, 60, ignore_cancel=ignore_cancel)
    t0 = time.monotonic()
    d = client.delete(loc)
    assert d.status_code == 202, d.text
    job = wait_job(client, loc, timeout=20)
    assert job["status"] == "cancelled" and job["reason"] == "cancelled"
    assert time.monotonic() - t0 < 5
    # the pool is healthy afterwards (a solver process that ignored the request was replaced)
    assert client.post("/v1/solve", json={"model": TINY, "T": 1}).status_code == 200


def test_progress_is_reported(client) -> None:
    loc = sleep_job(client, 3)
    deadline = time.monotonic() + 10
    while (job := client.get(loc).json())["progress"] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert 0 < job["progress"] <= 1 and job["message"] in ("sleeping", "")
    assert wait_job(client, loc)["status"] == "succeeded"


def test_cancel_queued_job(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1) as c:
        running = sleep_job(c, 60)
        queued = c.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
        assert queued.status_code == 202
        d = c.delete(queued.headers["location"])
        assert d.status_code == 202 and d.json()["status"] == "cancelled"
        c.delete(running)
        assert wait_job(c, running, timeout=20)["status"] == "cancelled"
        assert c.get(queued.headers["location"]).json()["status"] == "cancelled"
