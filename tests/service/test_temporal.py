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


# ------------------------------------------------------------------------------------------- the task routes
# A 3x3 capture world with one agent, two modes (the robot alone; the robot and the agent), a task monitor read
# at 0.5 a step: 72 x 3 product states, small enough that every route answers in about a second.
TASK_MODEL: dict = {"kind": "temporal", "formula": "!corner U caught", "monitor": "always", "monitor_cost": 0.5,
                    "model": {**TINY, "modes": [[0], [0, 1]], "sensing_costs": [1, 2]},
                    "props": {"caught": {"any_of": [{"agent1": "captured"}]},
                              "corner": {"any_of": [{"robot": "(0,2)"}]}}}
X0 = {"robot": "(0,0)", "agent1": "(2,2)", "task": "q0"}


@pytest.fixture(scope="module")
def library():
    """The library's planner on the same spec: the service must answer its numbers."""
    from solver.model.spec import compile_spec
    from solver.planner import Planner

    return Planner(compile_spec(TASK_MODEL))


def _post(client, route: str, **query):
    r = client.post(f"/v1/{route}", json={"model": TASK_MODEL, **query})
    assert r.status_code == 200, r.text
    return r.json()


def test_m0_answers_the_librarys_optimum(client, library) -> None:
    for objective in ("probability", "time"):
        got = _post(client, "task-m0", objective=objective, tol=1e-9)
        ref = library.task_m0(objective, tol=1e-9)
        assert got["status"] == "optimal" and got["where"] == "M_0" and got["objective"] == objective
        for k, v in ref.objectives.items():
            assert got["objectives"][k] == pytest.approx(v, abs=1e-12)
            assert got["brackets"][k] == pytest.approx(list(ref.brackets[k]), abs=1e-12)
        assert got["value"] <= got["upper"] and got["value_error"] <= 1e-9 * max(1.0, abs(got["value"]))
        assert got["decision_at_x0"] == ref.policy.at_initial()
    # By hand: P(satisfy) of M_0 is 1 here.  A robot that keeps to the left column (pushing W into the wall, N
    # back from (1,0)) never enters (0,2), and the agent's random walk on the 8 free cells meets it with positive
    # probability from every state, so it is caught with probability 1 before the corner is ever entered.
    assert _post(client, "task-m0")["objectives"]["P"] == pytest.approx(1.0, abs=1e-6)


def test_weighted_answers_objectives_and_the_policy_on_the_users_values(client, library) -> None:
    got = _post(client, "task-weighted", T=2, weights=[0.9, 0.1], tol=1e-9, lookups=[X0], table_limit=3)
    ref = library.task_weighted(2, (0.9, 0.1), tol=1e-9)
    assert got["status"] == "optimal" and got["where"] == "M_T" and got["T"] == 2
    assert got["weights"] == {"P": pytest.approx(0.9), "K": pytest.approx(-0.1)}
    assert got["objectives"]["P"] == pytest.approx(ref.objectives["P"], abs=1e-12)
    assert got["objectives"]["K"] == pytest.approx(ref.objectives["K"], abs=1e-12)
    assert got["value"] == pytest.approx(ref.value, abs=1e-12)
    assert got["option_at_x0"] == ref.policy.at_initial() == got["policy"]["option_at_x0"]
    assert got["policy"]["lookups"] == [{"state": X0, "option": ref.policy.lookup(X0)}]
    assert len(got["policy"]["table"]) == 3 and got["policy"]["table_truncated"] is True
    # the weighted value is w_P P - w_K K of the policy's own certified brackets (lower P, upper K)
    assert got["value"] == pytest.approx(0.9 * got["brackets"]["P"][0] - 0.1 * got["brackets"]["K"][1], abs=1e-9)


def test_pareto_and_budget_are_the_librarys_front(client, library) -> None:
    got = _post(client, "task-pareto", T=2, lookups=[X0])
    ref = library.task_pareto(2)
    assert got["status"] == "optimal" and got["n_vertices"] == len(ref.vertices) == len(got["vertices"]) >= 2
    assert [x for v in got["vertices"] for x in (v["P"], v["K"])] == pytest.approx(ref.points().ravel().tolist(),
                                                                                  abs=1e-12)
    ks = [v["K"] for v in got["vertices"]]
    assert ks == sorted(ks) and got["error"] <= 1e-6 * max(1.0, max(ks))
    assert all(v["policy"]["lookups"][0]["state"] == X0 for v in got["vertices"])
    # every outer half-space holds for every vertex: w_P P - w_K K <= bound
    for h in got["outer"]:
        for v in got["vertices"]:
            assert h["w_P"] * v["P"] - h["w_K"] * v["K"] <= h["bound"] + 1e-9
    # a budget between two vertices: the mixture of that face, P by linear interpolation along it
    (p1, k1), (p2, k2) = (got["vertices"][0]["P"], ks[0]), (got["vertices"][1]["P"], ks[1])
    budget = 0.5 * (k1 + k2)
    b = _post(client, "task-budget", T=2, budget=budget)
    assert b["status"] == "optimal" and b["K"] == pytest.approx(budget)
    assert b["P"] == pytest.approx(p1 + (budget - k1) / (k2 - k1) * (p2 - p1), abs=1e-9)
    assert sum(m["probability"] for m in b["mixture"]) == pytest.approx(1.0) and len(b["mixture"]) == 2
    # below the cheapest policy's K: infeasible, no value
    low = _post(client, "task-budget", T=2, budget=0.5 * k1)
    assert low["status"] == "infeasible" and low["P"] is None and low["mixture"] == []


def test_sustain_and_simulate(client, library) -> None:
    got = _post(client, "task-sustain", T_max=3, weights=[0.9, 0.1])
    ref = library.task_sustain((0.9, 0.1), T_max=3)
    assert got["T"] == ref.T and got["converged"] == ref.converged and len(got["curve"]) == len(ref.curve)
    assert [c["value"] for c in got["curve"]] == pytest.approx([r.value for r in ref.curve], abs=1e-12)
    values = [c["value"] for c in got["curve"]]
    assert all(b >= a - 1e-9 for a, b in zip(values, values[1:]))  # an M_T policy is an M_{T+1} policy
    sim = _post(client, "task-simulate", T=2, weights=[0.9, 0.1], episodes=2000, seed=5)
    assert sim["kind"] == "estimate" and sim["episodes"] == 2000 and sim["unfinished"] == 0
    for k in ("P", "K"):  # the certified values lie inside the 95% intervals (seeded: a fixed draw)
        lo, hi = sim["estimates"][k]["ci95"]
        assert lo <= sim["computed"][k] <= hi, (k, sim["estimates"][k], sim["computed"][k])
    trace = sim["trace"]
    assert trace[0]["state"] == X0 and trace[0]["option"] is not None and trace[0]["task"] == "q0"
    assert all(s["task"] == s["state"]["task"] for s in trace)
    assert "accepted" in trace[-1] and trace[-1]["action"] is None


def test_the_simulation_horizon_is_the_requests(client, library) -> None:
    """``horizon`` reaches the library: the service's estimates are the library's at the same horizon (a short
    one leaves episodes unfinished, every step of the trace within it)."""
    sim = _post(client, "task-simulate", T=2, episodes=300, seed=4, horizon=3)
    _, ref = library.simulate_task(2, (0.9, 0.1), episodes=300, seed=4, horizon=3)
    assert sim["horizon"] == 3 and sim["unfinished"] == ref.unfinished > 0
    assert [sim["estimates"][k]["mean"] for k in ("P", "K", "steps")] == [ref.P[0], ref.K[0], ref.steps[0]]
    assert sim["estimates"]["steps"]["mean"] <= 3 and all(s["step"] <= 3 for s in sim["trace"])


def test_a_task_query_as_a_job_is_typed_and_equal(client) -> None:
    from .support import wait_job

    r = client.post("/v1/task-weighted?mode=async", json={"model": TASK_MODEL, "T": 1})
    assert r.status_code == 202, r.text
    job = wait_job(client, r.headers["location"], timeout=120)
    assert job["status"] == "succeeded" and job["kind"] == "task_weighted"
    now = _post(client, "task-weighted", T=1)
    assert job["result"]["objectives"] == now["objectives"] and job["result"]["policy"] == now["policy"]


@pytest.mark.parametrize("route, change, pointer, says", [
    ("task-weighted", {"formula": "G !corner & F caught"}, "/model/formula", "G (always)"),
    ("task-m0", {"formula": "!(F caught)"}, "/model/formula", "F (eventually) under a negation"),
    ("task-pareto", {"formula": "!corner U gone"}, "/model/formula", "unknown proposition 'gone'"),
    ("task-m0", {"formula": None, "dfa": {"states": ["a", "b"], "initial": "a", "accepting": ["b"],
                                          "transitions": [{"from": "a", "to": "b", "guard": "caught"}]}},
     "/model/dfa/transitions", "no transition from state 'a'"),
    ("task-m0", {"props": {"caught": {"any_of": [{"agent9": "captured"}]}}}, None, "agent9"),
])
def test_a_bad_task_is_a_422_naming_the_field(client, route: str, change: dict, pointer: str | None,
                                              says: str) -> None:
    model = {k: v for k, v in {**TASK_MODEL, **change}.items() if v is not None}
    r = client.post(f"/v1/{route}", json={"model": model})
    body = assert_problem(r, 422, pointer)
    assert says in r.text, body
    assert all(e["pointer"].startswith("/model") for e in body["errors"])


@pytest.mark.parametrize("route, query, pointer", [
    ("task-budget", {}, "/budget"), ("task-budget", {"budget": -1.0}, "/budget"),
    ("task-weighted", {"weights": [0, 0]}, "/weights"), ("task-m0", {"objective": "fastest"}, "/objective"),
    ("task-pareto", {"T": 0}, "/T"), ("task-sustain", {"increment": 0}, "/increment"),
    ("task-simulate", {"episodes": 0}, "/episodes"), ("task-simulate", {"horizon": 0}, "/horizon"),
    ("task-simulate", {"horizon": 1_000_001}, "/horizon"), ("task-simulate", {"horizon": 2.5}, "/horizon"),
])
def test_bad_task_queries_are_422s(client, route: str, query: dict, pointer: str) -> None:
    assert_problem(client.post(f"/v1/{route}", json={"model": TASK_MODEL, **query}), 422, pointer)


def test_a_model_without_a_task_is_a_422_at_its_kind(client) -> None:
    assert_problem(client.post("/v1/task-m0", json={"preset": "paper-4x4"}), 422, "/preset/kind")
    assert_problem(client.post("/v1/task-weighted", json={"model": TINY}), 422, "/model/kind")
