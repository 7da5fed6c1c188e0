"""/v1/controllers: the runtime controller over HTTP gives exactly the library simulator's trace (same seed)."""

from __future__ import annotations

from functools import cache
from typing import Any

import pytest

from service.controllers import sign, verify
from service.problems import ProblemError
from solver import Planner
from solver.model.gridworld import PRESETS, build_capture
from solver.queries.simulate import simulate
from tests.controller_driver import drive

from .support import PAPER_X0, TINY, assert_problem, stateful_step, stateless_step

BUDGET = {"maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 80.0}]}


@cache
def planner() -> Planner:  # the library, independent of the service's solver processes
    return Planner(build_capture(PRESETS["paper-4x4"]))


def _create(client, **body: Any) -> dict[str, Any]:
    r = client.post("/v1/controllers", json={"preset": "paper-4x4", **body})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize("T", [1, 4])
def test_weighted_controller_reproduces_the_simulator_trace(client, T: int) -> None:
    seed = 3
    c = _create(client, T=T, weights=[0.7, 0.3])
    assert c["kind"] == "deterministic" and c["T"] == T and c["sense_now"] == ["robot", "agent1", "agent2"]
    om = planner().option_model(T)
    res = planner().solve(T, weights=(0.7, 0.3), backend="dp")
    for k in ("G", "I", "K"):
        assert c["objectives"][k] == pytest.approx(res.objectives[k], rel=1e-9)
    ref = simulate(om, res, episodes=1, seed=seed)
    trace, terminal = drive(om, stateful_step(client, c["id"]), seed, randomized=False)
    assert tuple(trace) == ref.trace and terminal == ref.trace_terminal
    assert (T == 1) == all(s.full_sensing for s in trace)
    # the store kept the state of the stateful episode
    g = client.get(f"/v1/controllers/{c['id']}").json()
    assert g["state"]["time"] == len(trace) and g["id"] == c["id"]


def test_randomized_budget_controller_stateless_reproduces_the_simulator_trace(client) -> None:
    c = _create(client, T=4, budget=BUDGET)
    assert c["kind"] == "randomized" and c["needs_draw"]
    om = planner().option_model(4)
    lib = planner().constrained(4, "G", [("K", "<=", 80.0)])
    assert lib.policy.randomized_states.size > 0
    for k in ("G", "I", "K"):
        assert c["objectives"][k] == pytest.approx(lib.objectives[k], abs=1e-6)
    before = client.get(f"/v1/controllers/{c['id']}").json()["state"]
    for seed in (0, 5):
        ref = simulate(om, lib, episodes=1, seed=seed)
        trace, terminal = drive(om, stateless_step(client, c["id"], c["token"]), seed, randomized=True)
        assert tuple(trace) == ref.trace and terminal == ref.trace_terminal
    # stateless steps neither read nor wrote the stored state
    assert client.get(f"/v1/controllers/{c['id']}").json()["state"] == before


def test_mixture_controller_draws_a_policy_per_episode(client) -> None:
    c = _create(client, T=4, budget=BUDGET, randomization="mixture", seed=9)
    assert c["kind"] == "mixture" and len(c["mixture"]) == 2 and not c["needs_draw"]
    lib = planner().constrained(4, "G", [("K", "<=", 80.0)])
    for item, comp in zip(c["mixture"], lib.mixture):
        assert item["probability"] == pytest.approx(comp.probability, abs=1e-6)
    # a client-supplied draw picks the component; then the steps are that deterministic policy's simulation
    p0 = c["mixture"][0]["probability"]
    for j, u in ((0, p0 / 2), (1, p0 + (1 - p0) / 2)):
        r = client.post(f"/v1/controllers/{c['id']}/episodes", json={"episode": 1, "u": u, "stateless": True})
        assert r.status_code == 200, r.text
        assert r.json()["state"]["component"] == j
        om = planner().option_model(4)
        ref = simulate(om, lib.mixture[j].policy, episodes=1, seed=4)
        trace, _ = drive(om, stateless_step(client, c["id"], r.json()["token"]), 4, randomized=False)
        assert tuple(trace) == ref.trace
    # seeded draws are reproducible: the same episode number gives the same component
    a = client.post(f"/v1/controllers/{c['id']}/episodes", json={"episode": 7, "stateless": True}).json()
    b = client.post(f"/v1/controllers/{c['id']}/episodes", json={"episode": 7, "stateless": True}).json()
    assert a["state"] == b["state"] and a["state"]["component"] in (0, 1)


def test_bad_observations_name_the_field(client) -> None:
    c = _create(client, T=4, weights=[0.7, 0.3])
    url = f"/v1/controllers/{c['id']}/step"
    assert_problem(client.post(url, json={"observation": {**PAPER_X0, "robot": "(9,9)"}}), 422, "/observation/robot")
    assert_problem(client.post(url, json={"observation": {"robot": "(1,0)"}}), 422, "/observation")
    assert_problem(client.post(url, json={"observation": {**PAPER_X0, "dog": "x"}}), 422, "/observation/dog")
    assert_problem(client.post(url, json={"observation": PAPER_X0, "u": 0.5}), 422, "/u")  # nothing is drawn
    assert_problem(client.post(url, json={"observation": {**PAPER_X0, "robot": 3}}), 422, "/observation/robot")
    r = client.post(url, json={"observation": PAPER_X0})
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["decision"] and s["steps_left"] == s["t"] - 1 and s["t"] > 1
    assert s["sense_now"] == s["attended"] == s["sense_next"] and len(s["attended"]) == 2
    unattended = next(v for v in PAPER_X0 if v not in s["attended"])
    # while the option runs, a variable of another mode is not to be sensed
    assert_problem(client.post(url, json={"observation": PAPER_X0}), 422, f"/observation/{unattended}")


def test_tokens_are_checked(client) -> None:
    c = _create(client, T=2, weights=[0.5, 0.5])
    d = _create(client, T=2, weights=[0.5, 0.5])
    url = f"/v1/controllers/{c['id']}/step"
    assert_problem(client.post(url, json={"observation": PAPER_X0, "token": d["token"]}), 422, "/token")
    payload, _, mac = c["token"].partition(".")
    forged = sign(b"another key", c["id"], {**c["state"], "option": 1, "step": 0})
    assert_problem(client.post(url, json={"observation": PAPER_X0, "token": forged}), 422, "/token")
    assert_problem(client.post(url, json={"observation": PAPER_X0, "token": payload + ".AAAA"}), 422, "/token")
    assert_problem(client.post(url, json={"observation": PAPER_X0, "token": "x.y.z"}), 422, "/token")
    ok = client.post(url, json={"observation": PAPER_X0, "token": c["token"]})
    assert ok.status_code == 200, ok.text
    with pytest.raises(ProblemError) as e:
        verify(b"k", "other", sign(b"k", c["id"], c["state"]))
    assert e.value.status == 422 and e.value.errors[0].pointer == "/token"


def test_bad_definitions(client) -> None:
    assert_problem(client.post("/v1/controllers", json={"preset": "paper-4x4", "weights": [0.5, 0.5],
                                                        "budget": BUDGET}), 422, "/weights")
    r = client.post("/v1/controllers", json={"preset": "paper-4x4", "T": 4, "budget": {
        "maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 1.0}]}})
    assert_problem(r, 422, "/budget")
    assert_problem(client.post("/v1/controllers", json={"preset": "paper-4x4", "randomization": "mixture"}),
                   422, "/randomization")
    assert_problem(client.post("/v1/controllers", json={"preset": "nope"}), 422, "/preset")
    assert_problem(client.post("/v1/controllers", json={"preset": "paper-4x4", "T": 0}), 422, "/T")
    assert_problem(client.get("/v1/controllers/unknown"), 404)
    assert_problem(client.post("/v1/controllers/unknown/step", json={"observation": PAPER_X0}), 404)


def test_a_tenant_sees_only_its_own_controllers(tmp_path) -> None:
    from .support import service_client

    tokens = {"alice": "alice-token-0123456789", "bob": "bob-token-0123456789ab"}
    alice, bob = ({"Authorization": f"Bearer {tokens[t]}"} for t in ("alice", "bob"))
    with service_client(tmp_path, solver_workers=1, api_tokens=tokens) as c:
        r = c.post("/v1/controllers", json={"model": TINY, "T": 2}, headers=alice)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        assert c.get(f"/v1/controllers/{cid}", headers=alice).status_code == 200
        assert_problem(c.get(f"/v1/controllers/{cid}", headers=bob), 404)
        obs = {v: "(0,0)" for v in r.json()["sense_now"]}
        assert_problem(c.post(f"/v1/controllers/{cid}/step", json={"observation": obs}, headers=bob), 404)
        assert_problem(c.post(f"/v1/controllers/{cid}/step", json={"observation": obs}), 401)


def test_a_token_of_one_server_process_is_valid_on_another(tmp_path) -> None:
    """One key for every process (kept in the store when ATTNPLAN_CONTROLLER_TOKEN_KEY is unset): a stateless
    token made by one server process steps on another (a random key per process refused it)."""
    import os
    import signal

    import httpx

    from .support import free_port, start_uvicorn, wait_ready

    ports = [free_port(), free_port()]
    procs = [start_uvicorn(p, tmp_path) for p in ports]
    try:
        a, b = (httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=60) for p in ports)
        wait_ready(a)
        wait_ready(b)
        c = a.post("/v1/controllers", json={"model": TINY, "T": 2})
        assert c.status_code == 201, c.text
        ctl = c.json()
        obs = {v: {"robot": "(0,0)"}.get(v, "(2,2)") for v in ctl["sense_now"]}
        r = b.post(f"/v1/controllers/{ctl['id']}/step", json={"observation": obs, "token": ctl["token"]})
        assert r.status_code == 200, r.text
        e = b.post(f"/v1/controllers/{ctl['id']}/episodes", json={"stateless": True})
        assert a.post(f"/v1/controllers/{ctl['id']}/step", json={"observation": obs, "token": e.json()["token"]}
                      ).status_code == 200
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(10)


def test_tokens_expire(client, monkeypatch) -> None:
    import itsdangerous

    real = itsdangerous.TimestampSigner.get_timestamp
    c = _create(client, T=2, weights=[0.5, 0.5])
    url = f"/v1/controllers/{c['id']}/step"
    ttl = client.app.state.settings.controller_token_ttl_s
    # a token signed longer ago than the time to live
    monkeypatch.setattr(itsdangerous.TimestampSigner, "get_timestamp", lambda self: real(self) - int(ttl) - 5)
    old = client.post(f"/v1/controllers/{c['id']}/episodes", json={"stateless": True}).json()["token"]
    monkeypatch.setattr(itsdangerous.TimestampSigner, "get_timestamp", real)
    problem = assert_problem(client.post(url, json={"observation": PAPER_X0, "token": old}), 422, "/token")
    assert "expired" in problem["detail"]
    fresh = client.post(f"/v1/controllers/{c['id']}/episodes", json={"stateless": True}).json()["token"]
    assert client.post(url, json={"observation": PAPER_X0, "token": fresh}).status_code == 200


def test_a_configured_key_signs_and_another_key_does_not_verify() -> None:
    state = {"episode": 0, "time": 0, "option": -1, "step": 0, "component": -1, "done": False}
    token = sign("k" * 32, "c1", state)
    assert verify("k" * 32, "c1", token, 60) == state
    with pytest.raises(ProblemError, match="signature"):
        verify("j" * 32, "c1", token, 60)
    with pytest.raises(ProblemError, match="another controller"):
        verify("k" * 32, "c2", token, 60)


# ------------------------------------------------------------------------------------------- temporal tasks
TASK_MODEL = {"kind": "temporal", "formula": "!corner U caught", "monitor": "variable", "monitor_cost": 0.5,
              "model": {**TINY, "modes": [[0], [0, 1]], "sensing_costs": [1, 2]},
              "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(0,2)"}]}}}


@cache
def task_library():
    from solver.model.spec import compile_spec
    from solver.queries.controller import Controller

    p = Planner(compile_spec(TASK_MODEL))
    res = p.task_weighted(3, (0.9, 0.1), tol=1e-6)
    return p, Controller(p.task_options(3), res), res


@pytest.mark.parametrize("stateless", [False, True])
def test_task_controller_steps_as_the_librarys_with_the_dfa_state(client, stateless: bool) -> None:
    """A temporal task's controller over HTTP: every answer (the DFA state, the end of the task and whether it was
    satisfied included) is the library controller's on the same observations, from a simulated episode of the
    product; the observation leaves out the DFA state wherever the controller reads it itself."""
    import numpy as np

    r = client.post("/v1/controllers", json={"model": TASK_MODEL, "T": 3, "task": {"weights": [0.9, 0.1]}})
    assert r.status_code == 201, r.text
    c = r.json()
    p, ctl, res = task_library()
    assert c["task_objectives"]["P"] == pytest.approx(res.objectives["P"], abs=1e-9)
    assert c["objectives"] is None and c["task"]["states"] == list(p.model.domains[-1])
    assert c["sense_now"] == ["robot", "agent1"]  # a decision: the DFA state is read off the robot and the agent
    step = stateless_step(client, c["id"], c["token"]) if stateless else stateful_step(client, c["id"])
    m = p.model
    seen_end = 0
    for episode, seed in enumerate((13, 19, 2)):  # 13, 19: steps where the DFA state is not known
        if episode:
            r = client.post(f"/v1/controllers/{c['id']}/episodes", json={"episode": episode, "stateless": stateless})
            assert r.status_code == 200, r.text
            if stateless:
                step = stateless_step(client, c["id"], r.json()["token"])
        rng = np.random.default_rng(seed)
        x = rng.choice(m.n_states, size=1, p=m.mu0)
        ep = ctl.episode(episode)
        for _ in range(500):
            state = m.state_values(int(x[0]))
            obs = {v: state[v] for v in ep.sense_now}
            want = ep.step(obs).to_dict()
            got = step(obs, None)
            assert {k: got[k] for k in want} == {k: (list(v) if isinstance(v, tuple) else v)
                                                 for k, v in want.items()}
            if got["task"] is not None:
                assert got["task"] == state["task"]  # the true DFA state of the product
            if got["terminal"]:
                seen_end += got["accepted"] is not None
                break
            x = m.transitions.sample(x, np.array([m.actions.index(got["action"])]), rng)
    assert seen_end >= 2


def test_task_controller_definitions_and_observations_are_checked(client) -> None:
    base = {"model": TASK_MODEL, "T": 3}
    assert_problem(client.post("/v1/controllers", json={**base, "task": {}, "weights": [0.5, 0.5]}), 422, "/weights")
    assert_problem(client.post("/v1/controllers", json={**base, "task": {"budget": 1000.0}}), 422, "/randomization")
    assert_problem(client.post("/v1/controllers", json={**base, "task": {"budget": 1.0}, "randomization": "mixture"}),
                   422, "/task/budget")  # below every policy's K: no policy
    assert_problem(client.post("/v1/controllers", json={**base, "task": {"budget": -1.0}}), 422, "/task/budget")
    assert_problem(client.post("/v1/controllers", json={"preset": "paper-4x4", "task": {}}), 422, "/preset/kind")
    c = client.post("/v1/controllers", json={**base, "task": {}}).json()
    x0 = {"robot": "(0,0)", "agent1": "(2,2)"}
    r = client.post(f"/v1/controllers/{c['id']}/step", json={"observation": {**x0, "task": "q2"}})
    assert_problem(r, 422, "/observation/task")
    ok = client.post(f"/v1/controllers/{c['id']}/step", json={"observation": {**x0, "task": "q0"}})
    assert ok.status_code == 200 and ok.json()["task"] == "q0"


def test_task_budget_controller_runs_a_mixture(client) -> None:
    p, _, _ = task_library()
    ks = p.task_pareto(3).points()[:, 1]
    budget = float(0.5 * (ks[0] + ks[1]))
    r = client.post("/v1/controllers", json={"model": TASK_MODEL, "T": 3, "randomization": "mixture",
                                             "task": {"budget": budget}})
    assert r.status_code == 201, r.text
    c = r.json()
    ref = p.task_budget(3, budget)
    assert c["kind"] == "mixture" and len(c["mixture"]) == 2
    assert [m["probability"] for m in c["mixture"]] == pytest.approx([q for q, _ in ref.mixture])
    assert c["task_objectives"] == {"P": pytest.approx(ref.P), "K": pytest.approx(ref.K)}
