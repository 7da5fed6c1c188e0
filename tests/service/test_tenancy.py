"""Every stored object has an owner: another tenant gets exactly what it gets for an object that was never
stored (404, or the 422 of an unknown model id), on every route; posting another tenant's spec answers as for a
new model (201); answers and planners are not shared between tenants (no ``cache_hit`` from another's work)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from .support import TINY, assert_problem, service_client, wait_job

ALICE = {"Authorization": "Bearer alice-token-0123456789"}
BOB = {"Authorization": "Bearer bob-token-0123456789ab"}
NEVER = "0" * 64  # an id nobody stored
ALICES_SPEC = {**TINY, "agents": [[2, 0]]}  # only alice stores this one


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    with service_client(tmp_path_factory.mktemp("tenancy"), solver_workers=1, test_hooks=True,
                        api_tokens={"alice": ALICE["Authorization"][7:], "bob": BOB["Authorization"][7:]}) as c:
        yield c


@pytest.fixture(scope="module")
def alices(two: TestClient) -> dict[str, Any]:
    """Alice's model, job and controller."""
    m = two.post("/v1/models", json={"model": ALICES_SPEC}, headers=ALICE)
    assert m.status_code == 201, m.text
    job = two.post("/v1/solve?mode=async", json={"model_id": m.json()["id"], "T": 1}, headers=ALICE)
    assert job.status_code == 202, job.text
    assert wait_job(two, job.headers["location"], headers=ALICE)["status"] == "succeeded"
    ctl = two.post("/v1/controllers", json={"model_id": m.json()["id"], "T": 2}, headers=ALICE)
    assert ctl.status_code == 201, ctl.text
    return {"model": m.json()["id"], "job": job.json()["id"], "controller": ctl.json()}


def same_problem(a: Any, b: Any, secret: str) -> None:
    """Two problem answers that differ only by the id they name: nothing tells the other tenant's object apart."""
    assert a.status_code == b.status_code
    assert a.headers["content-type"] == b.headers["content-type"]
    assert a.text.replace(secret, "ID") == b.text.replace(NEVER, "ID"), (a.text, b.text)


def test_models(two, alices) -> None:
    mid = alices["model"]
    assert two.get(f"/v1/models/{mid}", headers=ALICE).status_code == 200
    same_problem(two.get(f"/v1/models/{mid}", headers=BOB), two.get(f"/v1/models/{NEVER}", headers=BOB), mid)
    assert_problem(two.get(f"/v1/models/{mid}", headers=BOB), 404)
    spec = {**TINY, "agents": [[0, 2]]}
    mine = two.post("/v1/models", json={"model": spec}, headers=ALICE)
    assert mine.status_code == 201
    assert two.post("/v1/models", json={"model": spec}, headers=ALICE).status_code == 200  # alice's, stored before
    bobs = two.post("/v1/models", json={"model": spec}, headers=BOB)
    assert bobs.status_code == 201 and bobs.json()["id"] == mine.json()["id"]  # new for bob: his own copy
    assert two.post("/v1/models", json={"model": spec}, headers=BOB).status_code == 200


@pytest.mark.parametrize("route,query", [
    ("/v1/solve", {"T": 1}), ("/v1/constrained", {"T": 1, "bounds": [{"objective": "K", "op": "<=", "value": 5}]}),
    ("/v1/pareto", {"T": 1}), ("/v1/sustaining-bound", {"T_max": 2}), ("/v1/simulate", {"T": 1, "episodes": 5})])
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_planning_routes_do_not_see_another_tenants_model(two, route, query, mode) -> None:
    mid = two.post("/v1/models", json={"model": {**TINY, "rows": 4}}, headers=ALICE).json()["id"]
    ok = two.post(f"{route}?mode={mode}", json={"model_id": mid, **query}, headers=ALICE)
    assert ok.status_code == (200 if mode == "sync" else 202), ok.text
    theirs = two.post(f"{route}?mode={mode}", json={"model_id": mid, **query}, headers=BOB)
    never = two.post(f"{route}?mode={mode}", json={"model_id": NEVER, **query}, headers=BOB)
    assert_problem(theirs, 422, "/model_id")
    same_problem(theirs, never, mid)


def test_batch(two, alices) -> None:
    body = {"items": [{"query": "solve", "model_id": alices["model"], "T": 1}]}
    assert two.post("/v1/batch", json=body, headers=ALICE).status_code == 202
    theirs = two.post("/v1/batch", json=body, headers=BOB)
    assert_problem(theirs, 422, "/items/0/model_id")
    never = two.post("/v1/batch", json={"items": [{"query": "solve", "model_id": NEVER, "T": 1}]}, headers=BOB)
    same_problem(theirs, never, alices["model"])


def test_jobs(two, alices) -> None:
    jid = alices["job"]
    assert two.get(f"/v1/jobs/{jid}", headers=ALICE).status_code == 200
    for method in ("GET", "DELETE"):
        theirs = two.request(method, f"/v1/jobs/{jid}", headers=BOB)
        assert_problem(theirs, 404)
        same_problem(theirs, two.request(method, f"/v1/jobs/{NEVER}", headers=BOB), jid)


def test_controllers(two, alices) -> None:
    ctl = alices["controller"]
    cid = ctl["id"]
    obs = {v: "(0,0)" for v in ctl["sense_now"]}
    never_cid = "0" * 32
    calls = [("GET", "", None), ("POST", "/step", {"observation": obs}),
             ("POST", "/step", {"observation": obs, "token": ctl["token"]}), ("POST", "/episodes", {})]
    for method, tail, body in calls:
        theirs = two.request(method, f"/v1/controllers/{cid}{tail}", json=body, headers=BOB)
        assert_problem(theirs, 404)
        never = two.request(method, f"/v1/controllers/{never_cid}{tail}", json=body, headers=BOB)
        assert theirs.text.replace(cid, "ID") == never.text.replace(never_cid, "ID")
    assert two.get(f"/v1/controllers/{cid}", headers=ALICE).status_code == 200
    theirs = two.post("/v1/controllers", json={"model_id": alices["model"], "T": 2}, headers=BOB)
    assert_problem(theirs, 422, "/model_id")
    same_problem(theirs, two.post("/v1/controllers", json={"model_id": NEVER, "T": 2}, headers=BOB), alices["model"])


def test_idempotency_keys_are_per_tenant(two) -> None:
    key = {"Idempotency-Key": "shared-key"}
    a = two.post("/v1/_test/sleep?mode=async&seconds=0.05", headers={**ALICE, **key})
    b = two.post("/v1/_test/sleep?mode=async&seconds=0.05", headers={**BOB, **key})
    assert a.status_code == b.status_code == 202 and a.json()["id"] != b.json()["id"]
    assert_problem(two.get(a.headers["location"], headers=BOB), 404)


def test_no_cache_is_shared_between_tenants(two) -> None:
    spec = {**TINY, "rows": 5}
    mid = two.post("/v1/models", json={"model": spec}, headers=ALICE).json()["id"]
    assert two.post("/v1/models", json={"model": spec}, headers=BOB).json()["id"] == mid
    query = {"model_id": mid, "T": 2, "weights": [0.5, 0.5]}
    first = two.post("/v1/solve", json=query, headers=ALICE).json()
    again = two.post("/v1/solve", json=query, headers=ALICE).json()
    assert again["cache_hit"] is True  # alice's own answer, cached
    bobs = two.post("/v1/solve", json=query, headers=BOB).json()
    assert bobs["cache_hit"] is False  # nothing of alice's served bob: not her answer, not her warm planner
    assert bobs["objectives"] == first["objectives"]
    other = {**TINY, "rows": 4, "cols": 4}  # inline, never stored: the planner is keyed by tenant too
    q = {"model": other, "T": 2, "weights": [0.4, 0.6]}
    assert two.post("/v1/solve", json=q, headers=ALICE).json()["cache_hit"] is False
    assert two.post("/v1/solve", json=q, headers=ALICE).json()["cache_hit"] is True
    assert two.post("/v1/solve", json=q, headers=BOB).json()["cache_hit"] is False


def test_presets_are_public(two) -> None:
    assert two.get("/v1/presets/paper-4x4", headers=ALICE).json() == two.get("/v1/presets/paper-4x4",
                                                                              headers=BOB).json()
