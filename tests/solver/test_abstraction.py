"""The attentional MDPs ``M_k`` (solver/attention/abstraction.py) against SPEC §3 written out densely.

The reference (``tests/oracles/reference.py``) builds ``Agg_k`` and ``Proj_k`` as dense matrices from the model's
public fields and forms ``P_k[a] = Agg_k P_a Proj_k`` and ``r_k = Agg_k r_task`` by dense products; the library
aggregates through the transition operator (``aggregate``) and sparse matrices.  On random factored models
(tests/random_models.py), with the uniform disaggregation, per-state weights and per-variable distributions (whose
product the reference is given), for every mode and the null mode.
"""

from __future__ import annotations

import numpy as np
import pytest

from solver.attention.abstraction import SubPolicy, attentional_mdp
from tests.oracles import reference
from tests.random_models import random_factored_model

SEEDS = range(10)


def _weights(rng: np.random.Generator, shape: tuple[int, ...], kind: str
             ) -> tuple[np.ndarray | tuple[np.ndarray, ...] | None, np.ndarray | None]:
    """(the library's weights, the same as per-state weights for the reference)."""
    if kind == "uniform":
        return None, None
    if kind == "per-state":
        w = rng.random(int(np.prod(shape))) + 0.05
        return w, w
    per_var = tuple(rng.random(d) + 0.05 for d in shape)
    flat = per_var[0]
    for d in per_var[1:]:
        flat = np.outer(flat, d).ravel()  # X_0 most significant, as the flat index
    return per_var, flat


@pytest.mark.parametrize("kind", ["uniform", "per-state", "per-variable"])
@pytest.mark.parametrize("seed", SEEDS)
def test_attentional_mdp_is_the_aggregation_of_spec_3(seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng)
    weights, flat = _weights(rng, model.shape, kind)
    modes = [(k, m.attended, m.name) for k, m in enumerate(model.modes)]
    modes.append((-1, tuple(range(len(model.variables))), "null"))
    for k, attended, name in modes:
        ab = attentional_mdp(model, k, weights)
        ref = reference.abstraction(model, attended, flat)
        assert (ab.mode, ab.name, ab.attended, ab.gamma) == (k, name, attended, model.gamma)
        assert ab.shape == tuple(model.shape[i] for i in attended) and ab.n_states == ref.agg.shape[0]
        np.testing.assert_array_equal(ab.y_of_x, ref.y_of_x)
        np.testing.assert_allclose(ab.agg.toarray(), ref.agg, rtol=0, atol=1e-14)
        assert len(ab.P) == model.n_actions
        for Pa, Ra in zip(ab.P, ref.P, strict=True):
            np.testing.assert_allclose(Pa.toarray(), Ra, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ab.r, ref.r, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_null_mode_is_the_model_itself(seed: int) -> None:
    """Every variable attended: ``Y = X``, ``Agg = I`` and ``M_k = M`` (SPEC §2), whatever the weights."""
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng)
    ab = attentional_mdp(model, -1, rng.random(model.n_states) + 0.05)
    np.testing.assert_array_equal(ab.y_of_x, np.arange(model.n_states))
    np.testing.assert_allclose(ab.agg.toarray(), np.eye(model.n_states), rtol=0, atol=1e-15)
    for Pa, Ja in zip(ab.P, model.joint(), strict=True):
        np.testing.assert_allclose(Pa.toarray(), Ja.toarray(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(ab.r, model.R[model.task], rtol=0, atol=1e-15)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_sub_policy_lifts_through_f_k(seed: int) -> None:
    """``action_of_x = pi_k(f_k(x))``: the abstract action of each state's block, counted by hand per state."""
    rng = np.random.default_rng(seed)
    model = random_factored_model(rng)
    for k, mode in enumerate(model.modes):
        ab = attentional_mdp(model, k)
        act_y = rng.integers(model.n_actions, size=ab.n_states)
        sub = SubPolicy(ab, act_y, np.zeros(ab.n_states), 0.0)
        for x, values in enumerate(np.ndindex(*model.shape)):
            y = np.ravel_multi_index(tuple(values[i] for i in mode.attended), ab.shape)
            assert sub.action_of_x[x] == act_y[y]
