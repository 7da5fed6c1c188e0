"""POST /v1/sustaining-bound: the T found and the value curve (answers equal the library's)."""

from __future__ import annotations

from solver import Planner, load_model

from .support import TINY, assert_problem, assert_same


def test_equals_library(client) -> None:
    r = client.post("/v1/sustaining-bound", json={"model": TINY, "T_max": 6, "tol": 1e-6, "weights": [0.7, 0.3]})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(TINY)).sustaining_bound(T_max=6, tol=1e-6, weights=(0.7, 0.3)).to_dict()
    assert_same(r.json(), lib, rel=1e-6, abs_=1e-6)


def test_T_max_limit(client) -> None:
    assert_problem(client.post("/v1/sustaining-bound", json={"model": TINY, "T_max": 500}), 422, "/T_max")
