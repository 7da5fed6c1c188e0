"""POST /v1/models and GET /v1/models/{id}: validated, stored by the hash of the canonical form."""

from __future__ import annotations

from solver.model.spec import canonical_spec, spec_id

from .support import TINY, TINY_EXPLICIT, assert_problem


def test_post_is_idempotent(client) -> None:
    first = client.post("/v1/models", json={"model": TINY_EXPLICIT})
    assert first.status_code in (200, 201), first.text
    again = client.post("/v1/models", json={"model": TINY_EXPLICIT})
    assert again.status_code == 200
    assert first.json()["id"] == again.json()["id"] == spec_id(TINY_EXPLICIT)
    assert again.headers["location"] == f"/v1/models/{spec_id(TINY_EXPLICIT)}"


def test_first_post_is_201_and_defaults_do_not_change_the_id(client) -> None:
    spec = {**TINY, "name": "models-test-unique"}
    r = client.post("/v1/models", json={"model": spec})
    assert r.status_code == 201, r.text
    written_out = canonical_spec(spec)
    r2 = client.post("/v1/models", json={"model": written_out})
    assert r2.status_code == 200 and r2.json()["id"] == r.json()["id"]


def test_get_model(client) -> None:
    mid = client.post("/v1/models", json={"model": TINY}).json()["id"]
    r = client.get(f"/v1/models/{mid}")
    assert r.status_code == 200
    body = r.json()
    assert body["id"] == mid
    assert body["spec"] == canonical_spec(TINY)
    assert body["summary"]["n_states"] == 72


def test_unknown_model_is_404(client) -> None:
    assert_problem(client.get("/v1/models/0123abcd"), 404)


def test_invalid_model_is_422_with_pointer(client) -> None:
    assert_problem(client.post("/v1/models", json={"model": {**TINY_EXPLICIT, "gamma": 0}}), 422, "/model/gamma")
    assert_problem(client.post("/v1/models", json={"model": {**TINY, "colour": 1}}), 422, "/model/colour")
    assert_problem(client.post("/v1/models", json={"model": TINY, "extra": 1}), 422, "/extra")
    assert_problem(client.post("/v1/models", json={"model": []}), 422, "/model")
    assert_problem(client.post("/v1/models", json={}), 422, "/model")


def test_too_many_states_is_422(client) -> None:
    huge = {"kind": "capture", "rows": 10, "cols": 10, "agents": [[9, 9], [0, 9], [9, 0]]}  # 100 x 101^3
    body = assert_problem(client.post("/v1/models", json={"model": huge}), 422)
    assert body["errors"][0]["pointer"].startswith("/model"), body
    assert "model-too-large" in body["type"]
