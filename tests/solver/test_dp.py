"""The DP backend (solver/backends/dp.py) against brute force.

Flat MDPs small enough to list every deterministic policy: each policy's value by a dense linear solve, the optimum
as their element-wise maximum (a deterministic optimal policy exists and attains it in every state at once).  The
backend's value iteration hand-over, inexact policy iteration and final exact evaluation must land on that optimum
within the bound they certify, on both paths (value iteration first, as on large models, or policy iteration alone).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

import solver.backends.dp as dp
from solver.common.results import Status
from solver.model.transitions import JointTransitions


def _random_mdp(rng: np.random.Generator, S: int, A: int, sparse: bool) -> tuple[list[np.ndarray], np.ndarray]:
    P = []
    for _ in range(A):
        M = rng.random((S, S))
        if sparse:  # a few successors a row, one always there
            M = np.where(rng.random((S, S)) < 0.4, M, 0.0)
            M[np.arange(S), rng.integers(S, size=S)] += 1.0
        P.append(M / M.sum(axis=1, keepdims=True))
    return P, rng.normal(size=(A, S)) * rng.choice([1.0, 10.0])


def _brute_force(P: list[np.ndarray], R: np.ndarray, gamma: float) -> np.ndarray:
    A, S = R.shape
    best = np.full(S, -np.inf)
    for choice in itertools.product(range(A), repeat=S):
        Pc = np.array([P[a][s] for s, a in enumerate(choice)])
        V = np.linalg.solve(np.eye(S) - gamma * Pc, R[list(choice), np.arange(S)])
        best = np.maximum(best, V)
    return best


@pytest.mark.parametrize("vi_first", [False, True], ids=["policy-iteration", "value-iteration-first"])
@pytest.mark.parametrize("seed", range(6))
def test_flat_solve_reaches_the_brute_force_optimum(seed: int, vi_first: bool, monkeypatch) -> None:
    rng = np.random.default_rng(seed)
    S, A = int(rng.integers(3, 7)), int(rng.integers(2, 4))
    gamma = float(rng.choice([0.5, 0.9, 0.99]))
    P, R = _random_mdp(rng, S, A, sparse=bool(seed % 2))
    if vi_first:
        monkeypatch.setattr(dp, "VI_FIRST_STATES", 0)
    trans = JointTransitions((S,), tuple(sp.csr_matrix(M) for M in P))
    sol = dp.solve_flat(trans, R, gamma, tol=1e-9)
    V_star = _brute_force(P, R, gamma)
    scale = max(1.0, float(np.abs(V_star).max()))
    assert sol.status is Status.OPTIMAL
    assert float(np.abs(sol.V - V_star).max()) <= sol.bound + 1e-12 * scale
    assert sol.bound <= 1e-9 * scale
    # the returned policy itself is optimal: its own value is the optimum
    Pc = np.array([P[a][s] for s, a in enumerate(sol.choice)])
    V_pi = np.linalg.solve(np.eye(S) - gamma * Pc, R[sol.choice, np.arange(S)])
    np.testing.assert_allclose(V_pi, V_star, rtol=0, atol=1e-9 * scale)
    assert int(sol.info["value_iteration_sweeps"]) > 0 if vi_first else sol.info["value_iteration_sweeps"] == 0


@pytest.mark.parametrize("tol, gamma", [(1e-6, 0.9), (1e-9, 0.5), (1e-12, 0.99), (0.1, 0.0)])
def test_evaluation_tolerance_spends_a_fixed_share_of_the_query_tolerance(tol: float, gamma: float) -> None:
    e = dp.evaluation_tol(tol, gamma)
    assert e >= dp.EVAL_FLOOR
    # bound = (residual + error) / (1 - gamma) with residual <= (1 + gamma) error: at most 3 EVAL_SHARE of tol
    assert e == dp.EVAL_FLOOR or (1.0 + gamma + 1.0) * e / (1.0 - gamma) <= 3 * dp.EVAL_SHARE * tol * (1 + 1e-12)
