"""Pareto fronts hold non-dominated points only (issue 12, item 2): lexicographic extremes.

References are computed independently of the solver's searches: by brute-force enumeration of every deterministic
policy of the reference semi-MDP (``tests/oracles/reference.py``) on tiny models with many exact ties; on paper-4x4
the check is against the objectives' own optima and the tied policy the issue reports.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from solver import Planner
from solver.model.compiled import AttentionMode, CompiledMDP
from solver.model.presets import preset_model
from solver.model.transitions import JointTransitions
from solver.queries.multi import pareto
from tests.solver.test_multi import brute_force_vectors

SIGN = {"G": 1.0, "I": 1.0, "K": -1.0}
IDX = {"G": 0, "I": 1, "K": 2}


def tied_model(seed: int) -> CompiledMDP:
    """2 binary variables, 2 actions (small enough to enumerate every policy at ``T = 2``); in about half of the
    states both actions have the same row and reward, so many policies tie in ``G`` (and the modes' sub-policies
    often agree): the case where a front's extremes are only weakly non-dominated unless refined
    lexicographically."""
    rng = np.random.default_rng(seed)
    S, A = 4, 2
    terminal = np.zeros(S, dtype=bool)
    terminal[3] = rng.random() < 0.5
    same = rng.random(S) < 0.5
    P = np.zeros((A, S, S))
    R = rng.normal(0.0, 3.0, size=(1, A, S))
    for a in range(A):
        M = rng.random((S, S)) * (rng.random((S, S)) < 0.6) + np.eye(S) * 0.05
        P[a] = M / M.sum(axis=1, keepdims=True)
    P[1, same] = P[0, same]
    R[0, 1, same] = R[0, 0, same]
    P[:, terminal] = 0.0
    P[:, terminal, terminal] = 1.0
    R[:, :, terminal] = 0.0
    mu0 = np.zeros(S)
    mu0[0] = 1.0
    return CompiledMDP(variables=("X0", "X1"), domains=(("0", "1"),) * 2, actions=("a", "b"),
                       transitions=JointTransitions((2, 2), tuple(sp.csr_matrix(M) for M in P)), R=R,
                       objectives=("task",), mu0=mu0, terminal=terminal, gamma=float(rng.uniform(0.6, 0.9)),
                       sensing_costs=np.round(rng.uniform(0.5, 3.0, 2), 3),
                       modes=(AttentionMode("f0", (0,)), AttentionMode("f1", (1,)))).validate()


def weakly_dominated(u: np.ndarray, Z: np.ndarray, eps: float) -> bool:
    """Whether some row of ``Z`` (maximisation orientation) is >= ``u`` everywhere and > ``u + eps`` somewhere."""
    ge = (Z >= u - eps).all(axis=1)
    gt = (Z > u + eps).any(axis=1)
    return bool((ge & gt).any())


def lexicographic_best(Z: np.ndarray, order: list[int], eps: float) -> np.ndarray:
    """Brute force: maximise column ``order[0]``, then ``order[1]`` among the maximisers (within ``eps``), ..."""
    keep = np.ones(Z.shape[0], dtype=bool)
    for j in order:
        best = Z[keep, j].max()
        keep &= Z[:, j] >= best - eps
    return Z[keep][0]


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("objectives", [("G", "I"), ("G", "K"), ("I", "K"), ("G", "I", "K")])
@pytest.mark.parametrize(("tol", "max_solves"), [(1e-9, 100_000), (1e-2, 100_000), (1e-9, 1)])
def test_tied_models_front_has_no_dominated_vertex(seed: int, objectives: tuple[str, ...], tol: float,
                                                   max_solves: int) -> None:
    """At a loose tolerance, or cut short after the extremes, the search does not resolve the ties, so only the
    lexicographic extremes keep a weakly dominated point off the front (the paper-4x4 defect was a tie below
    its 1e-6 tolerance)."""
    planner = Planner(tied_model(seed))
    T = 1 + seed % 2
    Zall = brute_force_vectors(planner.model, T)
    sign = np.array([SIGN[o] for o in objectives])
    Z = Zall[:, [IDX[o] for o in objectives]] * sign
    res = pareto(planner.option_model(T), objectives, tol=tol, max_solves=max_solves)
    V = res.points * sign
    scale = max(1.0, float(np.abs(Z).max()))
    eps = 1e-7 * scale
    for v in V:  # against every deterministic policy, hence against the whole achievable set's vertices
        assert not weakly_dominated(v, Z, eps), (v, objectives)
    # each objective's extreme is the lexicographic optimum (that objective first, the others after it)
    d = len(objectives)
    for j in range(d):
        best = V[np.argmax(V[:, j])]
        assert best[j] == pytest.approx(Z[:, j].max(), abs=eps)
        others = [k for k in range(d) if k != j]
        if d == 2:
            want = lexicographic_best(Z, [j] + others, eps)
            np.testing.assert_allclose(best, want, atol=10 * eps)


@pytest.mark.slow
def test_paper_front_extreme_is_lexicographic() -> None:
    """The defect of issue 12: the (G, I) front's first vertex sensed always (I = 0) while a policy with the same
    task reward to 1e-9 saves sensing (I = 6.7556 reported there).  Now the first vertex has the optimal G and
    positive savings, and no vertex is weakly dominated by another or by the two objectives' own optima."""
    planner = Planner(preset_model("paper-4x4"))
    T = 4
    res = planner.pareto(T, ("G", "I"), tol=1e-6)
    V = res.points
    extremes = np.array([[r.objectives["G"], r.objectives["I"]] for r in
                         (planner.solve(T, (1.0, 0.0), tol=1e-10), planner.solve(T, (0.0, 1.0), tol=1e-10))])
    scale = max(1.0, float(np.abs(V).max()))
    assert V[0, 0] == pytest.approx(extremes[0, 0], abs=1e-9 * scale)  # the optimal task reward
    assert V[0, 1] >= 6.7556  # and at least the savings of the tied policy (the defect had 0.0)
    assert V[-1, 1] == pytest.approx(extremes[1, 1], abs=1e-9 * scale)
    eps = 1e-9 * scale
    for i, v in enumerate(V):
        others = np.vstack([np.delete(V, i, axis=0), extremes])
        assert not weakly_dominated(v, others, eps), (i, v)


@pytest.mark.parametrize(("T", "tol"), [(2, 1e-6), (2, 1e-7)])
def test_a_finished_front_is_certified_within_its_tolerance(T: int, tol: float) -> None:
    """The search leaves room for its vertices' evaluation errors in the certificate: a dichotomic search that
    ran to the end reports ``optimal`` with a certified error at most ``tol * scale``.  (Before, it accepted
    segments up to the whole tolerance and then added the vertices' evaluation errors to the certificate: paper-4x4
    at ``T = 2``, 1e-6 and 1e-7, ended ``optimal_inaccurate``, 0.005% and 0.2% above its tolerance.)  The front's points
    are then checked against each other: no vertex weakly dominated, G decreasing and I increasing along it."""
    res = Planner(preset_model("paper-4x4")).pareto(T, ("G", "I"), tol=tol)
    assert res.status.value == "optimal", (res.status, res.error, res.info["tol_abs"])
    assert 0.0 <= res.error <= res.info["tol_abs"]
    V = res.points
    assert (np.diff(V[:, 0]) < 0).all() and (np.diff(V[:, 1]) > 0).all()
    eps = 1e-9 * res.info["scale"]
    for i, v in enumerate(V):
        assert not weakly_dominated(v, np.delete(V, i, axis=0), eps), (i, v)
