"""Error classes: 401 (token), 413 (body), 429 (queue), 504 (time limit); never a 500 for bad input."""

from __future__ import annotations

import pytest

from .support import SLOW, SLOW_T, TINY, assert_problem, service_client, sleep_job, wait_job, wait_ready


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    """An app with a token and a small body limit."""
    with service_client(tmp_path_factory.mktemp("guarded"), solver_workers=1, api_token="s3cret-token-0123456789",
                        max_body_bytes=4096) as c:
        yield c


def test_token_required(guarded) -> None:
    body = assert_problem(guarded.post("/v1/solve", json={"model": TINY, "T": 1}), 401)
    assert "unauthorized" in body["type"]
    r = guarded.post("/v1/solve", json={"model": TINY, "T": 1}, headers={"Authorization": "Bearer wrong"})
    assert_problem(r, 401)
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert_problem(guarded.get("/v1/presets", headers={"Authorization": "Basic czNjcmV0"}), 401)
    assert_problem(guarded.get("/metrics"), 401)
    ok = guarded.post("/v1/solve", json={"model": TINY, "T": 1},
                      headers={"Authorization": "Bearer s3cret-token-0123456789"})
    assert ok.status_code == 200, ok.text


def test_health_stays_open(guarded) -> None:
    assert guarded.get("/healthz").status_code == 200
    assert guarded.get("/readyz").status_code == 200


def test_body_too_large(guarded) -> None:
    big = {"model": {**TINY, "name": "x" * 5000}, "T": 1}
    r = guarded.post("/v1/solve", json=big, headers={"Authorization": "Bearer s3cret-token-0123456789"})
    assert_problem(r, 413)

    def chunks():  # streamed without Content-Length
        yield b'{"model": {"kind": "capture", "name": "'
        for _ in range(10):
            yield b"y" * 1000
        yield b'"}}'

    r = guarded.post("/v1/models", content=chunks(), headers={"Authorization": "Bearer s3cret-token-0123456789",
                                                              "Content-Type": "application/json"})
    assert_problem(r, 413)


@pytest.mark.parametrize("payload", [b"{not json", b"[]", b"null", b'{"model": 3}', b'{"T": "four"}',
                                     b'{"preset": "paper-4x4", "T": 1e400}', "\u00ff".encode("latin-1")])
def test_garbage_is_4xx(client, payload) -> None:
    r = client.post("/v1/solve", content=payload, headers={"Content-Type": "application/json"})
    assert 400 <= r.status_code < 500, r.text
    assert r.headers["content-type"].startswith("application/problem+json")


def test_wrong_method_and_path(client) -> None:
    assert_problem(client.get("/v1/solve"), 405)
    assert_problem(client.get("/v1/nothing-here"), 404)


def test_queue_full_and_timeout(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, queue_size=0, solve_timeout_s=1.0, retry_after_s=3) as c:
        job = sleep_job(c, 60)
        # the only solver process is busy and no place is left in the queue
        r = c.post("/v1/solve", json={"model": TINY, "T": 1})
        assert_problem(r, 429)
        assert r.headers["retry-after"] == "3"
        assert_problem(c.post("/v1/solve?mode=async", json={"model": TINY, "T": 1}), 429)
        c.delete(job)
        assert wait_job(c, job, timeout=20)["status"] == "cancelled"
        # a synchronous task over its time limit: 504, and the solver process is replaced
        body = assert_problem(c.post("/v1/_test/sleep?seconds=30"), 504)
        assert "replaced" in body["detail"]
        wait_ready(c, timeout=60)  # the replacement process comes up (its start-up is not the solve's time limit)
        r = c.post("/v1/solve", json={"model": TINY, "T": 1})
        assert r.status_code == 200, r.text
        assert 'attnplan_solver_restarts_total{reason="timeout"}' in c.get("/metrics").text


def test_timeout_of_a_real_solve(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, solve_timeout_s=0.5) as c:
        assert_problem(c.post("/v1/solve", json={"model": SLOW, "T": SLOW_T}), 504)


def test_job_time_limit_fails_the_job(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, job_timeout_s=1.0) as c:
        r = c.post("/v1/_test/sleep?mode=async&seconds=30")
        job = wait_job(c, r.headers["location"], timeout=30)
        assert job["status"] == "timed_out" and job["reason"] == "timeout"
        assert job["error"]["status"] == 504
