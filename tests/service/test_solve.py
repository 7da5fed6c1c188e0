"""POST /v1/solve: answers equal the library's; bad input is a 422 with a pointer; async and jobs."""

from __future__ import annotations

import pytest

from solver import Planner, load_model, preset_spec

from .support import (
    PAPER_X0,
    TINY,
    TINY_EXPLICIT,
    assert_problem,
    assert_same,
    service_client,
    usage_items,
    wait_job,
)


def library(spec: dict, T: int, weights: tuple[float, float]) -> tuple[Planner, object]:
    planner = Planner(load_model(spec))
    return planner, planner.solve(T=T, weights=weights)


def test_paper_preset_equals_library(client) -> None:
    r = client.post("/v1/solve", json={"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3],
                                       "lookups": [PAPER_X0, {**PAPER_X0, "agent1": "captured"}],
                                       "table_limit": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    planner, res = library(preset_spec("paper-4x4"), 4, (0.7, 0.3))
    lib = res.to_dict()
    assert body["status"] == lib["status"] == "optimal"
    for k in ("G", "I", "K", "weighted"):
        assert body["objectives"][k] == pytest.approx(lib["objectives"][k], rel=1e-7, abs=1e-8)
    assert body["m0"]["G"] == pytest.approx(lib["m0"]["G"], rel=1e-9)
    assert body["policy"]["option_at_x0"] == res.policy.at_initial() == lib["option_at_x0"]
    assert body["policy"]["lookups"][0] == {"state": PAPER_X0, "option": res.policy.lookup(PAPER_X0)}
    other = {**PAPER_X0, "agent1": "captured"}
    assert body["policy"]["lookups"][1]["option"] == res.policy.lookup(other)
    assert body["policy"]["table"] == res.policy.table(limit=3)
    assert body["policy"]["table_truncated"] is True
    assert body["backend"] == lib["backend"]
    assert body["bound"]["value_error"] <= 1e-6
    assert body["T"] == 4 and body["weights"] == [0.7, 0.3]
    # the planner was warmed at start-up, unless other tests' models have evicted it from the LRU since
    again = client.post("/v1/solve", json={"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3]}).json()
    assert again["cache_hit"] is True and again["objectives"] == body["objectives"]
    assert {"queue_s", "run_s", "total_s"} <= set(body["timings"])
    assert set(lib["timings"]) <= set(body["timings"])  # every solver stage is kept
    # the whole answer: the library's keys and values, option usage as typed items
    assert body["option_usage"] == usage_items(res.policy)
    assert_same(body, {**lib, "option_usage": usage_items(res.policy)})


@pytest.mark.parametrize("spec", [TINY, TINY_EXPLICIT], ids=["capture", "explicit"])
def test_inline_model_equals_library(client, spec) -> None:
    r = client.post("/v1/solve", json={"model": spec, "T": 3, "weights": [0.5, 0.5], "table_limit": 1000})
    assert r.status_code == 200, r.text
    body = r.json()
    _, res = library(spec, 3, (0.5, 0.5))
    for k in ("G", "I", "K", "weighted"):
        assert body["objectives"][k] == pytest.approx(res.objectives[k], rel=1e-7, abs=1e-8)
    assert body["policy"]["table"] == res.policy.table(limit=1000)
    assert body["policy"]["table_truncated"] is False
    # the second time the planner comes from the solver process's cache
    again = client.post("/v1/solve", json={"model": spec, "T": 3, "weights": [0.5, 0.5]}).json()
    assert again["objectives"] == pytest.approx(body["objectives"])


def test_model_by_id(client) -> None:
    mid = client.post("/v1/models", json={"model": TINY}).json()["id"]
    r = client.post("/v1/solve", json={"model_id": mid, "T": 2})
    assert r.status_code == 200, r.text
    assert r.json()["model_id"] == mid
    inline = client.post("/v1/solve", json={"model": TINY, "T": 2}).json()
    assert inline["model_id"] == mid
    assert inline["objectives"] == pytest.approx(r.json()["objectives"])


def test_exactly_one_source(client) -> None:
    assert_problem(client.post("/v1/solve", json={"T": 2}), 422)
    assert_problem(client.post("/v1/solve", json={"preset": "paper-4x4", "model": TINY}), 422)


def test_pydantic_errors_have_pointers(client) -> None:
    body = assert_problem(client.post("/v1/solve", json={"preset": "paper-4x4", "T": 0, "weights": [1, -1],
                                                         "colour": "red"}), 422)
    pointers = {e["pointer"] for e in body["errors"]}
    assert {"/T", "/weights/1", "/colour"} <= pointers, body
    assert any("colour" in e["detail"] for e in body["errors"])


def test_solver_model_error_is_prefixed(client) -> None:
    assert_problem(client.post("/v1/solve", json={"model": {**TINY, "gamma": 1.5}}), 422, "/model/gamma")
    bad = {**TINY_EXPLICIT, "transitions": [dict(TINY_EXPLICIT["transitions"][0], action="jump"),
                                            *TINY_EXPLICIT["transitions"][1:]]}
    body = assert_problem(client.post("/v1/solve", json={"model": bad}), 422)
    assert body["errors"][0]["pointer"].startswith("/model/transitions/0"), body
    assert_problem(client.post("/v1/solve", json={"model": {"kind": "nonsense"}}), 422, "/model/kind")
    assert_problem(client.post("/v1/solve", json={"model": {**TINY, "rows": 2, "walls": [[5, 5]]}}), 422)


def test_unknown_references(client) -> None:
    assert_problem(client.post("/v1/solve", json={"preset": "no-such-preset"}), 422, "/preset")
    assert_problem(client.post("/v1/solve", json={"model_id": "feedface"}), 422, "/model_id")


def test_bad_lookup_points_at_the_state(client) -> None:
    r = client.post("/v1/solve", json={"preset": "paper-4x4", "T": 2,
                                       "lookups": [PAPER_X0, {**PAPER_X0, "robot": "(9,9)"}]})
    assert_problem(r, 422, "/lookups/1/robot")
    r = client.post("/v1/solve", json={"preset": "paper-4x4", "T": 2, "lookups": [{"robot": "(1,0)"}]})
    assert_problem(r, 422)


def test_weights_both_zero_is_the_solvers_422(client) -> None:
    assert_problem(client.post("/v1/solve", json={"preset": "paper-4x4", "T": 1, "weights": [0, 0]}), 422,
                   "/weights")


def test_limits(client) -> None:
    assert_problem(client.post("/v1/solve", json={"model": TINY, "T": 21}), 422, "/T")


def test_async_mode_gives_a_job(client) -> None:
    r = client.post("/v1/solve?mode=async", json={"model": TINY, "T": 2, "lookups": [
        {"robot": "(0,0)", "agent1": "(2,2)"}]})
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
    job = wait_job(client, r.headers["location"])
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0
    _, res = library(TINY, 2, (0.7, 0.3))
    assert job["result"]["objectives"]["G"] == pytest.approx(res.objectives["G"], rel=1e-8)
    assert job["result"]["policy"]["lookups"][0]["option"] == res.policy.lookup({"robot": "(0,0)",
                                                                                 "agent1": "(2,2)"})
    assert_problem(client.post("/v1/solve?mode=later", json={"model": TINY}), 422, "query:mode")


def test_large_work_becomes_a_job(tmp_path) -> None:
    with service_client(tmp_path, solver_workers=1, async_threshold=100.0) as c:
        small = c.post("/v1/solve", json={"model": TINY, "T": 1})  # 72 states x 1 x 1 mode
        assert small.status_code == 200, small.text
        big = c.post("/v1/solve", json={"model": TINY, "T": 2})  # 144 > 100
        assert big.status_code == 202, big.text
        assert wait_job(c, big.headers["location"])["status"] == "succeeded"


def test_repeated_query_is_answered_from_the_response_cache(client) -> None:
    query = {"preset": "paper-4x4", "T": 3, "weights": [0.61, 0.39]}
    first = client.post("/v1/solve", json=query)
    again = client.post("/v1/solve", json=query)
    other = client.post("/v1/solve", json={**query, "weights": [0.62, 0.38]})
    assert first.status_code == again.status_code == other.status_code == 200
    a, b, c = first.json(), again.json(), other.json()
    assert b["cache_hit"] is True
    assert b["objectives"] == a["objectives"] and b["policy"] == a["policy"]
    assert c["weights"] == [0.62, 0.38] and c["objectives"] != a["objectives"]
    metrics = client.get("/metrics").text
    assert 'attnplan_planner_cache_total{result="response-hit"}' in metrics


def test_concurrent_identical_queries_share_one_solve(client) -> None:
    """Identical queries in flight together are answered by one solve (request coalescing), not queued again."""
    from concurrent.futures import ThreadPoolExecutor

    query = {"preset": "paper-4x4", "T": 2, "weights": [0.123, 0.877]}
    with ThreadPoolExecutor(8) as ex:
        answers = list(ex.map(lambda _: client.post("/v1/solve", json=query), range(8)))
    assert {r.status_code for r in answers} == {200}
    bodies = [r.json() for r in answers]
    assert all(b["objectives"] == bodies[0]["objectives"] for b in bodies)
    assert sum(b["cache_hit"] for b in bodies) >= 1
