"""GET /v1/presets and /v1/presets/{name}: the built-in models as full specs."""

from __future__ import annotations

from solver import preset_spec
from solver.model.spec import spec_id

from .support import assert_problem


def test_list_has_paper(client) -> None:
    r = client.get("/v1/presets")
    assert r.status_code == 200
    names = [p["name"] for p in r.json()["presets"]]
    assert "paper-4x4" in names


def test_get_paper(client) -> None:
    r = client.get("/v1/presets/paper-4x4")
    assert r.status_code == 200
    body = r.json()
    assert body["spec"] == preset_spec("paper-4x4")
    assert body["id"] == spec_id(preset_spec("paper-4x4"))
    assert body["query"]["weights"] == [0.7, 0.3]
    # the full spec is a model: posting it gives the same id
    posted = client.post("/v1/models", json={"model": body["spec"]})
    assert posted.json()["id"] == body["id"]


def test_unknown_preset_is_404(client) -> None:
    assert_problem(client.get("/v1/presets/paper-9x9"), 404)
