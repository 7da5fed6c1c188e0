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


# ------------------------------------------------------------------------------------------- temporal tasks
TASK_SPEC = {"kind": "temporal", "formula": "!corner U caught", "monitor_cost": 0.5,
             "model": {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                       "agents": [[2, 2]], "modes": [[0], [0, 1]], "sensing_costs": [1, 2]},
             "props": {"caught": {"any_of": [{"agent1": "captured"}]}, "corner": {"any_of": [{"robot": "(0,2)"}]}}}


@cache
def task_setup(monitor: str):
    from solver.model.spec import compile_spec

    p = Planner(compile_spec({**TASK_SPEC, "monitor": monitor}))
    return p, p.task_options(3), p.task_weighted(3, (0.9, 0.1), tol=1e-9)


def _drive_task(om, policy, ctl: Controller, seed: int, episode: int = 0, send_task: bool = False):
    """One episode through the true product with ``simulate_task``'s draws (the initial state, then one
    ``transitions.sample`` a step); observes what the controller asks (``sense_now``), plus the true DFA state
    when ``send_task``.  Returns the controller's answers and the simulator's trace of the same episode."""
    from solver.queries.temporal import simulate_task

    m = om.model
    rng = np.random.default_rng(seed)
    x = rng.choice(m.n_states, size=1, p=m.mu0)
    ep = ctl.episode(episode)
    answers = []
    for _ in range(2000):
        state = m.state_values(int(x[0]))
        obs = {v: state[v] for v in ep.sense_now}
        if send_task:
            obs["task"] = state["task"]
        ans = ep.step(obs)
        if m.terminal[x[0]]:  # the true episode has ended: the controller must say so unless it cannot see it
            assert ans.terminal or not ans.decision, "a decision sees the full state"
            answers.append((state, ans))
            break
        answers.append((state, ans))
        if ans.terminal:
            break
        x = m.transitions.sample(x, np.array([m.actions.index(ans.action)]), rng)
    ref = simulate_task(m, om, policy, episodes=1, seed=seed).trace
    return answers, ref


@pytest.mark.parametrize("monitor, seed", [
    ("always", 0), ("always", 24),  # 24: the DFA accepts in the middle of an option
    ("variable", 0), ("variable", 4), ("variable", 13), ("variable", 19)])  # 13, 19: steps where it is unknown
def test_task_controller_follows_the_simulated_episode_and_reports_the_dfa_state(monitor: str, seed: int) -> None:
    """The same mechanism as an offline controller: driven with the simulator's draws it takes the simulator's
    actions; the DFA state it reports is the true state's ``task`` (the product's own transitions, not the
    controller's reading) whenever it knows it, and it knows it at every decision and, under 'always', at every
    step; the episode ends when the task does, with ``accepted`` as the simulator's."""
    p, om, res = task_setup(monitor)
    answers, ref = _drive_task(om, res.policy, Controller(om, res), seed)
    steps = [s for s in ref if s.get("action") is not None]
    running = [(st, a) for st, a in answers if not a.terminal and not p.model.terminal[p.model.state_index(st)]]
    assert [a.action for _, a in running] == [s["action"] for s in steps[:len(running)]]
    for (st, a), s in zip(running, steps):
        assert st == s["state"]
        if a.decision:
            assert (a.mode, a.t) == tuple(s["option"]) and a.task == st["task"]
    dfa = om.model.automaton.dfa
    ended = dfa.accepting | dfa.trap()
    for st, a in answers:  # the DFA state said is the true one, and a task it sees end is said to end
        if a.task is not None:
            assert a.task == st["task"]
            assert a.terminal == bool(ended[dfa.states.index(st["task"])]) or om.model.terminal[
                om.model.state_index(st)] and a.decision
        elif monitor == "always":
            raise AssertionError("under 'always' the DFA state is known at every step")
    last_state, last = answers[-1]
    if last.terminal:  # the controller saw the task end: the simulator's episode ends there, as it says
        assert ref[-1]["state"] == last_state and last.accepted == ref[-1]["accepted"]
    assert any(a.decision and not a.terminal for _, a in answers)
    if (monitor, seed) in (("variable", 13), ("variable", 19)):  # the mode watching the robot alone, mid-option
        assert any(a.task is None for _, a in running)
    if (monitor, seed) == ("always", 24):
        assert last.terminal and not last.decision and last.accepted


def test_task_controller_tracks_the_dfa_state_itself_and_checks_a_given_one() -> None:
    """Where the propositions' variables are sensed (every decision; the mode watching the robot and the agent)
    the observation needs no ``task``; a given one must agree with the automaton, naming the field."""
    p, om, res = task_setup("always")
    ctl = Controller(om, res)
    st = ctl.start(0)
    assert "task" not in ctl.expected_variables(st)  # a decision: the robot and the agent are sensed
    x0 = {"robot": "(0,0)", "agent1": "(2,2)"}
    out, nxt = ctl.step(st, x0)
    q0 = om.model.state_values(int(np.argmax(om.model.mu0)))["task"]
    assert out.task == q0 and not out.terminal and nxt.task == om.model.domains[-1].index(q0)
    wrong = next(q for q in om.model.domains[-1] if q != q0)
    with pytest.raises(InvalidModelError) as e:
        ctl.step(st, {**x0, "task": wrong})
    assert e.value.field == "/observation/task"
    assert ctl.step(st, {**x0, "task": q0})[0].to_dict() == out.to_dict()  # given and agreeing: the same answer
    assert ctl.describe()["task"]["variable"] == "task" and ctl.describe()["task"]["props"] == ["caught", "corner"]


def test_task_budget_controller_draws_one_vertex_per_episode() -> None:
    p, om, _ = task_setup("always")
    front = p.task_pareto(3)
    ks = front.points()[:, 1]
    b = p.task_budget(3, float(0.5 * (ks[0] + ks[1])))
    assert len(b.mixture) == 2
    with pytest.raises(InvalidOptionError) as e:
        Controller(om, b)
    assert e.value.field == "/randomization"
    ctl = Controller(om, b, randomization="mixture", seed=2)
    drawn = {ctl.start(episode).component for episode in range(40)}
    assert drawn == {0, 1}  # both vertices are drawn (probabilities strictly between 0 and 1)
    for episode in range(4):
        st = ctl.start(episode)
        comp = b.mixture[st.component][1].policy
        out, _ = ctl.step(st, {"robot": "(0,0)", "agent1": "(2,2)"})
        assert {"mode": out.mode, "t": out.t} == comp.at_initial()
