"""Strict parsing: a duplicate JSON key is a 400 naming the key and its pointer (never "the last one wins"); a
repeated query parameter is a 422; an explicit null is refused wherever the schema does not allow it (and the
committed schema agrees with the code, field by field)."""

from __future__ import annotations

import json

import pytest

from service.problems import DuplicateKeyError, loads_strict

from .support import PAPER_X0, TINY, assert_problem

JSON = {"content-type": "application/json"}


@pytest.mark.parametrize("text,pointer,key", [
    ('{"T": 4, "x": 1, "T": 3}', "/T", "T"),
    ('{"model": {"kind": "capture", "rows": 3, "rows": 4}}', "/model/rows", "rows"),
    ('{"items": [{"query": "solve"}, {"a": 1, "a": 2}]}', "/items/1/a", "a"),
    ('{"a/b": 1, "a/b": 2}', "/a~1b", "a/b"),
])
def test_loads_strict_names_the_first_duplicate(text, pointer, key) -> None:
    with pytest.raises(DuplicateKeyError) as ei:
        loads_strict(text)
    assert (ei.value.pointer, ei.value.key) == (pointer, key)
    assert loads_strict(text.replace(f'"{key}": 2', '"other": 2')) if key == "a" else True


def test_loads_strict_is_json_loads_otherwise() -> None:
    text = '{"a": [1, {"b": null, "c": "\\u00e9"}], "d": 1.5e3}'
    assert loads_strict(text) == json.loads(text)
    with pytest.raises(json.JSONDecodeError):
        loads_strict("{not json")


@pytest.mark.parametrize("route,body", [
    ("/v1/solve", '{"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3], "T": 3}'),
    ("/v1/models", '{"model": {"kind": "capture", "rows": 3, "cols": 3, "cols": 4}}'),
    ("/v1/controllers", '{"preset": "paper-4x4", "seed": 1, "seed": 2}'),
    ("/v1/batch", '{"items": [{"query": "solve", "preset": "paper-4x4", "T": 1, "T": 2}]}'),
])
def test_duplicate_keys_are_a_400_naming_the_key(client, route, body) -> None:
    r = client.post(route, content=body, headers=JSON)
    problem = assert_problem(r, 400)
    assert problem["type"].endswith("/duplicate-key")
    key = problem["errors"][0]["pointer"].rsplit("/", 1)[1]
    assert f"duplicate key {key!r}" in problem["detail"]


def test_the_duplicate_pointer_is_exact(client) -> None:
    r = client.post("/v1/solve", content='{"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3], "T": 3}',
                    headers=JSON)
    assert assert_problem(r, 400, "/T")["errors"] == [{"pointer": "/T", "detail": "duplicate key 'T'"}]


@pytest.mark.parametrize("query", ["mode=sync&mode=async", "mode=async&mode=async"])
def test_repeated_query_parameters_are_a_422(client, query) -> None:
    r = client.post(f"/v1/solve?{query}", json={"preset": "paper-4x4", "T": 1})
    assert_problem(r, 422, "query:mode")


def test_repeated_query_parameters_on_any_route(client) -> None:
    assert_problem(client.post("/v1/_test/sleep?seconds=0&seconds=1"), 422, "query:seconds")


@pytest.mark.parametrize("route,body,pointer", [
    ("/v1/controllers", {"preset": "paper-4x4", "budget": None}, "/budget"),
    ("/v1/controllers", {"preset": "paper-4x4", "weights": None}, "/weights"),
    ("/v1/solve", {"preset": None, "model": TINY}, "/preset"),
    ("/v1/solve", {"model_id": None, "preset": "paper-4x4"}, "/model_id"),
    ("/v1/pareto", {"model": None}, "/model"),
])
def test_explicit_null_where_the_schema_has_none(client, route, body, pointer) -> None:
    problem = assert_problem(client.post(route, json=body), 422, pointer)
    assert "must not be null" in problem["detail"]


def test_controller_step_and_episode_nulls(client) -> None:
    c = client.post("/v1/controllers", json={"preset": "paper-4x4", "T": 2})
    assert c.status_code == 201, c.text
    cid = c.json()["id"]
    for tail, body, pointer in [("/episodes", {"u": None}, "/u"), ("/episodes", {"episode": None}, "/episode"),
                                ("/step", {"observation": PAPER_X0, "u": None}, "/u"),
                                ("/step", {"observation": PAPER_X0, "token": None}, "/token")]:
        assert_problem(client.post(f"/v1/controllers/{cid}{tail}", json=body), 422, pointer)


def test_a_bad_value_in_an_optional_field_points_at_the_field(client) -> None:
    r = client.post("/v1/controllers", json={"preset": "paper-4x4", "budget": {
        "bounds": [{"objective": "K", "op": "<=", "value": 60}], "tol": 0}})
    problem = assert_problem(r, 422, "/budget/tol")
    assert [e["pointer"] for e in problem["errors"]] == ["/budget/tol"]  # no union member named, no null branch


def _allows_null(schema: dict, comps: dict) -> bool:
    if "$ref" in schema:
        return _allows_null(comps[schema["$ref"].rsplit("/", 1)[1]], comps)
    if schema.get("type") == "null" or schema.get("const", 0) is None:
        return True
    return any(_allows_null(s, comps) for s in schema.get("anyOf", []) + schema.get("oneOf", []))


def test_schema_and_code_agree_on_null_for_every_request_field(client) -> None:
    """For every property of every request body in the document: null is accepted by the code exactly where the
    schema allows it (checked through pydantic, the code the routes run)."""
    from service import controllers, schemas
    from service.routes import batch

    comps = client.get("/openapi.json").json()["components"]["schemas"]
    models = {m.__name__: m for m in (schemas.SolveRequest, schemas.ConstrainedRequest, schemas.ParetoRequest,
                                       schemas.SustainingBoundRequest, schemas.SimulateRequest,
                                       schemas.ModelCreateRequest, controllers.ControllerCreateRequest,
                                       controllers.ControllerStepRequest, controllers.ControllerResetRequest,
                                       controllers.BudgetQuery, batch.SolveItem)}
    checked = 0
    for name, model in models.items():
        for prop, sub in comps[name]["properties"].items():
            errors = []
            try:
                model.model_validate({prop: None})
            except Exception as exc:  # noqa: BLE001 - a ValidationError (other fields may be missing too)
                errors = [e for e in exc.errors() if e["loc"][:1] == (prop,)]  # type: ignore[attr-defined]
            assert (not errors) == _allows_null(sub, comps), (name, prop, errors)
            checked += 1
    assert checked > 40
