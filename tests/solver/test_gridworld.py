"""The capture gridworld (SPEC §6): transition probabilities and rewards checked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from solver import InvalidModelError
from solver.model.gridworld import PRESETS, CaptureSpec, build_capture, capture_state_count
from solver.model.spec import capture_spec_from_dict


@pytest.fixture(scope="module")
def paper():
    return build_capture(PRESETS["paper-4x4"])


def row(model, state: dict, action: str) -> dict[tuple[str, ...], float]:
    s = model.state_index(state)
    Pa = model.joint()[model.actions.index(action)]
    out = {}
    for j, p in zip(Pa[s].indices, Pa[s].data):
        out[tuple(model.state_values(int(j)).values())] = float(p)
    return out


def test_paper_size_and_start(paper) -> None:
    assert paper.n_states == 3150  # 14 free cells x 15 x 15
    assert paper.variables == ("robot", "agent1", "agent2")
    assert paper.actions == ("N", "E", "S", "W")
    assert paper.state_values(int(np.argmax(paper.mu0))) == {"robot": "(1,0)", "agent1": "(3,2)", "agent2": "(0,3)"}
    assert paper.terminal.sum() == 14  # robot anywhere, both captured
    assert [m.attended for m in paper.modes] == [(0, 1), (0, 2)]
    assert paper.mode_saving(0) == 5.0 and paper.full_cost == 15.0
    paper.validate()


def test_robot_lateral_slip_and_walls(paper) -> None:
    # Robot at (1,0) moving E: intended (1,1) is a wall -> stays (0.7); lateral N (0,0) and S (2,0) 0.15 each.
    # Agent 2 captured (stays), agent 1 at (3,0): N (2,0), E (3,1), S and W blocked -> stays (3,0) with 1/2.
    r = row(paper, {"robot": "(1,0)", "agent1": "(3,0)", "agent2": "captured"}, "E")
    robot = {}
    for (rb, _a1, a2), p in r.items():
        assert a2 == "captured"
        robot[rb] = robot.get(rb, 0.0) + p
    assert robot == pytest.approx({"(1,0)": 0.7, "(0,0)": 0.15, "(2,0)": 0.15})
    # Robot slips to (2,0) w.p. 0.15 and agent 1 moves N to (2,0) w.p. 1/4: captured -> terminal state.
    assert r[("(2,0)", "captured", "captured")] == pytest.approx(0.15 * 0.25)
    assert r[("(1,0)", "(3,0)", "captured")] == pytest.approx(0.7 * 0.5)
    assert sum(r.values()) == pytest.approx(1.0)


def test_expected_reward_by_hand(paper) -> None:
    # Robot (2,2) moves S: (3,2) w.p. 0.7, slips E to the penalty cell (2,3) and W to (2,1) w.p. 0.15 each.
    # Agent 1 at (3,2) moves N/E/S(blocked)/W -> (2,2), (3,3), (3,2), (3,1), 1/4 each: capture iff it
    # ends on the robot's cell: only (3,2) with 0.7 * 1/4.  r = 100 * 0.175 - 20 * 0.15 = 14.5.
    s = paper.state_index({"robot": "(2,2)", "agent1": "(3,2)", "agent2": "captured"})
    assert paper.R[0, 2, s] == pytest.approx(14.5)
    # Both agents uncaptured: each adds its own capture probability.
    s = paper.state_index({"robot": "(2,2)", "agent1": "(3,2)", "agent2": "(3,2)"})
    assert paper.R[0, 2, s] == pytest.approx(100 * 2 * 0.175 - 3.0)


def test_terminal_absorbing_zero_reward(paper) -> None:
    t = np.flatnonzero(paper.terminal)
    for Pa in paper.joint():
        assert np.allclose(Pa[t][:, t].toarray(), np.eye(t.size))
    assert (paper.R[:, :, t] == 0).all()


def test_diagonal_slip() -> None:
    m = build_capture(CaptureSpec(rows=3, cols=3, robot=(1, 1), agents=((0, 0),), slip="diagonal",
                                  p_capture=0.0))
    r = row(m, {"robot": "(1,1)", "agent1": "(0,0)"}, "N")
    robot = {}
    for (rb, _), p in r.items():
        robot[rb] = robot.get(rb, 0.0) + p
    # N from (1,1): intended (0,1); diagonal slips to (0,0) and (0,2).
    assert robot == pytest.approx({"(0,1)": 0.7, "(0,0)": 0.15, "(0,2)": 0.15})


def test_epsilon_and_partial_capture() -> None:
    # epsilon = 1 captures agents on the four neighbouring cells too; p_capture = 0.5 halves it.
    m = build_capture(CaptureSpec(rows=1, cols=3, robot=(0, 0), agents=((0, 2),), epsilon=1.0, p_capture=0.5,
                                  p_intended=1.0))
    # Robot E to (0,1) surely; agent from (0,2): E blocked -> stays (0,2) w.p. 3/4 (N, E, S blocked), W (0,1) 1/4.
    # Every outcome is within distance 1 of (0,1): capture w.p. 0.5 whatever the agent does.
    r = row(m, {"robot": "(0,0)", "agent1": "(0,2)"}, "E")
    assert r[("(0,1)", "captured")] == pytest.approx(0.5)
    assert r[("(0,1)", "(0,2)")] == pytest.approx(0.375)
    s = m.state_index({"robot": "(0,0)", "agent1": "(0,2)"})
    assert m.R[0, 1, s] == pytest.approx(50.0)


def test_three_agents_rows_sum_to_one() -> None:
    m = build_capture(CaptureSpec(rows=3, cols=3, walls=((1, 1),), agents=((2, 2), (0, 2), (2, 0))),
                      chunk_states=1000)
    assert m.n_states == 8 * 9**3 == capture_state_count(CaptureSpec(rows=3, cols=3, walls=((1, 1),),
                                                                    agents=((2, 2), (0, 2), (2, 0))))
    m.validate()
    assert max(np.diff(m.joint()[0].indptr)) <= 3 * 5**3


@pytest.mark.parametrize("spec, field", [
    ({"rows": 0}, "/rows"),
    ({"walls": [[9, 9]]}, "/walls/0"),
    ({"robot": [1, 1], "walls": [[1, 1]]}, "/robot"),
    ({"agents": [[0, 0], [5, 0]]}, "/agents/1"),
    ({"agents": []}, "/agents"),
    ({"p_intended": 1.5}, "/p_intended"),
    ({"slip": "sideways"}, "/slip"),
    ({"gamma": 1.0}, "/gamma"),
    ({"epsilon": -1}, "/epsilon"),
    ({"sensing_costs": [1.0]}, "/sensing_costs"),
    ({"modes": [[0, 7]]}, "/modes/0"),
    ({"colour": "red"}, "/colour"),
    ({"robot": "top-left"}, "/robot"),
    ({"penalty": "a lot"}, "/penalty"),
])
def test_capture_spec_errors_name_the_field(spec: dict, field: str) -> None:
    base = {"kind": "capture", "rows": 3, "cols": 3, "robot": [0, 0], "agents": [[2, 2]]}
    with pytest.raises(InvalidModelError) as e:
        capture_spec_from_dict({**base, **spec})
    assert e.value.field == field, e.value
