"""Known answers (hand-computed, see tests/known_models.py) against every backend, and SPEC §4 facts."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from solver import InvalidOptionError, Planner, Status
from solver.backends import BACKENDS
from solver.model.gridworld import PRESETS, build_capture
from tests.helpers import assert_solved
from tests.known_models import capture_model, find_target, flip_chain, two_state

BACKEND_NAMES = list(BACKENDS)


@pytest.mark.parametrize("backend", BACKEND_NAMES)
def test_flat_two_state(backend: str) -> None:
    k = two_state()
    res = Planner(k.model).m0(backend=backend)
    assert res.status is Status.OPTIMAL
    np.testing.assert_allclose(res.V, k.answers["V"], rtol=1e-8)
    assert res.policy.action.tolist() == k.answers["policy"]
    assert res.objectives["G"] == pytest.approx(3.0, rel=1e-9)


@pytest.mark.parametrize("backend", BACKEND_NAMES)
@pytest.mark.parametrize("T", [1, 2, 3, 5])
def test_find_target_options(backend: str, T: int) -> None:
    k = find_target(T)
    planner = Planner(k.model)
    subs = planner.subpolicies()
    assert subs[0].action_of_y.tolist() == [0, 0]  # pi_1 = L everywhere (tie -> first action)
    assert subs[1].action_of_x.tolist() == [0, 1, 0, 1]  # pi_2 moves onto the target
    res = planner.solve(T, weights=(0.7, 0.3), backend=backend)
    I0 = k.answers["I_target0"]
    assert_solved(res, {"G": 10.0, "I": I0, "K": k.answers["K_target0"], "weighted": 7.0 + 0.3 * I0},
                  policy=[({"X0": "0", "X1": "0"}, {"mode": "f1", "t": T}),
                          ({"X0": "1", "X1": "0"}, {"mode": "f1", "t": T}),
                          ({"X0": "0", "X1": "1"}, {"mode": "f2", "t": 1}),
                          ({"X0": "1", "X1": "1"}, {"mode": "f2", "t": 1})])
    s = k.model.state_index({"X0": "0", "X1": "1"})
    np.testing.assert_allclose(res.values[s, :3], [10.0, 0.0, 10.0], rtol=1e-8)
    assert res.backend == backend
    assert res.m0["G"] == pytest.approx(10.0)


@pytest.mark.parametrize("backend", BACKEND_NAMES)
@pytest.mark.parametrize("T", [1, 2, 3])
def test_flip_chain_savings(backend: str, T: int) -> None:
    k = flip_chain()
    res = Planner(k.model).solve(T, weights=(0.5, 0.5), backend=backend)
    I = k.answers["I"][T]
    assert_solved(res, {"G": 4 / 3, "I": I, "K": k.answers["F"] - I, "weighted": 0.5 * (4 / 3 + I)},
                  policy=[({"X0": "0", "X1": "0"}, {"mode": "f1", "t": T})])


def test_paper_formula_saves_at_the_decision_step() -> None:
    # Target at 0 with (f1, T): every step saves C_1 = 1, so I = 10 whatever T; K = F - I = 0.
    k = find_target(1)
    res = Planner(k.model, convention="paper-formula").solve(1, weights=(0.7, 0.3))
    assert_solved(res, {"G": 10.0, "I": 10.0, "K": 0.0}, policy=[({"X0": "0", "X1": "0"}, {"mode": "f1", "t": 1})])


def test_weights_are_normalised_and_checked() -> None:
    k = find_target(2)
    p = Planner(k.model)
    a = p.solve(2, weights=(7, 3))
    assert a.weights == pytest.approx((0.7, 0.3))
    for bad, field in [((-1, 2), "/weights/0"), ((0, 0), "/weights"), ((1, float("nan")), "/weights/1"),
                       ((1, 2, 3), "/weights")]:
        with pytest.raises(InvalidOptionError) as e:
            p.solve(2, weights=bad)
        assert e.value.field == field
    with pytest.raises(InvalidOptionError) as e:
        p.solve(0)
    assert e.value.field == "/T"
    with pytest.raises(InvalidOptionError) as e:
        p.solve(2, backend="simplex")
    assert e.value.field == "/backend"
    with pytest.raises(InvalidOptionError) as e:
        Planner(k.model, convention="sometimes")
    assert e.value.field == "/convention"


@pytest.fixture(scope="module")
def small_planner() -> Planner:
    return Planner(capture_model("3x3"))


@pytest.fixture(scope="module")
def paper_planner() -> Planner:
    return Planner(build_capture(PRESETS["paper-4x4"]))


def test_small_capture_lp_dp_agree_m0(small_planner: Planner) -> None:
    a, b = small_planner.m0("dp"), small_planner.m0("lp")
    assert b.status.ok and a.status.ok
    np.testing.assert_allclose(a.V, b.V, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("T", [1, 2, 3])
def test_small_capture_lp_dp_agree_options(small_planner: Planner, T: int) -> None:
    a = small_planner.solve(T, backend="dp")
    b = small_planner.solve(T, backend="lp")
    for key in ("G", "I", "K", "weighted"):
        assert a.objectives[key] == pytest.approx(b.objectives[key], rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(a.values[:, 3], b.values[:, 3], rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_small_capture_lp_dp_agree_T4(small_planner: Planner) -> None:
    a = small_planner.solve(4, backend="dp")
    b = small_planner.solve(4, backend="lp")
    np.testing.assert_allclose(a.values[:, 3], b.values[:, 3], rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_paper_lp_dp_agree(paper_planner: Planner) -> None:
    a, b = paper_planner.m0("dp"), paper_planner.m0("lp")
    np.testing.assert_allclose(a.V, b.V, rtol=1e-6, atol=1e-6)
    r1, r2 = paper_planner.solve(1, backend="dp"), paper_planner.solve(1, backend="lp")
    np.testing.assert_allclose(r1.values[:, 3], r2.values[:, 3], rtol=1e-6, atol=1e-6)


def test_paper_shapes(paper_planner: Planner) -> None:
    """SPEC §6: G non-increasing in T, I rising from 0, T=4 within 10% of M_0; Vhat_T monotone."""
    res = [paper_planner.solve(T, weights=(0.7, 0.3)) for T in (1, 2, 3, 4)]
    G = [r.objectives["G"] for r in res]
    I = [r.objectives["I"] for r in res]
    m0 = paper_planner.m0().objectives["G"]
    assert all(r.status is Status.OPTIMAL for r in res)
    assert all(a >= b - 1e-9 for a, b in zip(G, G[1:])), G
    assert I[0] == pytest.approx(0.0, abs=1e-12) and all(b > a for a, b in zip(I, I[1:])), I
    assert G[0] <= m0 + 1e-9
    assert G[3] >= 0.9 * m0
    for a, b in zip(res, res[1:]):
        assert (b.values[:, 3] >= a.values[:, 3] - 1e-8).all()


def test_lemma1_zero_costs() -> None:
    p = Planner(capture_model("3x3", sensing_costs=(0.0, 0.0, 0.0)))
    v1 = p.solve(1).values[:, 3]
    for T in (2, 4):
        np.testing.assert_allclose(p.solve(T).values[:, 3], v1, rtol=1e-8, atol=1e-8)


def test_warm_start_gives_the_same_answer() -> None:
    model = capture_model("3x3")
    cold = Planner(model).solve(3, warm_start=False)
    p = Planner(model)
    p.solve(2)
    warm = p.solve(3, warm_start=True)
    np.testing.assert_allclose(cold.values, warm.values, rtol=1e-8, atol=1e-8)
    assert warm.iterations < cold.iterations
    # a start from other weights at the same T converges to the same answer too
    p.solve(3, weights=(0.5, 0.5))
    other = Planner(model).solve(3, weights=(0.5, 0.5), warm_start=False)
    np.testing.assert_allclose(p.solve(3, weights=(0.55, 0.45)).values,
                               Planner(model).solve(3, weights=(0.55, 0.45), warm_start=False).values,
                               rtol=1e-8, atol=1e-8)
    assert other.status is Status.OPTIMAL


def test_start_between_two_solved_weights_is_an_upper_bound_and_changes_only_the_sweeps() -> None:
    """Between two solved weights the start is the combination of their values that ``V*`` is sublinear
    under: an upper bound of the optimum at the weight in between (checked against a cold solve), and the answer
    from it is the cold answer."""
    from solver.queries.weighted import sublinear_start

    model = capture_model("3x3")
    p = Planner(model)
    lo, hi = p.solve(3, weights=(0.3, 0.7)), p.solve(3, weights=(0.8, 0.2))
    start = sublinear_start([np.array([0.3, 0.7]), np.array([0.8, 0.2])], [lo.weighted_values, hi.weighted_values],
                            np.array([0.6, 0.4]))
    np.testing.assert_allclose(start, 0.4 * lo.weighted_values + 0.6 * hi.weighted_values, rtol=1e-12, atol=1e-12)
    assert start is not None and np.array_equal(start, p._warm_start(p.option_model(3), (0.6, 0.4), p.m0()))
    cold = Planner(model).solve(3, weights=(0.6, 0.4), warm_start=False)
    assert (start >= cold.weighted_values - 1e-7).all()
    warm = p.solve(3, weights=(0.6, 0.4))
    assert np.array_equal(warm.policy.choice, cold.policy.choice)
    np.testing.assert_allclose(warm.values, cold.values, rtol=1e-8, atol=1e-8)
    assert warm.iterations < cold.iterations


def test_the_starts_kept_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    """A planner keeps the values of at most START_CACHE_SIZE solved weights as starts (a service sees a new weight
    on every request: unbounded, they would grow by a per-state vector a request), the most recent ones."""
    import solver.planner as planner_mod

    monkeypatch.setattr(planner_mod, "START_CACHE_SIZE", 3)
    p = Planner(capture_model("3x3"))
    for w in (0.1, 0.2, 0.3, 0.4, 0.5):
        p.solve(2, weights=(w, 1.0 - w))
    assert [k[0] for k in p._last_value] == [0.3, 0.4, 0.5]


def test_a_policy_returned_again_is_not_evaluated_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """Weights that share their optimal policy: the second solve takes that policy's G, I, K from the planner's
    cache instead of a new occupancy pass, and reports exactly what a fresh planner computes for it."""
    import solver.queries.weighted as weighted_mod

    calls: list[int] = []
    real = weighted_mod.occupancy_objectives

    def counting(om: Any, choice: np.ndarray, tol: float) -> Any:
        calls.append(choice.shape[1])
        return real(om, choice, tol=tol)

    monkeypatch.setattr(weighted_mod, "occupancy_objectives", counting)
    model = capture_model("3x3")
    p = Planner(model)
    a = p.solve(2, weights=(0.5, 0.5))
    b = p.solve(2, weights=(0.5001, 0.4999))
    assert np.array_equal(a.policy.choice, b.policy.choice)  # the same vertex (checked, not assumed)
    assert calls == [1]
    fresh = Planner(model).solve(2, weights=(0.5001, 0.4999))
    assert np.array_equal(fresh.policy.choice, b.policy.choice)
    assert {k: b.objectives[k] for k in "GIK"} == {k: fresh.objectives[k] for k in "GIK"}
    assert b.bound.residuals["objective_error"] == fresh.bound.residuals["objective_error"]


def test_repeated_query_is_answered_from_the_result_cache(small_planner: Planner) -> None:
    a = small_planner.solve(2, weights=(0.6, 0.4))
    hits = small_planner.cache_hits
    b = small_planner.solve(2, weights=(6, 4))  # same normalised weights
    assert b is a and small_planner.cache_hits == hits + 1
    c = small_planner.solve(2, weights=(0.6, 0.4), tol=1e-7)  # another accuracy is another query
    assert c is not a


@pytest.mark.parametrize("backend", BACKEND_NAMES)
def test_solve_many_answers_each_weight_as_solve_does(backend: str) -> None:
    k = find_target(3)
    weights = [(0.7, 0.3), (0.2, 0.8), (0.7, 0.3), (1.0, 0.0), (0.0, 1.0)]
    many = Planner(k.model).solve_many(3, weights, backend=backend, warm_start=False)
    assert len(many) == len(weights)
    assert many[0] is many[2]  # a repeated weight vector is one query
    for w, res in zip(weights, many, strict=True):
        one = Planner(k.model).solve(3, weights=w, backend=backend, warm_start=False)
        assert res.weights == one.weights and res.status is one.status is Status.OPTIMAL
        assert res.policy.choice.tolist() == one.policy.choice.tolist()
        for name in ("G", "I", "K", "weighted"):
            assert res.objectives[name] == pytest.approx(one.objectives[name], rel=1e-9, abs=1e-12)
    # the hand-computed answer at (0.7, 0.3), as in test_find_target_options
    assert many[0].objectives["G"] == pytest.approx(10.0, rel=1e-8)


def test_solve_many_reuses_cached_answers(small_planner: Planner) -> None:
    a = small_planner.solve(2, weights=(0.6, 0.4))
    hits = small_planner.cache_hits
    b, c = small_planner.solve_many(2, [(6, 4), (0.3, 0.7)])
    assert b is a and small_planner.cache_hits == hits + 1
    assert c is small_planner.solve(2, weights=(0.3, 0.7))


@pytest.mark.parametrize("seed", range(6))
def test_a_block_of_weights_answers_each_column_as_alone(seed: int) -> None:
    """Each weight vector of a block stops by itself: its policy and values are those of solving it alone (on
    random models with terminal states, mixed-sign rewards and 1-2 modes), and optimal for its own weights."""
    from solver.queries.weighted import solve_weighted, solve_weighted_many
    from tests.random_models import random_factored_model

    model = random_factored_model(np.random.default_rng(seed))
    om = Planner(model).option_model(3)
    ws = [(0.9, 0.1), (0.5, 0.5), (0.05, 0.95), (1.0, 0.0)]
    block = solve_weighted_many(om, ws, backend="dp", tol=1e-9)
    for w, res in zip(ws, block, strict=True):
        alone = solve_weighted(om, w, backend="dp", tol=1e-9)
        assert res.status is alone.status is Status.OPTIMAL
        assert res.policy.choice.tolist() == alone.policy.choice.tolist()
        np.testing.assert_allclose(res.weighted_values, alone.weighted_values, rtol=1e-10, atol=1e-12)
        # independent check of optimality: the LP on the same M_T reaches the same weighted value at mu0
        lp = solve_weighted(om, w, backend="lp", tol=1e-8)
        assert res.objectives["weighted"] == pytest.approx(lp.objectives["weighted"], rel=1e-6, abs=1e-7)


def test_a_column_of_a_block_is_bitwise_its_lone_solve() -> None:
    """What a caller batching requests relies on: on CSR chains a weight vector's answer in a block is, to the last
    bit, the one it gets alone (objectives, values and certificate)."""
    from solver.queries.weighted import solve_weighted, solve_weighted_many

    om = Planner(build_capture(PRESETS["paper-4x4"], transitions="joint")).option_model(3)
    ws = [(0.7, 0.3), (0.35, 0.65), (0.9, 0.1)]
    for w, res in zip(ws, solve_weighted_many(om, ws, backend="dp", tol=1e-8), strict=True):
        alone = solve_weighted(om, w, backend="dp", tol=1e-8)
        assert res.objectives == alone.objectives
        assert res.bound.value_error == alone.bound.value_error and res.bound.residuals == alone.bound.residuals
        assert np.array_equal(res.weighted_values, alone.weighted_values)
        assert np.array_equal(res.policy.choice, alone.policy.choice)


@pytest.mark.parametrize("seed", range(6))
def test_start_beyond_two_solved_weights_is_a_lower_bound(seed: int) -> None:
    """With solved weights on one side only (a slider moving one way), the start is the affine extrapolation of
    the two nearest: a lower bound of the optimum at every state (``V*`` is convex in the weight), checked against
    the optimum by brute force over every deterministic policy of the reference ``M_T``; the answer from it is
    that optimum."""
    from solver.queries.weighted import extrapolated_start
    from tests.solver.test_fronts import tied_model
    from tests.solver.test_multi import brute_force_values

    model = tied_model(seed)
    T = 1 + seed % 2
    X = brute_force_values(model, T)  # (policies, S, (G, I, K))
    act = np.flatnonzero(~model.terminal)
    p = Planner(model)
    ws = [(0.3, 0.7), (0.45, 0.55)]
    solved = [p.solve(T, weights=w, tol=1e-10) for w in ws]
    for target in [(0.5, 0.5), (0.7, 0.3), (0.95, 0.05), (0.1, 0.9), (0.0, 1.0)]:  # beyond either end
        start = extrapolated_start([np.array(w) for w in ws], [r.weighted_values for r in solved], np.array(target))
        best = (X[:, :, 0] * target[0] + X[:, :, 1] * target[1]).max(axis=0)  # V* per state, brute force
        scale = max(1.0, float(np.abs(best).max()))
        assert (start[act] <= best[act] + 1e-8 * scale).all(), (target, start - best)
    p.solve(T, weights=(0.45, 0.55), tol=1e-10)
    start = p._warm_start(p.option_model(T), (0.7, 0.3), p.m0())
    assert start is not None and np.allclose(
        start, extrapolated_start([np.array(w) for w in ws], [r.weighted_values for r in solved], np.array((0.7, 0.3))))
    # solved weights above only: the two nearest, nearest first
    below = p._warm_start(p.option_model(T), (0.1, 0.9), p.m0())
    assert below is not None and np.allclose(
        below, extrapolated_start([np.array(w) for w in ws], [r.weighted_values for r in solved], np.array((0.1, 0.9))))
    for w_G in (0.7, 0.1):
        res = p.solve(T, weights=(w_G, 1.0 - w_G), tol=1e-10)
        best = (X[:, :, 0] * w_G + X[:, :, 1] * (1.0 - w_G)).max(axis=0)
        np.testing.assert_allclose(res.weighted_values[act], best[act], rtol=0,
                                   atol=1e-8 * max(1.0, np.abs(best).max()))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
def test_with_nothing_solved_the_start_is_m0s_upper_bound(seed: int, convention: str) -> None:
    """With no value solved at these weights (at any ``T' <= T``) or at this ``T``, the start is
    ``w_G V_0 + w_I Ibar`` from ``M_0``'s task values: every ``M_T`` policy's ``G`` is at most ``V_0`` and its ``I``
    at most ``OptionModel.saving_bound`` in every state, checked by brute force over every deterministic policy of
    the reference ``M_T``; the bound on ``I`` is met exactly (the policy that always takes the largest saving for
    ``T`` steps) where no state is terminal, and is 0 at ``T = 1`` under ``decision-full``.  The answer from the
    start is the brute-force optimum."""
    from solver.queries.weighted import m0_start
    from tests.solver.test_fronts import tied_model
    from tests.solver.test_multi import brute_force_values

    model = tied_model(seed)
    act = np.flatnonzero(~model.terminal)
    for T in (1, 2):
        X = brute_force_values(model, T, convention)  # (policies, S, (G, I, K))
        p = Planner(model, convention=convention)
        om = p.option_model(T)
        V0 = p.m0(tol=1e-12).V
        ibar = om.saving_bound()
        scale = max(1.0, float(np.abs(X).max()))
        assert (X[:, act, 0].max(axis=0) <= V0[act] + 1e-9 * scale).all()
        assert (X[:, act, 1].max(axis=0) <= ibar + 1e-9 * scale).all()
        if T == 1 and convention == "decision-full":
            assert ibar == 0.0
        if not model.terminal.any():
            g, c = model.gamma, float(om.saving.max())
            want = c / (1 - g) if convention == "paper-formula" else c * (1 / (1 - g) - 1 / (1 - g ** T))
            assert ibar == pytest.approx(want, rel=1e-12)
            np.testing.assert_allclose(X[:, act, 1].max(axis=0), ibar, rtol=1e-9)
        for w in ((0.7, 0.3), (1.0, 0.0), (0.2, 0.8)):
            best = (X[:, :, 0] * w[0] + X[:, :, 1] * w[1]).max(axis=0)  # V* per state, brute force
            start = p._warm_start(om, w, p.m0())
            assert start is not None
            np.testing.assert_array_equal(start, m0_start(om, w, p.m0().V))
            assert (start[act] >= best[act] - 1e-8 * scale).all(), (w, start - best)
            assert (start[model.terminal] == 0.0).all()
            warm = Planner(model, convention=convention).solve(T, weights=w, tol=1e-10, backend="dp")
            np.testing.assert_allclose(warm.weighted_values[act], best[act], rtol=0, atol=1e-8 * scale)


@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
def test_the_m0_start_saves_sweeps_at_T1(convention: str) -> None:
    """On the 3x3 capture world the first weighted solve (``T = 1``, nothing solved before) starts from ``M_0``'s
    values and takes fewer sweeps than from 0 (measured 5 and 12 against 20), with the same answer."""
    model = capture_model("3x3")
    warm = Planner(model, convention=convention).solve(1, backend="dp", tol=1e-9)
    cold = Planner(model, convention=convention).solve(1, backend="dp", tol=1e-9, warm_start=False)
    assert warm.iterations < cold.iterations
    assert np.array_equal(warm.policy.choice, cold.policy.choice)
    np.testing.assert_allclose(warm.values, cold.values, rtol=1e-8, atol=1e-8)
