"""Weighted solves (solver/queries/weighted.py): ``M_0`` and ``M_T`` against dense policy iteration.

The references are written here and in ``tests/oracles/reference.py`` from SPEC §4 alone: ``M_T`` written out
densely (``semi_mdp``: ``gamma^t P_k^t`` by matrix powers), its optimum by Howard policy iteration with one dense
linear solve per step, a policy's objectives by one dense solve (``evaluate_option_policy``), and ``M_0`` by the
reference's flat policy iteration.  On random factored models with random sub-policies: the value at ``mu0`` and
per state within the certified bound, ``G, I, K`` the exact ones of the returned policy, which is optimal in every
state; both backends; the block solve of several weights answering each as alone; and the warm starts' order
facts (``V*`` is sublinear in the weight: the combination of solved values is an upper start between them, their
extrapolation a lower one outside).
"""

from __future__ import annotations

import numpy as np
import pytest

from solver.common.errors import InvalidOptionError
from solver.common.results import Status
from solver.queries.weighted import (
    extrapolated_start,
    option_backend,
    solve_flat_model,
    solve_weighted,
    solve_weighted_many,
    status_message,
    sublinear_start,
    sublinear_weights,
)
from tests.oracles import reference
from tests.oracles.reference import SemiMDP, semi_mdp_optimum
from tests.random_models import random_factored_model, random_options

SEEDS = range(8)


def _weighted_of(sm: SemiMDP, choice: np.ndarray, w: tuple[float, float]) -> np.ndarray:
    GIK = reference.evaluate_option_policy(sm, choice)
    return w[0] * GIK[:, 0] + w[1] * GIK[:, 1]


@pytest.mark.parametrize("backend", ["dp", "lp"])
@pytest.mark.parametrize("seed", SEEDS)
def test_a_weighted_solve_is_the_optimum_of_m_t(seed: int, backend: str) -> None:
    model, om, sm, rng = random_options(seed, 2, "decision-full")
    raw = (float(rng.uniform(0.1, 3.0)), float(rng.uniform(0.0, 3.0)))
    w = (raw[0] / sum(raw), raw[1] / sum(raw))  # the weights are normalised (SPEC §4)
    res = solve_weighted(om, raw, backend=backend, tol=1e-8)
    V_star, _ = semi_mdp_optimum(sm, w)
    scale = max(1.0, float(np.abs(V_star).max()))
    assert res.status is Status.OPTIMAL, res.bound
    assert res.weights == pytest.approx(w, rel=1e-15) and res.T == 2 and res.backend == backend
    assert res.bound.value_error <= 1e-8 * scale
    # the reported weighted value at mu0 and per state is the returned policy's, and that policy is optimal
    mine = _weighted_of(sm, res.policy.choice, w)
    np.testing.assert_allclose(res.weighted_values, mine, rtol=0, atol=res.bound.value_error + 1e-10 * scale)
    np.testing.assert_allclose(mine[sm.active], V_star[sm.active], rtol=0, atol=res.bound.value_error + 1e-10 * scale)
    err = res.bound.value_error + 1e-10 * scale
    assert res.objectives["weighted"] == pytest.approx(float(sm.mu0 @ V_star), abs=err)
    # G, I, K at mu0 are the exact objectives of the returned policy
    GIK = sm.mu0 @ reference.evaluate_option_policy(sm, res.policy.choice)
    for i, name in enumerate("GIK"):
        assert res.objectives[name] == pytest.approx(float(GIK[i]), abs=1e-8 * scale), name
    np.testing.assert_allclose(res.values[:, :3], reference.evaluate_option_policy(sm, res.policy.choice),
                               rtol=0, atol=1e-8 * scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_many_weights_in_one_block_answer_each_as_alone(seed: int) -> None:
    _, om, sm, rng = random_options(seed, 3, "paper-formula")
    ws = [(float(a), 1.0 - float(a)) for a in rng.uniform(0, 1, size=4)]
    many = solve_weighted_many(om, ws, backend="dp", tol=1e-9)
    assert len(many) == len(ws)
    for w, res in zip(ws, many, strict=True):
        alone = solve_weighted(om, w, backend="dp", tol=1e-9)
        V_star, _ = semi_mdp_optimum(sm, w)
        scale = max(1.0, float(np.abs(V_star).max()))
        assert res.objectives["weighted"] == pytest.approx(float(sm.mu0 @ V_star), abs=res.bound.value_error
                                                            + 1e-10 * scale)
        for k in ("G", "I", "K", "weighted"):
            assert res.objectives[k] == pytest.approx(alone.objectives[k], abs=1e-8 * scale)
    assert solve_weighted_many(om, [], backend="dp") == ()
    with pytest.raises(InvalidOptionError, match="/warm_start"):
        solve_weighted_many(om, ws, V0=[None], backend="dp")
    with pytest.raises(InvalidOptionError, match="/warm_start"):
        solve_weighted(om, ws[0], backend="lp", V0=np.zeros(om.model.n_states))


@pytest.mark.parametrize("bad, field", [((1.0,), "/weights"), ((0.0, 0.0), "/weights"), ((-1.0, 2.0), "/weights/0")])
def test_bad_weights_are_refused_naming_the_field(bad: tuple[float, ...], field: str) -> None:
    _, om, _, _ = random_options(0, 1, "decision-full")
    with pytest.raises(InvalidOptionError) as e:
        solve_weighted(om, bad)
    assert e.value.field == field


@pytest.mark.parametrize("backend", ["dp", "lp"])
@pytest.mark.parametrize("seed", SEEDS)
def test_m0_is_the_optimal_task_policy_of_the_model(seed: int, backend: str) -> None:
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng, n_objectives=2)
    res = solve_flat_model(model, backend=backend, tol=1e-9)
    P = [Pa.toarray() for Pa in model.joint()]
    V_star, _ = reference.policy_iteration(P, model.R[model.task], model.gamma)
    scale = max(1.0, float(np.abs(V_star).max()))
    assert res.status is Status.OPTIMAL and res.backend == backend
    np.testing.assert_allclose(res.V, V_star, rtol=0, atol=res.bound.value_error + 1e-10 * scale)
    # every objective at mu0, evaluated exactly for the returned policy
    S = model.n_states
    P_pi = np.stack([P[a][s] for s, a in enumerate(res.policy.action)])
    for j, name in enumerate(model.objectives):
        X = np.linalg.solve(np.eye(S) - model.gamma * P_pi, model.R[j, res.policy.action, np.arange(S)])
        assert res.objectives[name] == pytest.approx(float(model.mu0 @ X), abs=1e-9 * scale), name
    assert res.objectives["G"] == res.objectives[model.objectives[model.task]]
    V_pi = np.linalg.solve(np.eye(S) - model.gamma * P_pi, model.R[model.task, res.policy.action, np.arange(S)])
    np.testing.assert_allclose(V_pi, V_star, rtol=0, atol=1e-8 * scale)  # the policy itself is optimal


@pytest.mark.parametrize("seed", SEEDS)
def test_warm_starts_bound_the_optimum_from_the_side_they_promise(seed: int) -> None:
    _, _, sm, rng = random_options(seed, 2, "decision-full")
    c1, c2 = np.array([1.0, 0.2]), np.array([0.3, 1.0])
    V1, V2 = semi_mdp_optimum(sm, tuple(c1))[0], semi_mdp_optimum(sm, tuple(c2))[0]
    a, b = rng.uniform(0.1, 2.0, size=2)
    inside = a * c1 + b * c2
    lam = sublinear_weights([c1, c2], inside)
    assert lam is not None
    np.testing.assert_allclose(lam, [a, b], rtol=1e-9)  # c is in their cone: the combination is exact
    up = sublinear_start([c1, c2], [V1, V2], inside)
    assert up is not None
    V_in = semi_mdp_optimum(sm, tuple(inside))[0]
    scale = max(1.0, float(np.abs(V_in).max()))
    assert (up >= V_in - 1e-9 * scale).all()  # V* is sublinear: an upper start between the weights
    outside = c2 + 0.5 * (c2 - c1)  # on the line, beyond c2
    low = extrapolated_start([c1, c2], [V1, V2], outside)
    V_out = semi_mdp_optimum(sm, tuple(outside))[0]
    assert (low <= V_out + 1e-9 * max(1.0, float(np.abs(V_out).max()))).all()  # convex: below beyond the segment
    assert sublinear_weights([], inside) is None and sublinear_start([], [], inside) is None


def test_backend_choice_and_messages() -> None:
    _, om, _, _ = random_options(0, 2, "decision-full")
    assert option_backend(om, "dp") == "dp" and option_backend(om, "lp") == "lp"
    assert option_backend(om, "auto") == "lp"  # a tiny model: the exact LP (the registry's rule)
    with pytest.raises(InvalidOptionError, match="/backend"):
        option_backend(om, "simplex")
    assert status_message(Status.OPTIMAL, "dp") == ""
    assert "lp" in status_message(Status.INACCURATE, "dp") and "dp" in status_message(Status.INACCURATE, "lp")
    assert "dp" in status_message(Status.SOLVER_ERROR, "lp")
