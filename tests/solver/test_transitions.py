"""Product-structure operators equal the joint CSR matrices they replace (forward, transpose, blocks)."""

from __future__ import annotations

import numpy as np
import pytest

from solver import Planner
from solver.abstraction import attentional_mdp
from solver.gridworld import PRESETS, CaptureFactors, CaptureSpec, build_capture

SPECS = {
    "paper-4x4": PRESETS["paper-4x4"],
    "3agents": CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2), (2, 0)),
                           penalty_cells=((1, 2),), slip="diagonal"),
    "eps": CaptureSpec(rows=3, cols=4, robot=(0, 0), agents=((2, 3),), epsilon=1.0, p_capture=0.6),
}


@pytest.mark.parametrize("name", list(SPECS))
def test_factored_operators_match_joint(name: str) -> None:
    joint = build_capture(SPECS[name], transitions="joint")
    f = build_capture(SPECS[name], transitions="factored").transitions
    rng = np.random.default_rng(1)
    S = joint.n_states
    V = rng.normal(size=S)
    B = rng.normal(size=(S, 3))
    np.testing.assert_allclose(f.apply_actions(V), np.stack([P @ V for P in joint.joint()]), atol=1e-12)
    act = rng.integers(0, joint.n_actions, size=S)
    csr = joint.transitions.chain(act)
    op = f.chain(act)
    np.testing.assert_allclose(op @ V, csr @ V, atol=1e-12)
    np.testing.assert_allclose(op @ B, csr @ B, atol=1e-12)
    np.testing.assert_allclose(op.T @ V, csr.T @ V, atol=1e-12)
    np.testing.assert_allclose(op.T @ B, csr.T @ B, atol=1e-12)


@pytest.mark.parametrize("name", ["paper-4x4", "3agents"])
def test_abstract_mdp_from_kernels_matches_sparse_product(name: str) -> None:
    joint = build_capture(SPECS[name], transitions="joint")
    fact = build_capture(SPECS[name], transitions="factored")
    assert isinstance(fact.transitions, CaptureFactors)
    for k in range(len(joint.modes)):
        a, b = attentional_mdp(joint, k), attentional_mdp(fact, k)
        for Pa, Pb in zip(a.P, b.P):
            assert abs(Pa - Pb).max() < 1e-14
        np.testing.assert_allclose(a.r, b.r, atol=1e-12)


def test_planner_same_answers_joint_and_factored() -> None:
    spec = SPECS["3agents"]
    joint = build_capture(spec, transitions="joint")
    assert type(joint.transitions).__name__ == "JointTransitions"
    pj = Planner(joint)
    pf = Planner(build_capture(spec, transitions="factored"))
    np.testing.assert_allclose(pj.m0().V, pf.m0().V, rtol=1e-9, atol=1e-9)
    for T in (1, 3):
        a, b = pj.solve(T), pf.solve(T)
        assert a.policy.choice.tolist() == b.policy.choice.tolist()
        for key in ("G", "I", "K", "weighted"):
            assert a.objectives[key] == pytest.approx(b.objectives[key], rel=1e-9, abs=1e-9)
