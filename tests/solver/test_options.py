"""The option model ``M_T`` (solver/attention/options.py) against SPEC §4 written out densely.

The reference (``tests/oracles/reference.semi_mdp``) forms every option's ``D_(k,t) = gamma^t P_k^t`` by dense
matrix powers and its rewards by forward sums; the library never forms ``P_k^t`` (backward recursions, one sparse
product a step).  On random factored models with random sub-policies (any deterministic policy per mode is a valid
input), both sensing conventions, ``T`` up to 4: the option rewards, ``with_T`` / ``truncated``, and every operator
(``continuations``, ``best_values``, ``q_values``, ``weighted_rewards``, ``apply_policy`` and its transpose,
``policy_rewards``) against the dense matrices.
"""

from __future__ import annotations

import numpy as np
import pytest

from solver.attention.options import option_model
from solver.common.errors import InvalidOptionError
from tests.random_models import random_options

SEEDS = range(8)
ATOL = 1e-11


def _scale(*arrays: np.ndarray) -> float:
    return max(1.0, *(float(np.abs(a).max(initial=0.0)) for a in arrays))


@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
@pytest.mark.parametrize("T", [1, 2, 4])
@pytest.mark.parametrize("seed", SEEDS)
def test_option_rewards_are_the_forward_sums_of_spec_4(seed: int, T: int, convention: str) -> None:
    model, om, sm, _ = random_options(seed, T, convention)
    assert (om.T, om.convention, om.n_modes, om.n_options) == (T, convention, len(model.modes) + 1, len(sm.labels))
    assert [tuple(lab) for lab in om.option_labels()] == list(sm.labels)
    assert [om.option(o) for o in range(om.n_options)] == [(o // T, o % T + 1) for o in range(om.n_options)]
    np.testing.assert_array_equal(om.active, ~model.terminal)
    s = _scale(sm.RG, sm.RF)
    for mine, ref in ((om.RG, sm.RG), (om.RI, sm.RI), (om.RF, sm.RF)):
        np.testing.assert_allclose(mine.reshape(om.n_options, -1), ref, rtol=0, atol=ATOL * s)
    assert om.saving[-1] == 0.0  # the null mode senses everything


@pytest.mark.parametrize("seed", SEEDS)
def test_extending_and_truncating_T_is_building_at_that_T(seed: int) -> None:
    _, om1, _, _ = random_options(seed, 1, "decision-full")
    _, om4, sm4, _ = random_options(seed, 4, "decision-full")
    longer = om1.with_T(4)  # continued from t = 1
    s = _scale(sm4.RG, sm4.RF)
    for a, b in ((longer.RG, om4.RG), (longer.RI, om4.RI), (longer.RF, om4.RF)):
        np.testing.assert_allclose(a, b, rtol=0, atol=ATOL * s)
    _, om2, sm2, _ = random_options(seed, 2, "decision-full")
    short = om4.truncated(2)
    np.testing.assert_array_equal(short.RG, om4.RG[:, :2])
    np.testing.assert_allclose(short.RG.reshape(short.n_options, -1), sm2.RG, rtol=0, atol=ATOL * s)
    assert om4.with_T(4) is om4 and om4.with_T(2).T == 2
    with pytest.raises(InvalidOptionError, match="/T"):
        om4.truncated(5)


@pytest.mark.parametrize("seed", SEEDS)
def test_operators_are_the_dense_option_matrices(seed: int) -> None:
    model, om, sm, rng = random_options(seed, 3, "decision-full")
    S, n = model.n_states, om.n_options
    D = np.stack(sm.D)  # (n_options, S, S)
    V = rng.normal(size=S) * 5
    block = rng.normal(size=(S, 3))
    s = _scale(V, block, sm.RG, sm.RF)
    np.testing.assert_allclose(om.continuations(V).reshape(n, S), D @ V, rtol=0, atol=ATOL * s)
    np.testing.assert_allclose(om.continuations(block).reshape(n, S, 3), D @ block, rtol=0, atol=ATOL * s)
    w2, w3 = (0.6, 0.4), (0.3, -0.5, 0.2)
    Rw2 = 0.6 * sm.RG + 0.4 * sm.RI
    Rw3 = 0.3 * sm.RG - 0.5 * sm.RI + 0.2 * sm.RF
    np.testing.assert_allclose(om.weighted_rewards(w2), Rw2, rtol=0, atol=ATOL * s)
    np.testing.assert_allclose(om.weighted_rewards(w3), Rw3, rtol=0, atol=ATOL * s)
    with pytest.raises(InvalidOptionError, match="/weights"):
        om.weighted_rewards((1.0,))
    np.testing.assert_allclose(om.q_values(V, w2), Rw2 + D @ V, rtol=0, atol=ATOL * s)
    np.testing.assert_allclose(om.best_values(V, om.weighted_rewards(w3)), (Rw3 + D @ V).max(axis=0),
                               rtol=0, atol=ATOL * s)
    # a random deterministic M_T policy (-1 on terminal states): D_pi V, D_pi^T y and its per-state rewards
    choice = np.where(om.active, rng.integers(n, size=S), -1)
    D_pi = np.zeros((S, S))
    rows = np.flatnonzero(om.active)
    D_pi[rows] = D[choice[rows], rows]
    np.testing.assert_allclose(om.apply_policy(choice, V), D_pi @ V, rtol=0, atol=ATOL * s)
    y = rng.random(S)
    np.testing.assert_allclose(om.apply_policy_transpose(choice, y), D_pi.T @ y, rtol=0, atol=ATOL * s)
    per_column = np.stack([choice, np.where(om.active, rng.integers(n, size=S), -1)], axis=1)
    Vb = block[:, :2]
    want = np.stack([(np.where(om.active[:, None], D[np.maximum(per_column[:, j], 0), np.arange(S)], 0.0))
                     @ Vb[:, j] for j in range(2)], axis=1)
    np.testing.assert_allclose(om.apply_policy(per_column, Vb), want, rtol=0, atol=ATOL * s)
    R_pi = np.zeros((S, 3))
    R_pi[rows] = np.stack([sm.RG[choice[rows], rows], sm.RI[choice[rows], rows], sm.RF[choice[rows], rows]], axis=1)
    np.testing.assert_allclose(om.policy_rewards(choice), R_pi, rtol=0, atol=ATOL * s)


def test_an_unknown_convention_is_refused_naming_the_field() -> None:
    model, om, _, _ = random_options(0, 1, "decision-full")
    with pytest.raises(InvalidOptionError, match="/convention"):
        option_model(model, om.subpolicies, 2, "sometimes")
    with pytest.raises(InvalidOptionError, match="/T"):
        option_model(model, om.subpolicies, 0)
