"""Exact evaluation of ``M_T`` policies (solver/queries/evaluation.py) against dense linear solves.

The reference (``tests/oracles/reference.py``) writes ``M_T`` out densely (``semi_mdp``) and evaluates a policy by
one dense solve of ``(I - D_pi) X = R_pi`` per policy (``evaluate_option_policy``, ``evaluate_randomized_policy``);
the library iterates fixed points from a Krylov start and certifies each answer.  On random factored models with
random sub-policies and random deterministic and randomized ``M_T`` policies: the values per state within the
certified bound (and the bound within the asked tolerance), the objectives at ``mu0`` through occupancies, and the
``G, I, F`` <-> ``G, I, K`` conversions by hand.
"""

from __future__ import annotations

import numpy as np
import pytest

from solver.common.errors import InvalidOptionError
from solver.queries.evaluation import (
    BLOCK_EVAL_MAX_STATES,
    evaluate_policy,
    evaluate_randomized,
    gif,
    gif_weights,
    gik,
    occupancy_objectives,
)
from tests.oracles import reference
from tests.random_models import random_options

SEEDS = range(10)


def test_gik_and_gif_by_hand() -> None:
    X = np.array([[1.0, 2.0, 5.0], [-1.0, 0.5, 0.25]])  # G, I, F rows
    np.testing.assert_array_equal(gik(X), [[1.0, 2.0, 3.0], [-1.0, 0.5, -0.25]])  # K = F - I
    np.testing.assert_array_equal(gif(gik(X)), X)
    # c . (G, I, K) = cG G + cI I + cK (F - I) = cG G + (cI - cK) I + cK F
    assert gif_weights((2.0, 3.0, 5.0)) == (2.0, -2.0, 5.0)
    c, w = np.array([2.0, 3.0, 5.0]), np.array(gif_weights((2.0, 3.0, 5.0)))
    np.testing.assert_allclose(gik(X) @ c, X @ w, rtol=1e-15)


def _random_choice(rng: np.random.Generator, om: object, S: int, n: int, active: np.ndarray) -> np.ndarray:
    return np.where(active, rng.integers(n, size=S), -1)


@pytest.mark.parametrize("tol", [1e-11, 1e-6])
@pytest.mark.parametrize("seed", SEEDS)
def test_a_deterministic_policy_is_evaluated_within_its_certificate(seed: int, tol: float) -> None:
    model, om, sm, rng = random_options(seed, 3, "decision-full")
    choice = _random_choice(rng, om, model.n_states, om.n_options, om.active)
    want = reference.evaluate_option_policy(sm, choice)
    X, bound = evaluate_policy(om, choice, tol=tol)
    scale = max(1.0, float(np.abs(want).max()))
    assert bound <= tol * scale  # the certificate meets the tolerance asked ...
    # ... and holds: G and I within it, K = F - I within twice it (plus rounding)
    err = np.abs(X - want).max(axis=0)
    assert err[0] <= bound + 1e-12 * scale and err[1] <= bound + 1e-12 * scale
    assert err[2] <= 2 * bound + 1e-12 * scale
    # a start from a neighbouring policy's values changes nothing but the work
    X2, _ = evaluate_policy(om, choice, X0=want + 0.1, tol=tol)
    assert float(np.abs(X2 - want).max()) <= 2 * tol * scale + 1e-12 * scale


@pytest.mark.parametrize("seed", SEEDS)
def test_column_by_column_evaluation_above_the_block_size(seed: int, monkeypatch) -> None:
    import solver.queries.evaluation as evaluation

    model, om, sm, rng = random_options(seed, 2, "paper-formula")
    choice = _random_choice(rng, om, model.n_states, om.n_options, om.active)
    monkeypatch.setattr(evaluation, "BLOCK_EVAL_MAX_STATES", 0)
    assert BLOCK_EVAL_MAX_STATES > 0 and evaluation.BLOCK_EVAL_MAX_STATES == 0
    X, bound = evaluate_policy(om, choice)
    want = reference.evaluate_option_policy(sm, choice)
    assert float(np.abs(X - want).max()) <= 2 * bound + 1e-12 * max(1.0, float(np.abs(want).max()))


@pytest.mark.parametrize("seed", SEEDS)
def test_objectives_at_mu0_through_occupancies(seed: int) -> None:
    model, om, sm, rng = random_options(seed, 3, "decision-full")
    choices = np.stack([_random_choice(rng, om, model.n_states, om.n_options, om.active) for _ in range(3)], axis=1)
    Z, err = occupancy_objectives(om, choices, tol=1e-12)
    for i in range(choices.shape[1]):
        want = sm.mu0 @ reference.evaluate_option_policy(sm, choices[:, i])
        scale = max(1.0, float(np.abs(want).max()))
        assert err[i] <= 1e-12 * max(1.0, float(np.abs(np.stack([sm.RG, sm.RI, sm.RF])).max())) * 1.0001
        np.testing.assert_allclose(Z[i, :2], want[:2], rtol=0, atol=err[i] + 1e-12 * scale)
        np.testing.assert_allclose(Z[i, 2], want[2], rtol=0, atol=2 * err[i] + 1e-12 * scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_randomized_policy_is_evaluated_within_its_certificate(seed: int) -> None:
    model, om, sm, rng = random_options(seed, 2, "decision-full")
    probs = rng.random((model.n_states, om.n_options)) * (rng.random((model.n_states, om.n_options)) < 0.5)
    probs[np.arange(model.n_states), rng.integers(om.n_options, size=model.n_states)] += 0.1  # one option at least
    probs /= probs.sum(axis=1, keepdims=True)
    want = reference.evaluate_randomized_policy(sm, np.where(om.active[:, None], probs, 0.0))
    X, bound = evaluate_randomized(om, probs, tol=1e-11)
    scale = max(1.0, float(np.abs(want).max()))
    assert bound <= 1e-11 * scale
    assert float(np.abs(X - want).max()) <= 2 * bound + 1e-12 * scale
    # a point mass on one option per state is the deterministic policy
    choice = _random_choice(rng, om, model.n_states, om.n_options, om.active)
    point = np.zeros_like(probs)
    point[np.arange(model.n_states), np.maximum(choice, 0)] = 1.0
    Xd, bd = evaluate_randomized(om, point, tol=1e-11)
    want_d = reference.evaluate_option_policy(sm, choice)
    assert float(np.abs(Xd - want_d).max()) <= 2 * bd + 1e-12 * max(1.0, float(np.abs(want_d).max()))
    with pytest.raises(InvalidOptionError, match="/policy"):
        evaluate_randomized(om, probs[:, :-1])
