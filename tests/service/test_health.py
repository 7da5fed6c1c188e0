"""GET /healthz, /readyz, /metrics."""

from __future__ import annotations

from .support import TINY


def test_healthz(client) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_readyz(client) -> None:
    r = client.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert set(body) == {"status", "solver_processes", "ready_processes", "solver_threads"}
    assert body["status"] == "ready" and body["solver_processes"] == 2 and body["ready_processes"] >= 1


def test_metrics_count_requests_solves_and_cache(client) -> None:
    client.post("/v1/solve", json={"preset": "paper-4x4", "T": 2})
    client.post("/v1/solve", json={"model": TINY, "T": 1})
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert 'attnplan_http_requests_total{method="POST",route="/v1/solve",status="200"}' in text
    assert "attnplan_http_request_duration_seconds_bucket" in text
    assert 'attnplan_solves_total{backend="dp",kind="solve",outcome="ok"}' in text \
        or 'attnplan_solves_total{backend="lp",kind="solve",outcome="ok"}' in text
    assert "attnplan_job_queue_depth" in text
    assert 'attnplan_planner_cache_total{result="hit"}' in text

