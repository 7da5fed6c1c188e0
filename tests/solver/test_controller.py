"""The runtime controller (solver.queries.controller) reproduces the simulator's trace exactly and checks
observations."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from solver import InvalidModelError, InvalidOptionError, Planner, Status
from solver.model.gridworld import PRESETS, build_capture
from solver.queries.controller import Controller, ControllerState
from solver.queries.simulate import simulate
from tests.controller_driver import drive


@cache
def planner() -> Planner:
    return Planner(build_capture(PRESETS["paper-4x4"]))


@cache
def budget():  # a budget answer whose stationary policy randomizes in some states
    c = planner().constrained(4, "G", [("K", "<=", 80.0)])
    assert c.status is Status.OPTIMAL and c.policy.randomized_states.size > 0 and len(c.mixture) == 2
    return c


def _episode_fn(ctl: Controller, episode: int = 0):
    ep = ctl.episode(episode)
    return lambda obs, u: ep.step(obs, u).to_dict()


@pytest.mark.parametrize("T", [1, 4])
@pytest.mark.parametrize("seed", [0, 3, 11])
def test_weighted_policy_reproduces_the_simulator_trace(T: int, seed: int) -> None:
    p = planner()
    om = p.option_model(T)
    res = p.solve(T, weights=(0.7, 0.3), backend="dp")
    ref = simulate(om, res, episodes=1, seed=seed)
    trace, terminal = drive(om, _episode_fn(Controller(om, res)), seed, randomized=False)
    assert len(trace) > 1 and tuple(trace) == ref.trace and terminal == ref.trace_terminal
    if T == 4:  # options longer than one step were run, on the attended variables only
        assert any(s.step > 1 for s in trace)
    else:
        assert all(s.full_sensing for s in trace)


@pytest.mark.parametrize("seed", [0, 1, 5, 9])
def test_randomized_budget_policy_reproduces_the_simulator_trace(seed: int) -> None:
    om = planner().option_model(4)
    c = budget()
    ref = simulate(om, c, episodes=1, seed=seed)
    trace, terminal = drive(om, _episode_fn(Controller(om, c)), seed, randomized=True)
    assert tuple(trace) == ref.trace and terminal == ref.trace_terminal


def test_some_trace_passes_through_a_randomized_state() -> None:
    """The comparison above is not vacuous: some seed's episode decides in a state where the policy randomizes."""
    om = planner().option_model(4)
    c = budget()
    rand = set(int(s) for s in c.policy.randomized_states)
    chosen: dict[int, set[tuple[str, int]]] = {}
    for seed in range(12):
        for s in simulate(om, c, episodes=1, seed=seed).trace:
            x = om.model.state_index(s.state)
            if s.full_sensing and x in rand:
                chosen.setdefault(x, set()).add((s.mode, s.t))
    assert chosen and any(len(v) > 1 for v in chosen.values())  # the draw decided between options


def test_mixture_draws_one_deterministic_policy_per_episode() -> None:
    om = planner().option_model(4)
    c = budget()
    ctl = Controller(om, c, randomization="mixture", seed=4)
    probs = [m.probability for m in c.mixture]
    # the draw u picks component j with cumulative probability: u below p_0 -> 0, above -> 1
    assert ctl.start(0, u=probs[0] * 0.5).component == 0
    assert ctl.start(0, u=probs[0] + (1 - probs[0]) * 0.5).component == 1
    # seeded and reproducible; over many episodes both components are drawn about as often as their weight
    comps = [ctl.start(e).component for e in range(4000)]
    assert comps == [ctl.start(e).component for e in range(4000)]
    share = np.mean(np.array(comps) == int(np.argmin(probs)))
    assert abs(share - min(probs)) < 4 * np.sqrt(min(probs) * (1 - min(probs)) / 4000) + 1e-3
    # following the drawn component is exactly the simulator's run of that deterministic policy
    for j in (0, 1):
        ep = ctl.episode(0, u=0.0 if j == 0 else 1 - 1e-12)
        assert ep.state.component == j
        ref = simulate(om, c.mixture[j].policy, episodes=1, seed=2)
        trace, _ = drive(om, lambda obs, u, ep=ep: ep.step(obs, u).to_dict(), 2, randomized=False)
        assert tuple(trace) == ref.trace


def test_answer_fields_and_sensing() -> None:
    p = planner()
    om = p.option_model(4)
    res = p.solve(4, weights=(0.7, 0.3), backend="dp")
    ctl = Controller(om, res)
    m = om.model
    x0 = m.state_values(int(np.argmax(m.mu0)))
    st = ctl.start()
    assert ctl.expected_variables(st) == m.variables
    out, st = ctl.step(st, x0)
    opt = res.policy.lookup(x0)
    assert out.decision and (out.mode, out.t) == (opt["mode"], opt["t"]) and out.step == 1
    assert out.steps_left == opt["t"] - 1 and out.component is None and out.draw is None
    mode = next(md for md in m.modes if md.name == out.mode)
    attended = tuple(m.variables[i] for i in mode.attended)
    assert out.attended == attended and out.sense_next == attended and ctl.expected_variables(st) == attended
    # a variable that should not be sensed now, a missing one, an unknown value, an unknown variable: named
    unattended = next(v for v in m.variables if v not in attended)
    with pytest.raises(InvalidModelError) as e:
        ctl.step(st, x0)
    assert e.value.field == f"/observation/{unattended}" and "not sensed now" in e.value.reason
    with pytest.raises(InvalidModelError) as e:
        ctl.step(st, {attended[0]: x0[attended[0]]})
    assert e.value.field == "/observation" and attended[1] in e.value.reason
    with pytest.raises(InvalidModelError) as e:
        ctl.step(st, {attended[0]: "(9,9)", attended[1]: x0[attended[1]]})
    assert e.value.field == f"/observation/{attended[0]}"
    with pytest.raises(InvalidModelError) as e:
        ctl.step(st, {"robot2": "x", **{v: x0[v] for v in attended}})
    assert e.value.field == "/observation/robot2"
    with pytest.raises(InvalidOptionError) as e:  # a deterministic policy takes no draw
        ctl.step(st, {v: x0[v] for v in attended}, u=0.5)
    assert e.value.field == "/u"


def test_terminal_observation_ends_the_episode() -> None:
    p = planner()
    om = p.option_model(1)
    ctl = Controller(om, p.solve(1, backend="dp"))
    m = om.model
    term = m.state_values(int(np.flatnonzero(m.terminal)[0]))
    out, st = ctl.step(ctl.start(), term)
    assert out.terminal and out.action is None and out.sense_next == () and st.done
    with pytest.raises(InvalidOptionError) as e:
        ctl.step(st, term)
    assert e.value.field == "/state"


def test_state_round_trips_and_rejects_bad_fields() -> None:
    st = ControllerState(episode=2, time=5, option=3, step=1, component=-1)
    assert ControllerState.from_dict(st.to_dict()) == st
    with pytest.raises(InvalidOptionError) as e:
        ControllerState.from_dict({"option": "a"})
    assert e.value.field == "/state/option"
    with pytest.raises(InvalidOptionError) as e:
        ControllerState.from_dict({"speed": 1})
    assert e.value.field == "/state/speed"


def test_options_are_checked() -> None:
    p = planner()
    om = p.option_model(2)
    res = p.solve(2, backend="dp")
    with pytest.raises(InvalidOptionError) as e:
        Controller(om, res, randomization="mixture")
    assert e.value.field == "/randomization"
    with pytest.raises(InvalidOptionError) as e:
        Controller(om, res, randomization="coin")
    assert e.value.field == "/randomization"
    with pytest.raises(InvalidOptionError) as e:  # a T = 2 policy on M_3
        Controller(p.option_model(3), res)
    assert e.value.field == "/policy"
