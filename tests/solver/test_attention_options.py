"""The planner's attention options: the null mode (``include_null``) and explicit disaggregation weights (SPEC §2-3).

Known answers are worked out by hand in ``tests/known_models.py`` and in the docstrings here.
"""

from __future__ import annotations

import numpy as np
import pytest

from solver import InvalidModelError, Planner
from tests.helpers import assert_solved
from tests.known_models import capture_model, find_target, find_target_one_mode
from tests.oracles import reference

W = (0.7, 0.3)


# ------------------------------------------------------------------------------------------- null mode
@pytest.mark.parametrize("backend", ["dp", "lp"])
def test_null_mode_is_offered_last_and_chosen_where_it_pays(backend: str) -> None:
    k = find_target_one_mode(start=(0, 1))  # target at 1: f1's sub-policy (L) never reaches it
    p = Planner(k.model, include_null=True)
    res = p.solve(4, W, backend=backend)
    assert res.policy.options == tuple((m, t) for m in ("f1", "null") for t in range(1, 5))
    assert_solved(res, objectives={"G": 10.0, "I": 0.0, "K": 10.0, "weighted": 7.0},
                  policy=[({"X0": "0", "X1": "1"}, {"mode": "null", "t": 1}),
                          ({"X0": "1", "X1": "1"}, {"mode": "null", "t": 1}),
                          ({"X0": "0", "X1": "0"}, {"mode": "f1", "t": 4}),
                          ({"X0": "1", "X1": "0"}, {"mode": "f1", "t": 4})])
    # per state (columns G, I, K, weighted): target 0 takes (f1, 4), as in ``find_target``
    target0 = k.model.state_index({"X0": "0", "X1": "0"})
    want = [10.0, k.answers["I_target0"], k.answers["K_target0"], 7.0 + 0.3 * k.answers["I_target0"]]
    np.testing.assert_allclose(res.values[target0], want, rtol=1e-8)


def test_without_the_null_mode_only_declared_modes_are_options() -> None:
    k = find_target_one_mode(start=(0, 1))
    res = Planner(k.model).solve(4, W, backend="dp")
    assert res.policy.options == tuple(("f1", t) for t in range(1, 5))
    I = k.answers["I_f1_target1"]
    assert_solved(res, objectives={"G": 0.0, "I": I, "K": 10.0 - I, "weighted": 0.3 * I},
                  policy=[({"X0": "0", "X1": "1"}, {"mode": "f1", "t": 4})])


@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
def test_null_mode_options_save_nothing(convention: str) -> None:
    """Offered alone in effect (w_I = 0 makes sensing free to ignore), the null mode senses everything on every
    step: I = 0 and K = c_all / (1 - gamma) = 10 under both conventions, and G is M_0's."""
    k = find_target_one_mode(start=(0, 1))
    p = Planner(k.model, include_null=True, convention=convention)
    res = p.solve(3, (1.0, 0.0), backend="dp")
    assert_solved(res, objectives={"G": 10.0, "I": 0.0, "K": 10.0}, policy=[({"X0": "0", "X1": "1"},
                                                                          {"mode": "null", "t": 1})])
    assert res.objectives["G"] == pytest.approx(p.m0().objectives["G"], rel=1e-9)


def test_null_mode_matches_the_reference_semi_mdp() -> None:
    """The reference M_T with the null mode's sub-policy (policy iteration on M itself) gives the same optimum."""
    k = find_target_one_mode(start=(0, 1))
    m = k.model
    everything = tuple(range(len(m.variables)))
    modes = [("f1", (0,), reference.sub_policy_actions(m, (0,))),
             ("null", everything, reference.sub_policy_actions(m, everything))]
    for T in (1, 2, 3):
        sm = reference.semi_mdp(m, modes, T)
        want = reference.occupancy_lp(sm, {"G": W[0], "I": W[1]}).value
        got = Planner(m, include_null=True).solve(T, W, backend="dp").objectives["weighted"]
        assert got == pytest.approx(want, rel=1e-8), T


# ------------------------------------------------------------------------------------ disaggregation
def weights_by_target(w_target0: float, w_target1: float) -> np.ndarray:
    """One weight per flat state of ``find_target`` (index 2 * X0 + X1): by the target's cell only."""
    return np.array([w_target0, w_target1, w_target0, w_target1], dtype=float)


@pytest.mark.parametrize("w0, w1, r_L, action", [
    (1.0, 1.0, 0.5, 0),  # uniform: r_1(y, L) = r_1(y, R) = 1/2, tie -> L
    (3.0, 1.0, 0.75, 0),  # the target believed at 0 with 3/4: r_1(y, L) = 3/4, r_1(y, R) = 1/4 -> L
    (1.0, 3.0, 0.25, 1),  # at 1 with 3/4: r_1(y, L) = 1/4, r_1(y, R) = 3/4 -> R
])
def test_explicit_disaggregation_gives_the_hand_computed_m1(w0: float, w1: float, r_L: float, action: int) -> None:
    """M_1 of ``find_target`` (f1 = {X0}): X0 moves deterministically, so V_1(y) = max(r_L, 1 - r_L) / (1 - 0.9)."""
    m = find_target().model
    p = Planner(m, disaggregation=weights_by_target(w0, w1))
    sub = p.subpolicies()[0]
    np.testing.assert_array_equal(sub.action_of_y, [action, action])
    np.testing.assert_allclose(sub.value_of_y, max(r_L, 1 - r_L) / 0.1, rtol=1e-9)
    # the same M_1 as the reference aggregation written from SPEC §3
    ab = reference.abstraction(m, (0,), weights_by_target(w0, w1))
    np.testing.assert_allclose(ab.r, [[r_L, r_L], [1 - r_L, 1 - r_L]], rtol=1e-12)
    np.testing.assert_allclose(ab.P[0], [[1.0, 0.0], [1.0, 0.0]])  # L: X0 := 0 whatever the target


def test_explicit_disaggregation_changes_the_attention_policy() -> None:
    """Believing the target at 1 (weights 1:3) makes pi_1 = R: wrong for the target at 0, so from (0, 0) the robot
    watches the target (f2, every t ties: t = 1) and never saves: G = 10, I = 0, K = c_all / (1 - gamma) = 10.
    From (0, 1) it is right: (f1, T) with I = 10 - 1 / (1 - 0.9^T) (``find_target``'s target-0 numbers)."""
    m = find_target().model
    w = weights_by_target(1.0, 3.0)
    p = Planner(m, disaggregation=w)
    res = p.solve(3, W, backend="dp")
    I3 = 10.0 - 1.0 / (1.0 - 0.9**3)
    assert_solved(res, objectives={"G": 10.0, "I": 0.0, "K": 10.0, "weighted": 7.0},
                  policy=[({"X0": "0", "X1": "0"}, {"mode": "f2", "t": 1}),
                          ({"X0": "0", "X1": "1"}, {"mode": "f1", "t": 3})])
    x = m.state_index({"X0": "0", "X1": "1"})
    np.testing.assert_allclose(res.values[x, :3], [10.0, I3, 10.0 - I3], rtol=1e-8)
    # the uniform default behaves the other way round (pi_1 = L): (f1, T) at target 0
    default = Planner(m).solve(3, W, backend="dp")
    assert default.policy.lookup({"X0": "0", "X1": "0"}) == {"mode": "f1", "t": 3}


@pytest.mark.parametrize("weights, reason", [
    (np.ones(3), "weights must be 4 finite numbers"),
    (np.array([1.0, -1.0, 1.0, 1.0]), "weights must be 4 finite numbers"),
    (np.array([1.0, np.nan, 1.0, 1.0]), "weights must be 4 finite numbers"),
    (np.array([0.0, 1.0, 0.0, 1.0]), "all weights are zero in the block"),
])
def test_bad_disaggregation_names_the_field(weights: np.ndarray, reason: str) -> None:
    with pytest.raises(InvalidModelError) as exc:
        Planner(find_target().model, disaggregation=weights).solve(1, W, backend="dp")
    assert exc.value.field == "/disaggregation" and reason in exc.value.reason


def test_truncations_and_extensions_share_the_chain_caches() -> None:
    """A truncation or an extension of an option model is made of the same chains, so it reuses the transposed and
    discounted chains already built (not one copy per query), and its operators answer as a fresh model's do."""
    from solver.attention.options import CHAIN_CACHES

    planner = Planner(capture_model("3x3"))
    om = planner.option_model(3)
    choice = np.where(om.active, om.T - 1, -1)  # mode 0 sustained T steps: every step after the first is its own
    x = np.linspace(0.0, 1.0, om.model.n_states)
    om.apply_policy(choice, x)  # builds the caches
    om.apply_policy_transpose(choice, x)
    built = [name for name in CHAIN_CACHES if name in om.__dict__]
    assert {"_discounted", "_discounted_T"} <= set(built)
    for other in (om.truncated(2), om.with_T(5)):
        for name in built:
            assert other.__dict__[name] is om.__dict__[name], name
    fresh = Planner(capture_model("3x3")).option_model(2)
    two = om.truncated(2)
    c2 = np.where(om.active, 1, -1)
    assert np.array_equal(two.apply_policy(c2, x), fresh.apply_policy(c2, x))
    assert np.array_equal(two.apply_policy_transpose(c2, x), fresh.apply_policy_transpose(c2, x))
