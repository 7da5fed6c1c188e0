"""Crashes of a solver process: a synchronous request is retried once transparently, else 503 + Retry-After (never
500); a job is re-queued and retried, its attempts counted and capped."""

from __future__ import annotations

from .support import assert_problem, service_client, wait_job


def test_sync_request_survives_one_crash(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1) as c:
        marker = tmp_path / "crashed-once"
        r = c.post(f"/v1/_test/sleep?seconds=0.1&crash_marker={marker}")
        assert r.status_code == 200, r.text
        assert marker.exists()  # the first attempt did die
        assert r.json()["slept"] == 0.1


def test_sync_request_crashing_every_time_is_503(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1) as c:
        r = c.post("/v1/_test/sleep?seconds=0.1&crash_marker=always")
        body = assert_problem(r, 503)
        assert "crashed" in body["type"] and int(r.headers["retry-after"]) >= 1
        assert "2 attempts" in body["detail"]
        assert c.post("/v1/_test/sleep?seconds=0.1").status_code == 200  # the process was replaced


def test_job_is_retried_after_a_crash(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, dispatch_s=0.1) as c:
        marker = tmp_path / "job-crashed-once"
        r = c.post(f"/v1/_test/sleep?mode=async&seconds=0.1&crash_marker={marker}")
        assert r.status_code == 202
        job = wait_job(c, r.headers["location"], timeout=60)
        assert (job["status"], job["attempts"], job["result"]["slept"]) == ("succeeded", 2, 0.1), job


def test_job_attempts_are_capped(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, dispatch_s=0.1, job_max_attempts=2) as c:
        r = c.post("/v1/_test/sleep?mode=async&seconds=0.1&crash_marker=always")
        job = wait_job(c, r.headers["location"], timeout=60)
        assert (job["status"], job["reason"], job["attempts"], job["max_attempts"]) == ("failed", "crashed", 2, 2)
        assert job["error"]["status"] == 503
