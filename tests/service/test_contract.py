"""The input contract: strict types, 400 for an unparsable body (with line and column), 4xx for any text,
correct Allow, the exactly-one-of rule in the OpenAPI document, query pointers as documented."""

from __future__ import annotations

import json

import pytest

from .support import ROOT, TINY, assert_problem


@pytest.mark.parametrize(("field", "value"), [("T", True), ("T", "4"), ("T", 4.0), ("weights", [True, 0.3]),
                                              ("weights", ["0.7", 0.3]), ("tol", "1e-8"), ("table_limit", False)])
def test_no_coercion_into_numbers(client, field, value) -> None:
    r = client.post("/v1/solve", json={"model": TINY, "T": 1, field: value})
    body = assert_problem(r, 422)
    assert any(e["pointer"].startswith(f"/{field}") for e in body["errors"]), body


def test_ints_are_numbers(client) -> None:
    r = client.post("/v1/solve", json={"model": TINY, "T": 1, "weights": [1, 0]})
    assert r.status_code == 200, r.text


@pytest.mark.parametrize(("raw", "line", "column"), [(b"{", 1, 2), (b'{"T": 1,\n  "model": }', 2, 12),
                                                     (b"\xff\xfe", 1, 1), (b"", 1, 1)])
def test_unparsable_body_is_400_with_line_and_column(client, raw, line, column) -> None:
    r = client.post("/v1/solve", content=raw, headers={"content-type": "application/json"})
    body = assert_problem(r, 400)
    assert f"line {line}, column {column}" in body["detail"], body


@pytest.mark.parametrize("route", ["/v1/models", "/v1/solve"])
@pytest.mark.parametrize("text", ["\\ud800", "a\\udfffb", "\\udc00\\ud800"])
def test_lone_surrogates_are_422_naming_the_field(client, route, text) -> None:
    raw = ('{"model": {"kind": "capture", "rows": 3, "cols": 3, "name": "' + text + '"}}').encode()
    r = client.post(route, content=raw, headers={"content-type": "application/json"})
    body = assert_problem(r, 422, "/model/name")
    assert "Unicode" in body["detail"]


def test_surrogate_in_a_key_and_in_a_lookup(client) -> None:
    raw = b'{"preset": "paper-4x4", "T": 1, "lookups": [{"robot\\ud800": "(1,0)"}]}'
    r = client.post("/v1/solve", content=raw, headers={"content-type": "application/json"})
    assert_problem(r, 422, "/lookups/0/robot\\ud800")  # the client's surrogate, shown escaped


@pytest.mark.parametrize("route", ["/v1/models", "/v1/solve"])
def test_nul_and_odd_text_are_never_5xx(client, route) -> None:
    for name in ["a\u0000b", "\u0000", "\U0001f600", "\ufeff", "x" * 1000]:
        r = client.post(route, json={"model": {**TINY, "name": name}})
        assert r.status_code < 500, (name, r.text)


def test_allow_lists_every_method(client) -> None:
    r = client.options("/v1/jobs/abc")
    assert r.status_code == 405
    assert set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "DELETE"}
    r = client.put("/v1/solve", json={})
    assert r.status_code == 405 and r.headers["allow"] == "POST"


def test_exactly_one_source_in_the_openapi_document() -> None:
    doc = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    for name in ("SolveRequest", "ConstrainedRequest", "ParetoRequest", "SustainingBoundRequest",
                 "SimulateRequest"):
        schema = doc["components"]["schemas"][name]
        assert schema["allOf"] == [{"oneOf": [{"required": ["model"]}, {"required": ["model_id"]},
                                              {"required": ["preset"]}]}]
        for source in ("model", "model_id", "preset"):
            assert "null" not in json.dumps(schema["properties"][source]), (name, source)


def test_explicit_null_source_is_refused(client) -> None:
    assert_problem(client.post("/v1/solve", json={"model": None, "preset": "paper-4x4", "T": 1}), 422)


def test_query_pointer_is_documented_form(client) -> None:
    body = assert_problem(client.post("/v1/solve?mode=later", json={"model": TINY}), 422, "query:mode")
    assert "query:<name>" in (ROOT / "service" / "README.md").read_text()
    assert body["errors"][0]["pointer"] == "query:mode"


@pytest.mark.parametrize("source", ["model", "model_id", "preset"])
def test_null_source_alone_is_422(client, source) -> None:
    assert_problem(client.post("/v1/solve", json={source: None, "T": 1}), 422)


def test_unknown_query_parameter_is_422(client) -> None:
    body = assert_problem(client.post("/v1/solve?T=1&colour=red", json={"model": TINY}), 422, "query:T")
    assert "query:colour" in {e["pointer"] for e in body["errors"]}
