"""/v1/controllers with ``online``: a robot creates an online controller and steps it exactly as an offline one.

The reference is the library's ``simulate(fm, planner)`` of the same planner (same parameters, seed and draws):
the service's steps, stateful or stateless, must reproduce its trace; the definition is stored, so a new server
on the same store answers the next step as the first would have.
"""

from __future__ import annotations

from typing import Any

import pytest

from solver.model.presets import preset_spec
from solver.model.spec import factored_model
from solver.queries.online import OnlinePlanner
from solver.queries.simulate import simulate
from tests.controller_driver import drive_factored

from .support import PAPER_X0, assert_problem, service_client, stateful_step, stateless_step

ONLINE = {"simulations": 256, "batch": 16}
SEED, WORLD, H = 4, 11, 12


def _reference(T: int = 3, weights: tuple[float, float] = (0.6, 0.4), **online: Any):
    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=T, weights=weights, seed=SEED, **{**ONLINE, **online})
    return fm, simulate(fm, pl, weights=weights, episodes=1, seed=WORLD, horizon=H)


def _create(client, **body: Any) -> dict[str, Any]:
    r = client.post("/v1/controllers", json={"preset": "paper-4x4", "T": 3, "weights": [0.6, 0.4], "seed": SEED,
                                             "online": ONLINE, **body})
    assert r.status_code == 201, r.text
    return r.json()


def test_an_online_controller_reproduces_the_library_trace(client) -> None:
    fm, ref = _reference()
    c = _create(client)
    assert c["kind"] == "online" and c["objectives"] is None and c["T"] == 3
    assert c["online"]["simulations"] == 256 and c["online"]["weights"] == pytest.approx([0.6, 0.4])
    assert c["sense_now"] == list(fm.variables) and not c["needs_draw"]
    trace, terminal = drive_factored(fm, stateful_step(client, c["id"]), WORLD, H)
    assert len(trace) >= 5 and tuple(trace) == ref.trace and terminal == ref.trace_terminal
    assert any(not s.full_sensing for s in trace)  # options longer than one step ran: attention was used
    assert client.get(f"/v1/controllers/{c['id']}").json()["state"]["time"] == len(trace)
    # stateless: the same episode again on tokens, the stored state untouched
    e = client.post(f"/v1/controllers/{c['id']}/episodes", json={"episode": 0, "stateless": True}).json()
    trace2, _ = drive_factored(fm, stateless_step(client, c["id"], e["token"]), WORLD, H)
    assert tuple(trace2) == ref.trace
    assert client.get(f"/v1/controllers/{c['id']}").json()["state"]["time"] == len(trace)


def test_the_full_observation_baseline_over_http(client) -> None:
    fm, ref = _reference(full_observation=True)
    c = _create(client, online={**ONLINE, "full_observation": True})
    assert c["modes"] == [{"name": "full-observation", "attended": list(fm.variables)}]
    trace, _ = drive_factored(fm, stateful_step(client, c["id"]), WORLD, H)
    assert tuple(trace) == ref.trace and all(s.full_sensing and s.t == 1 for s in trace)


def test_bad_online_definitions_name_the_field(client) -> None:
    budget = {"maximize": "G", "bounds": [{"objective": "K", "op": "<=", "value": 80.0}]}
    base = {"preset": "paper-4x4", "T": 2}
    for body, pointer in [
        ({"online": {}, "budget": budget}, "/online"),
        ({"online": {}, "randomization": "mixture"}, "/randomization"),
        ({"online": {"simulations": 0}}, "/online/simulations"),
        ({"online": {"time_limit": -1.0}}, "/online/time_limit"),
        ({"online": {"levels": 99}}, "/online/levels"),
        ({"online": {"frobnicate": 1}}, "/online/frobnicate"),
        ({"online": {"full_observation": "yes"}}, "/online/full_observation"),
        ({"online": None}, "/online"),
    ]:
        assert_problem(client.post("/v1/controllers", json={**base, **body}), 422, pointer)
    explicit = {"kind": "explicit", "gamma": 0.9, "variables": [{"name": "x", "values": ["0"]}], "actions": ["a"],
                "transitions": [], "objectives": {"r": []}, "sensing_costs": [1]}
    assert_problem(client.post("/v1/controllers", json={"model": explicit, "T": 1, "online": {}}), 422,
                   "/model/kind")
    c = _create(client)
    r = client.post(f"/v1/controllers/{c['id']}/step", json={"observation": {**PAPER_X0, "robot": "nowhere"}})
    assert_problem(r, 422, "/observation/robot")


def test_an_online_controller_is_durable(tmp_path) -> None:
    """The definition is stored: a new server on the same store (its solver processes rebuild the planner from
    it) answers the rest of a stateful episode as the library does."""
    fm, ref = _reference()
    steps: list[dict[str, Any]] = []

    class Stop(Exception):
        pass

    with service_client(tmp_path, solver_workers=1) as client:
        c = _create(client)
        step = stateful_step(client, c["id"])

        def first_half(obs: dict[str, str], u: float | None) -> dict[str, Any]:
            if len(steps) == 4:
                raise Stop
            steps.append(step(obs, u))
            return steps[-1]

        with pytest.raises(Stop):
            drive_factored(fm, first_half, WORLD, H)
    with service_client(tmp_path, solver_workers=1) as client:
        assert client.get(f"/v1/controllers/{c['id']}").json()["state"]["time"] == 4
        step = stateful_step(client, c["id"])
        recorded = iter(steps)  # the driver replays the first four answers, the new server answers the rest
        trace, terminal = drive_factored(fm, lambda obs, u: next(recorded, None) or step(obs, u), WORLD, H)
    assert len(trace) > 4 and tuple(trace) == ref.trace and terminal == ref.trace_terminal


def test_an_online_controller_of_a_model_beyond_enumeration(tmp_path) -> None:
    """SysAdmin 10 (2^50 states): the offline controller refuses the model at /model, the online one is created
    and stepped (the model kept factored in the solver process)."""
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    spec = {"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "10", "gamma": 0.9}
    fm = factored_model(spec)
    with service_client(tmp_path, solver_workers=1) as client:
        assert client.post("/v1/controllers", json={"model": spec, "T": 2}).status_code == 422
        r = client.post("/v1/controllers", json={"model": spec, "T": 2, "online": {"simulations": 128,
                                                                                   "depth": 4}})
        assert r.status_code == 201, r.text
        c = r.json()
        assert len(c["sense_now"]) == 50 and c["kind"] == "online"
        trace, _ = drive_factored(fm, stateful_step(client, c["id"]), 0, 3)
    assert len(trace) == 3 and all(s.action in fm.actions for s in trace)


def test_online_episodes_over_http_are_the_library_simulation(client) -> None:
    """``POST /v1/simulate`` with ``online``: the episodes of the same planner (its seed the request's) as the
    library's ``simulate(fm, planner)``, estimates and trace; its bad fields are 422s naming them."""
    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=2, weights=(0.6, 0.4), seed=7, **ONLINE)
    ref = simulate(fm, pl, weights=(0.6, 0.4), episodes=3, seed=7).to_dict()
    r = client.post("/v1/simulate", json={"preset": "paper-4x4", "T": 2, "weights": [0.6, 0.4], "episodes": 3,
                                          "seed": 7, "online": ONLINE})
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["policy_kind"] == "online" and got["estimates"] == ref["estimates"] and got["trace"] == ref["trace"]
    assert got["info"]["decisions"] == ref["info"]["decisions"] > 3
    for online, pointer in [({"simulations": 0}, "/online/simulations"), ({"x": 1}, "/online/x")]:
        assert_problem(client.post("/v1/simulate", json={"preset": "paper-4x4", "online": online}), 422, pointer)


def test_many_online_episodes_become_a_job(client) -> None:
    """The work estimate of online episodes counts their particle-steps (no state is enumerated): 200 episodes of
    4096 simulations a decision go to a job (202 + Location), which then succeeds with the library's answer."""
    from .support import wait_job

    body = {"preset": "paper-4x4", "T": 2, "weights": [0.6, 0.4], "episodes": 200, "seed": 1,
            "online": {"simulations": 4096, "depth": 3}}
    r = client.post("/v1/simulate", json=body)
    assert r.status_code == 202, r.text
    job = wait_job(client, r.headers["Location"], timeout=300)
    assert job["status"] == "succeeded", job
    assert job["result"]["policy_kind"] == "online" and job["result"]["episodes"] == 200


def test_online_simulations_are_batch_items_over_http(client) -> None:
    """``POST /v1/batch`` with a ``simulate`` item carrying ``online``: the job's item is what ``/v1/simulate``
    answers for the same body (the online planner on the model kept factored), beside an offline item."""
    from .support import wait_job

    online = {"preset": "paper-4x4", "T": 2, "weights": [0.6, 0.4], "episodes": 2, "seed": 4,
              "online": {"simulations": 128}}
    items = [{"query": "simulate", **online}, {"query": "simulate", "preset": "paper-4x4", "T": 2, "episodes": 20}]
    r = client.post("/v1/batch", json={"items": items})
    assert r.status_code == 202, r.text
    job = wait_job(client, r.headers["location"], timeout=180)
    assert job["status"] == "succeeded", job
    first, second = job["result"]["items"]
    assert first["status"] == second["status"] == "succeeded", job["result"]
    sync = client.post("/v1/simulate", json=online).json()
    assert first["result"]["policy_kind"] == "online" and second["result"]["policy_kind"] == "deterministic"
    for key in ("estimates", "trace", "episodes", "seed", "horizon"):
        assert first["result"][key] == sync[key], key
