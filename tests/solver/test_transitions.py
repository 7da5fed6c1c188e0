"""The capture world's operator — whichever ``build_capture`` keeps — equals the brute-force joint of SPEC §6.

``build_capture`` compiles the world as a DBN (``capture_dbn``) and serves it through the general operators
(``DBNTransitions`` matrix-free, or ``JointTransitions`` from the DBN's joint); the reference is
``tests.oracles.capture``, a loop over states written from SPEC §6 without the library's kernels.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from solver import Planner
from solver.attention.abstraction import attentional_mdp
from solver.common.errors import InvalidModelError
from solver.model.dbn import DBNTransitions
from solver.model.gridworld import PRESETS, CaptureSpec, build_capture, capture_transition_count
from solver.model.transitions import JointTransitions
from tests.oracles.capture import brute_capture, brute_model

SPECS = {
    "paper-4x4": PRESETS["paper-4x4"],
    # 5 free cells, 3 agents (1,080 states); a non-parent-closed mode (agents only) and one of three variables
    "3agents": CaptureSpec(rows=2, cols=3, walls=((0, 1),), robot=(0, 0), agents=((0, 2), (1, 0), (1, 2)),
                           penalty_cells=((1, 1),), slip="diagonal", modes=((0, 1), (0, 2, 3), (1, 2))),
    "eps": CaptureSpec(rows=3, cols=4, robot=(0, 0), agents=((2, 3),), epsilon=1.0, p_capture=0.6),
}
KINDS = {"auto": None, "factored": DBNTransitions, "joint": JointTransitions}


@pytest.mark.parametrize("transitions", list(KINDS))
@pytest.mark.parametrize("name", list(SPECS))
def test_operator_matches_brute_joint(name: str, transitions: str) -> None:
    cs = SPECS[name]
    ref = brute_capture(cs)
    m = build_capture(cs, transitions=transitions)
    op = m.transitions
    if KINDS[transitions] is not None:
        assert type(op) is KINDS[transitions]
    assert m.shape == ref.shape
    np.testing.assert_array_equal(m.terminal, ref.terminal)
    np.testing.assert_allclose(m.R[0], ref.R, rtol=0, atol=1e-12)
    rng = np.random.default_rng(1)
    S = m.n_states
    V = rng.normal(size=S)
    B = rng.normal(size=(S, 3))
    np.testing.assert_allclose(op.apply_actions(V), np.stack([P @ V for P in ref.P]), atol=1e-12)
    np.testing.assert_allclose(op.apply_actions(B), np.stack([P @ B for P in ref.P]), atol=1e-12)
    act = rng.integers(0, m.n_actions, size=S)
    Ppi = sp.vstack([ref.P[a][s] for s, a in enumerate(act)]).tocsr()  # row s of P_{pi(s)}
    ch = op.chain(act)
    np.testing.assert_allclose(ch @ V, Ppi @ V, atol=1e-12)
    np.testing.assert_allclose(ch @ B, Ppi @ B, atol=1e-12)
    np.testing.assert_allclose(ch.T @ V, Ppi.T @ V, atol=1e-12)
    np.testing.assert_allclose(ch.T @ B, Ppi.T @ B, atol=1e-12)
    # the joint matrices (built from the DBN when asked) and their count, also counted from the kernels alone
    for Pa, Pb in zip(op.joint(), ref.P, strict=True):
        assert abs(Pa - Pb).max() <= 1e-12
    assert op.nnz == sum(P.nnz for P in ref.P) == capture_transition_count(cs)


@pytest.mark.parametrize("name", list(SPECS))
def test_attentional_mdps_match_aggregated_brute_joint(name: str) -> None:
    """``P_k = Agg_k P Proj_k`` with uniform disaggregation (SPEC §3), the aggregation written here from the joint."""
    cs = SPECS[name]
    ref = brute_capture(cs)
    m = build_capture(cs, transitions="factored")
    digits = np.unravel_index(np.arange(m.n_states), ref.shape)
    closed = []
    for k, mode in enumerate(m.modes):
        ysh = tuple(ref.shape[i] for i in mode.attended)
        y = np.ravel_multi_index([digits[i] for i in mode.attended], ysh)
        ny = int(np.prod(ysh))
        block = np.bincount(y, minlength=ny)
        agg = sp.csr_matrix((1.0 / block[y], (y, np.arange(m.n_states))), shape=(ny, m.n_states))
        proj = sp.csr_matrix((np.ones(m.n_states), (np.arange(m.n_states), y)), shape=(m.n_states, ny))
        mk = attentional_mdp(m, k)
        for Pa, Pb in zip(mk.P, ref.P, strict=True):
            assert abs(Pa - agg @ Pb @ proj).max() <= 1e-12
        np.testing.assert_allclose(mk.r, np.stack([agg @ Ra for Ra in ref.R]), rtol=0, atol=1e-12)
        closed.append(m.transitions.parent_closed(mode.attended))
    # both constructions are exercised: {robot, agents...} is parent-closed (robot' is attended), agents alone not
    assert closed == ([True, True, False] if name == "3agents" else [True] * len(m.modes))


@pytest.mark.parametrize("transitions", ["auto", "factored", "joint"])
def test_planner_answers_match_the_brute_joint(transitions: str) -> None:
    cs = SPECS["3agents"]
    pb = Planner(brute_model(cs))
    pm = Planner(build_capture(cs, transitions=transitions))
    np.testing.assert_allclose(pm.m0().V, pb.m0().V, rtol=1e-9, atol=1e-9)
    for T in (1, 3):
        a, b = pm.solve(T), pb.solve(T)
        assert a.status.ok and b.status.ok
        assert a.policy.choice.tolist() == b.policy.choice.tolist()
        for key in ("G", "I", "K", "weighted"):
            assert a.objectives[key] == pytest.approx(b.objectives[key], rel=1e-9, abs=1e-9)


def test_unknown_transitions_value_names_the_field() -> None:
    with pytest.raises(InvalidModelError) as e:
        build_capture(SPECS["eps"], transitions="product")
    assert e.value.field == "/transitions"
