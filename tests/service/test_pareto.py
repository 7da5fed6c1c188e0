"""POST /v1/pareto: the vertices of the Pareto boundary (answers equal the library's)."""

from __future__ import annotations

from solver import Planner, load_model

from .support import TINY, assert_problem, assert_same


def test_front_equals_library(client) -> None:
    r = client.post("/v1/pareto", json={"model": TINY, "T": 2, "objectives": ["G", "I"]})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(TINY)).pareto(2, objectives=("G", "I")).to_dict()
    assert_same(r.json(), lib, rel=1e-5, abs_=1e-6)


def test_objectives_validated(client) -> None:
    assert_problem(client.post("/v1/pareto", json={"model": TINY, "objectives": ["G"]}), 422, "/objectives")
    assert_problem(client.post("/v1/pareto", json={"model": TINY, "objectives": ["G", "Q"]}), 422,
                   "/objectives/1")


def test_vertex_policies_on_user_values(client) -> None:
    state = {"robot": "(0,0)", "agent1": "(2,2)"}
    r = client.post("/v1/pareto", json={"model": TINY, "T": 2, "lookups": [state], "table_limit": 2})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(TINY)).pareto(2, objectives=("G", "I"))
    body = r.json()
    assert len(body["vertices"]) == len(lib.vertices) >= 1
    for vd, v in zip(body["vertices"], lib.vertices):
        assert vd["policy"]["option_at_x0"] == v.policy.at_initial()
        assert vd["policy"]["lookups"][0]["option"] == v.policy.lookup(state)
        assert vd["policy"]["table"] == v.policy.table(limit=2)
