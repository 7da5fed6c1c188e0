"""POST /v1/simulate: Monte-Carlo estimates with 95% intervals (same seed, same answer as the library)."""

from __future__ import annotations

from solver import Planner, load_model

from .support import TINY, assert_problem, assert_same


def test_equals_library(client) -> None:
    r = client.post("/v1/simulate", json={"model": TINY, "T": 2, "episodes": 200, "seed": 7})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(TINY)).simulate(2, weights=(0.7, 0.3), episodes=200, seed=7).to_dict()
    body = r.json()
    assert_same(body, lib, rel=1e-9, abs_=1e-9, extra={"model_id", "cache_hit", "timings", "kind"})
    # an estimate, never a certified solve: its own kind and no solver status
    assert body["kind"] == "estimate" and "status" not in body
    for k in ("G", "I", "K", "weighted"):
        lo, hi = body["estimates"][k]["ci95"]
        assert lo <= body["estimates"][k]["mean"] <= hi


def test_episode_limit(client) -> None:
    assert_problem(client.post("/v1/simulate", json={"model": TINY, "episodes": 10**6}), 422, "/episodes")
