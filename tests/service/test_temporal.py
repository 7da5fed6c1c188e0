"""A temporal task (SPEC §8) through the service: a spec of kind 'temporal' is a model like any other, and a
formula outside the co-safe fragment is a 422 naming the operator at its pointer."""

from __future__ import annotations

import shutil

import pytest

from .support import TINY, assert_problem

pytestmark = pytest.mark.skipif(shutil.which("mona") is None, reason="MONA (Debian 'mona') is not installed")


def _task(formula: str) -> dict:
    return {"kind": "temporal", "model": TINY, "formula": formula,
            "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(2,2)"}]}}}


def test_temporal_model_is_stored_with_its_product(client) -> None:
    r = client.post("/v1/models", json={"model": _task("!corner U caught")})
    assert r.status_code in (200, 201), r.text
    got = client.get(f"/v1/models/{r.json()['id']}").json()
    assert got["summary"]["variables"][-1] == "task" and got["summary"]["kind"] == "temporal"
    assert got["summary"]["n_states"] == 72 * 3  # the DFA of "!corner U caught": waiting, accepted, rejected


def test_formula_outside_the_fragment_is_422(client) -> None:
    r = client.post("/v1/models", json={"model": _task("G !corner & F caught")})
    assert_problem(r, 422, "/model/formula")
    assert "G (always)" in r.text
