"""Tenants (job ownership, metrics, limits), documents behind the token, idempotency keys, queue sizing (protected
mode: test_protection.py; every route with two tenants: test_tenancy.py)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from service.settings import Settings

from .support import TINY, assert_problem, service_client, wait_job

ALICE = {"Authorization": "Bearer alice-token-0123456789"}
BOB = {"Authorization": "Bearer bob-token-0123456789ab"}


@pytest.fixture(scope="module")
def tenants(tmp_path_factory):
    with service_client(tmp_path_factory.mktemp("tenants"), solver_workers=1,
                        api_tokens={"alice": "alice-token-0123456789", "bob": "bob-token-0123456789ab"}) as c:
        yield c


def test_each_tenant_sees_only_its_own_jobs(tenants) -> None:
    r = tenants.post("/v1/solve?mode=async", json={"model": TINY, "T": 1}, headers=ALICE)
    assert r.status_code == 202, r.text
    loc = r.headers["location"]
    assert wait_job(tenants, loc, headers=ALICE)["status"] == "succeeded"
    assert_problem(tenants.get(loc, headers=BOB), 404)
    assert_problem(tenants.delete(loc, headers=BOB), 404)
    assert_problem(tenants.get(loc), 401)
    metrics = tenants.get("/metrics", headers=BOB).text
    assert 'attnplan_tenant_requests_total{tenant="alice"}' in metrics


def test_documents_follow_the_token(tenants, tmp_path) -> None:
    assert_problem(tenants.get("/openapi.json"), 401)
    assert_problem(tenants.get("/docs"), 401)
    assert tenants.get("/openapi.json", headers=ALICE).json()["info"]["title"].startswith("attnplan")
    assert tenants.get("/docs", headers=ALICE).status_code == 200
    assert tenants.get("/healthz").status_code == 200
    with service_client(tmp_path, solver_workers=1, api_token="docs-token-0123456789", public_docs=True) as c:
        assert c.get("/openapi.json").status_code == 200


def test_idempotent_submit(tenants) -> None:
    body = {"model": TINY, "T": 2, "weights": [0.6, 0.4]}
    key = {"Idempotency-Key": "job-42"}
    first = tenants.post("/v1/solve?mode=async", json=body, headers={**ALICE, **key})
    again = tenants.post("/v1/solve?mode=async", json=body, headers={**ALICE, **key})
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    other = tenants.post("/v1/solve?mode=async", json={**body, "T": 3}, headers={**ALICE, **key})
    assert_problem(other, 422, "header:Idempotency-Key")
    # keys are per tenant: bob's "job-42" is his own
    bobs = tenants.post("/v1/solve?mode=async", json=body, headers={**BOB, **key})
    assert bobs.status_code == 202 and bobs.json()["id"] != first.json()["id"]
    # synchronous: the same answer, replayed
    sync = {"Idempotency-Key": "sync-1"}
    a = tenants.post("/v1/solve", json=body, headers={**ALICE, **sync})
    b = tenants.post("/v1/solve", json=body, headers={**ALICE, **sync})
    assert a.status_code == b.status_code == 200 and a.json() == b.json()
    assert b.headers.get("idempotent-replayed") == "true"
    m1 = tenants.post("/v1/models", json={"model": TINY}, headers={**ALICE, "Idempotency-Key": "m"})
    m2 = tenants.post("/v1/models", json={"model": TINY}, headers={**ALICE, "Idempotency-Key": "m"})
    assert m1.json() == m2.json() and m1.status_code == m2.status_code
    assert_problem(tenants.post("/v1/models", json={"model": {**TINY, "rows": 4}},
                                headers={**ALICE, "Idempotency-Key": "m"}), 422, "header:Idempotency-Key")


def test_per_tenant_rate_and_solve_limits(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1,
                        api_tokens={"alice": "alice-token-0123456789", "bob": "bob-token-0123456789ab"},
                        tenant_rate="2 per 4 seconds", tenant_max_solves=1) as c:
        codes = [c.post("/v1/solve", json={"model": TINY, "T": 1}, headers=ALICE).status_code for _ in range(3)]
        assert codes == [200, 200, 429]
        r = c.post("/v1/solve", json={"model": TINY, "T": 1}, headers=ALICE)
        assert_problem(r, 429)
        assert int(r.headers["retry-after"]) >= 1
        assert c.post("/v1/solve", json={"model": TINY, "T": 1}, headers=BOB).status_code == 200  # bob's own
        job = c.post("/v1/_test/sleep?mode=async&seconds=2", headers=BOB)
        assert job.status_code == 202
        busy = c.post("/v1/solve", json={"model": TINY, "T": 1}, headers=BOB)
        assert_problem(busy, 429)
        assert "too-many-solves" in busy.json()["type"]


def test_queue_bound_fits_64_and_20_clients_see_no_429(tmp_path) -> None:
    assert Settings(warm_presets=[]).queue_size >= 64
    with service_client(tmp_path, solver_workers=2, queue_size=Settings(warm_presets=[]).queue_size) as c:
        def one(i: int) -> int:
            return c.post("/v1/_test/sleep?seconds=0.2").status_code

        t0 = time.monotonic()
        with ThreadPoolExecutor(20) as ex:  # 20 closed-loop clients, 3 requests each
            codes = list(ex.map(one, range(60)))
        assert codes == [200] * 60, codes
        assert time.monotonic() - t0 >= 60 * 0.2 / 2  # they did queue behind the two solver processes
