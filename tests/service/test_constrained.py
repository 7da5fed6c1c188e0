"""POST /v1/constrained: maximise one objective subject to bounds (answers equal the library's)."""

from __future__ import annotations

import pytest

from solver import Planner, load_model, preset_spec

from .support import TINY, assert_problem, assert_same


def test_budget_equals_library(client) -> None:
    q = {"T": 2, "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 75.0}]}
    r = client.post("/v1/constrained", json={"preset": "paper-4x4", **q})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(preset_spec("paper-4x4"))).constrained(2, maximize="G", bounds=[("K", "<=", 75.0)])
    d = lib.to_dict()
    body = r.json()
    assert d["status"] == "optimal" and len(d["mixture"]) >= 1
    # the solver's maps keyed by bound labels are lists of typed items on the wire (in the order of the bounds)
    slack = d["info"].pop("bound_slack")
    assert body["info"].pop("bound_slack") == [
        {"objective": "K", "op": "<=", "value": 75.0, "slack": pytest.approx(slack["K <= 75.0"], abs=1e-6)}]
    assert d.pop("best_achievable") == {} and body.pop("best_achievable") == []  # feasible: nothing to report
    assert_same(body, d, rel=1e-5, abs_=1e-6)
    for item, component in zip(body["mixture"], lib.mixture):
        assert item["policy"]["option_at_x0"] == component.policy.at_initial()
    assert sum(item["probability"] for item in body["mixture"]) == pytest.approx(1.0)


def test_infeasible_is_a_status(client) -> None:
    r = client.post("/v1/constrained", json={"model": TINY, "T": 2, "maximize": "G",
                                             "bounds": [{"objective": "I", "op": ">=", "value": 1e9}]})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "infeasible" and body["value"] is None and body["mixture"] == []
    lib = Planner(load_model(TINY)).constrained(2, maximize="G", bounds=[("I", ">=", 1e9)])
    (key, best), = lib.best_achievable.items()
    assert key == "I >="
    assert body["best_achievable"] == [{"objective": "I", "op": ">=", "value": pytest.approx(best, abs=1e-9)}]


def test_bad_bound_is_422(client) -> None:
    r = client.post("/v1/constrained", json={"model": TINY, "bounds": [{"objective": "Z", "op": "<=",
                                                                        "value": 1}]})
    assert_problem(r, 422, "/bounds/0/objective")


def test_randomized_policy_on_user_values(client) -> None:
    state = {"robot": "(0,0)", "agent1": "(2,2)"}
    q = {"T": 2, "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 5.0}]}
    r = client.post("/v1/constrained", json={"model": TINY, **q, "lookups": [state], "table_limit": 3})
    assert r.status_code == 200, r.text
    lib = Planner(load_model(TINY)).constrained(2, maximize="G", bounds=[("K", "<=", 5.0)])
    body = r.json()
    assert body["status"] == lib.status.value
    if lib.policy is not None:
        assert body["policy"]["option_at_x0"] == lib.policy.at_initial()
        assert body["policy"]["lookups"][0]["option"] == lib.policy.lookup(state)
        assert body["policy"]["table"] == lib.policy.table(limit=3)
