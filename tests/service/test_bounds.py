"""Bounded work, decided before the work starts: a floor on ``tol`` and on weights (schema and code agree),
every field checked before the solve (a Pareto request's lookups), imported models sized before they are built."""

from __future__ import annotations

import pytest

from service.schemas import TOL_MIN, WEIGHT_MIN
from service.tasks import Task
from service.worker import PlannerCache, run_task

from .support import PAPER_X0, TINY, assert_problem

TOL_ROUTES = [("/v1/solve", {}), ("/v1/constrained", {}), ("/v1/pareto", {}), ("/v1/sustaining-bound", {"T_max": 2})]


@pytest.mark.parametrize("route,query", TOL_ROUTES)
@pytest.mark.parametrize("tol", [5e-324, 1e-13, TOL_MIN / 2])
def test_tol_has_a_floor(client, route, query, tol) -> None:
    assert_problem(client.post(route, json={"model": TINY, "T": 1, "tol": tol, **query}), 422, "/tol")


def test_the_floor_itself_is_accepted(client) -> None:
    r = client.post("/v1/solve", json={"model": TINY, "T": 1, "tol": TOL_MIN})
    assert r.status_code == 200, r.text


def test_controller_budget_tol_has_the_floor_too(client) -> None:
    r = client.post("/v1/controllers", json={"preset": "paper-4x4", "T": 2, "budget": {
        "bounds": [{"objective": "K", "op": "<=", "value": 60}], "tol": 1e-300}})
    assert_problem(r, 422, "/budget/tol")


@pytest.mark.parametrize("route", ["/v1/solve", "/v1/sustaining-bound", "/v1/simulate", "/v1/controllers"])
@pytest.mark.parametrize("weights,pointer", [([5e-324, 1.0], "/weights/0"), ([1.0, WEIGHT_MIN / 10], "/weights/1"),
                                             ([1e300, 1e300], "/weights/0")])
def test_weights_have_a_floor_and_a_ceiling(client, route, weights, pointer) -> None:
    assert_problem(client.post(route, json={"model": TINY, "weights": weights}), 422, pointer)


def test_the_schema_states_the_weight_floor(client) -> None:
    schema = client.get("/openapi.json").json()["components"]["schemas"]["SolveRequest"]["properties"]
    item = schema["weights"]["items"]
    assert item["minimum"] == 0 and item["maximum"] == 1e12
    assert item["not"] == {"exclusiveMinimum": 0, "exclusiveMaximum": WEIGHT_MIN}
    assert schema["tol"]["minimum"] == TOL_MIN


def test_pareto_lookups_are_checked_before_the_solve(monkeypatch) -> None:
    """The solver process checks a query's lookups on the model before it runs the query (a bad one used to be a
    422 after the whole Pareto search)."""
    import solver

    def no_solve(*args, **kwargs):
        raise AssertionError("the Pareto search must not run")

    monkeypatch.setattr(solver.Planner, "pareto", no_solve)
    cache = PlannerCache(2, {"max_states": 200_000, "max_transitions": 50_000_000, "max_objectives": 8})
    task = Task("pareto", {"preset": "paper-4x4", "where": "/preset"},
                {"T": 2, "objectives": ["G", "I"], "tol": 1e-6, "table_limit": 0,
                 "lookups": [PAPER_X0, {**PAPER_X0, "robot": "(9,9)"}]})
    answer = run_task(cache, task, lambda f, m="": None)
    assert not answer.ok
    assert answer.error.kind == "invalid" and answer.error.where == "/lookups/1/robot", answer


def test_pareto_bad_lookup_over_http(client) -> None:
    r = client.post("/v1/pareto", json={"preset": "paper-4x4", "T": 2, "lookups": [{**PAPER_X0, "robot": "(9,9)"}]})
    assert_problem(r, 422, "/lookups/0/robot")


PRISM_HUGE = """mdp
module m
  a : [0..1000] init 0;
  b : [0..1000] init 0;
  c : [0..1000] init 0;
  [go] a < 1000 -> (a'=a+1);
  [up] b < c -> (b'=b+1) & (c'=c-1);
endmodule
rewards "r" [go] true : 1; endrewards
"""


def test_a_huge_prism_program_is_refused_by_its_declared_size(client) -> None:
    pytest.importorskip("stormpy")
    r = client.post("/v1/models", json={"model": {"kind": "prism", "program": PRISM_HUGE, "gamma": 0.9}})
    body = assert_problem(r, 422, "/model/program")
    assert "model-too-large" in body["type"] and "> limit" in body["detail"]
