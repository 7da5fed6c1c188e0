"""Constrained optima, exact Pareto fronts and the weight grid (SPEC §5).

Independent references: the occupancy LP of ``M_T`` written out in ``tests/oracles/reference.py`` from the
compiled model alone (its own sub-policies, option rewards by forward matrix powers, HiGHS through
``scipy.optimize.linprog``); Storm's multi-objective engine on ``M_T`` written as the countdown MDP
(``tests/oracles/storm.py``, sink trick); and a brute force over every deterministic policy of tiny random models.
"""

from __future__ import annotations

import itertools
import json
import math
from functools import cache
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from solver import InvalidOptionError, Planner, SolverError, Status, preset_model
from solver.export import countdown_mdp
from solver.model.compiled import AttentionMode, CompiledMDP
from solver.model.transitions import JointTransitions
from tests.known_models import capture_model
from tests.oracles import reference, storm

REL = 1e-6  # SPEC §7


@cache
def small_planner() -> Planner:
    return Planner(capture_model("3x3"))


@cache
def paper_planner() -> Planner:
    return Planner(preset_model("paper-4x4"))


def reference_semi_mdp(model: CompiledMDP, T: int, convention: str = "decision-full") -> reference.SemiMDP:
    """``M_T`` of a model written out by the reference, with its own sub-policies (SPEC §3-4)."""
    modes = [(m.name, m.attended, reference.sub_policy_actions(model, m.attended)) for m in model.modes]
    return reference.semi_mdp(model, modes, T, convention)


@cache
def small_ref(T: int) -> reference.SemiMDP:
    return reference_semi_mdp(capture_model("3x3"), T)


@cache
def ref_lp(T: int, objective: str, bounds: tuple[tuple[str, str, float], ...] = ()) -> reference.LPAnswer:
    return reference.occupancy_lp(small_ref(T), objective, bounds)


@cache
def k_range(T: int) -> tuple[float, float]:
    """(min achievable K, least K of a G-optimal policy) on the small model, from the reference LP."""
    lo = ref_lp(T, "K").value
    gmax = ref_lp(T, "G").value
    hi = ref_lp(T, "K", (("G", ">=", gmax - 1e-7 * abs(gmax)),)).value
    return lo, hi


def vec(d: dict[str, float]) -> np.ndarray:
    return np.array([d["G"], d["I"], d["K"]])


def ref_value_of_mixture(sm: reference.SemiMDP, res: Any) -> np.ndarray:
    """``G, I, K`` at ``mu0`` of a result's mixture, each deterministic component evaluated by the reference."""
    return sum(c.probability * (sm.mu0 @ reference.evaluate_option_policy(sm, c.policy.choice))
               for c in res.mixture)


def ref_value_of_randomized(sm: reference.SemiMDP, policy: Any) -> np.ndarray:
    return sm.mu0 @ reference.evaluate_randomized_policy(sm, policy.probs)


def assert_rel(got: float, want: float, what: str, rel: float = REL) -> None:
    assert abs(got - want) <= rel * max(1.0, abs(want)), f"{what}: got {got!r}, want {want!r}"


# ------------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("bounds, field", [
    ([("Z", "<=", 1.0)], "/bounds/0/objective"),
    ([("K", "<", 1.0)], "/bounds/0/op"),
    ([("K", "<=", 1.0), ("G", ">=", math.nan)], "/bounds/1/value"),
    ([("K", "<=", math.inf)], "/bounds/0/value"),
    ([{"objective": "K", "op": "<=", "value": "x"}], "/bounds/0/value"),
    ([{"objective": "K", "op": "<=", "value": 1.0, "extra": 2}], "/bounds/0/extra"),
    ([("K", "<=")], "/bounds/0"),
])
def test_bad_bounds_name_the_field(bounds: Any, field: str) -> None:
    with pytest.raises(InvalidOptionError) as exc:
        small_planner().constrained(1, "G", bounds)
    assert exc.value.field == field


def test_bad_options_name_the_field() -> None:
    p = small_planner()
    for kw, field in [({"maximize": "Q"}, "/maximize"), ({"method": "simplex"}, "/method"), ({"tol": 0.0}, "/tol"),
                      ({"tol": math.nan}, "/tol")]:
        with pytest.raises(InvalidOptionError) as exc:
            p.constrained(1, **{"maximize": "G", **kw})
        assert exc.value.field == field
    for objs, field in [(("G",), "/objectives"), (("G", "Q"), "/objectives/1"), (("G", "G"), "/objectives"),
                        ("GI", "/objectives")]:
        with pytest.raises(InvalidOptionError) as exc:
            p.pareto(1, objectives=objs)
        assert exc.value.field == field
    with pytest.raises(InvalidOptionError) as exc:
        p.pareto(1, objectives=("G", "I", "K"), method="dichotomic")
    assert exc.value.field == "/method"
    with pytest.raises(InvalidOptionError) as exc:
        p.weight_grid(1, w_G=(0.5, 1.5))
    assert exc.value.field == "/w_G/1"


# ------------------------------------------------------------------------------------------- constrained
@pytest.mark.parametrize("method", ["lp", "colgen"])
@pytest.mark.parametrize("T", [1, 2])
@pytest.mark.parametrize("frac", [0.25, 0.6])
def test_budget_matches_the_reference_occupancy_lp(method: str, T: int, frac: float) -> None:
    """max G s.t. K <= B against the occupancy LP the test writes itself (HiGHS on the explicit semi-MDP)."""
    p = small_planner()
    sm = small_ref(T)
    lo, hi = k_range(T)
    B = lo + frac * (hi - lo)
    want = ref_lp(T, "G", (("K", "<=", B),))
    res = p.constrained(T, "G", [("K", "<=", B)], method=method)
    assert res.status is Status.OPTIMAL, (res.status, res.bound)
    assert res.method == method
    assert_rel(res.value, want.value, f"optimal G ({method}, T={T})")
    # the dual bound is a valid upper bound, certified within the tolerance
    assert res.dual_bound >= want.value - REL * abs(want.value)
    assert res.dual_bound - res.value <= REL * max(1.0, abs(res.value))
    # what is reported is achieved: the mixture and the stationary policy, evaluated by the reference
    z = vec(res.objectives)
    np.testing.assert_allclose(ref_value_of_mixture(sm, res), z, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ref_value_of_randomized(sm, res.policy), z, rtol=0, atol=1e-7)
    assert res.objectives["K"] <= B + 1e-7 and res.value == pytest.approx(res.objectives["G"], abs=1e-12)
    assert 1 <= len(res.mixture) <= 2 and sum(c.probability for c in res.mixture) == pytest.approx(1.0, abs=1e-12)
    if method == "lp":  # the LP's own optimum and, asked at 1e-9 (the LP honours tol), its stationary policy
        assert_rel(res.info["lp_value"], want.value, "the LP's own value")
        tight = p.constrained(T, "G", [("K", "<=", B)], method="lp", tol=1e-9)
        assert tight.lp_policy is not None
        np.testing.assert_allclose(ref_value_of_randomized(sm, tight.lp_policy), vec(tight.info["lp_objectives"]),
                                   rtol=0, atol=1e-6)


@pytest.mark.parametrize("method", ["lp", "colgen"])
@pytest.mark.parametrize("T", [1, 2])
def test_min_cost_with_two_bounds_matches_the_reference(method: str, T: int) -> None:
    """min K s.t. I >= level and G >= level: two active rows, a mixture of at most three policies."""
    p = small_planner()
    sm = small_ref(T)
    I_lvl = 0.5 * ref_lp(T, "I").value
    G_lvl = ref_lp(T, "G").value - 0.5
    bounds = (("I", ">=", I_lvl), ("G", ">=", G_lvl))
    want = ref_lp(T, "K", bounds)
    res = p.constrained(T, "K", list(bounds), method=method)
    assert res.status is Status.OPTIMAL, (res.status, res.bound)
    assert_rel(res.value, want.value, f"min K ({method}, T={T})")
    assert res.dual_bound <= want.value + REL * abs(want.value)  # a lower bound for a minimisation
    assert len(res.mixture) <= 3
    z = ref_value_of_mixture(sm, res)
    np.testing.assert_allclose(z, vec(res.objectives), rtol=0, atol=1e-7)
    assert z[1] >= I_lvl - 1e-7 and z[0] >= G_lvl - 1e-7


@pytest.mark.parametrize("T", [1, 2])
def test_budget_between_vertices_is_active(T: int) -> None:
    p = small_planner()
    sm = small_ref(T)
    lo, hi = k_range(T)
    B = 0.5 * (lo + hi)
    res = p.constrained(T, "G", [("K", "<=", B)], method="colgen")
    assert res.status is Status.OPTIMAL
    assert 1 <= len(res.mixture) <= 2  # at most #bounds + 1 deterministic policies
    mixed = ref_value_of_mixture(sm, res)
    assert mixed[2] == pytest.approx(B, abs=1e-7)  # the budget is active: K equals it
    # and nothing with K <= B does better: the best G alone violates the budget
    assert ref_lp(T, "G").z["K"] > B


@pytest.mark.parametrize("method", ["lp", "colgen"])
def test_infeasible_is_a_status(method: str) -> None:
    p = small_planner()
    lo, _ = k_range(1)
    assert ref_lp(1, "G", (("K", "<=", lo - 1.0),)).status == "infeasible"
    res = p.constrained(1, "G", [("K", "<=", lo - 1.0)], method=method)
    assert res.status is Status.INFEASIBLE
    assert math.isnan(res.value) and res.policy is None and res.mixture == ()
    assert res.best_achievable["K <="] == pytest.approx(lo, rel=1e-8)
    json.dumps(res.to_dict())  # JSON-safe (NaN -> null)
    res2 = p.constrained(1, "G", [("I", ">=", 1e9), ("K", "<=", 1e9)], method=method)
    assert res2.status is Status.INFEASIBLE
    assert res2.best_achievable["I >="] == pytest.approx(ref_lp(1, "I").value, abs=1e-9)


def test_jointly_infeasible_bounds() -> None:
    # Each bound alone is achievable, both together are not (the reference LP agrees): best_achievable reports
    # each one's best.
    p = small_planner()
    lo, _ = k_range(2)
    gmax = ref_lp(2, "G").value
    bounds = (("K", "<=", lo + 1e-3), ("G", ">=", gmax - 1e-6))
    assert ref_lp(2, "I", bounds).status == "infeasible"
    res = p.constrained(2, "I", list(bounds), method="colgen")
    assert res.status is Status.INFEASIBLE
    assert res.best_achievable["K <="] <= lo + 1e-3 and res.best_achievable["G >="] >= gmax - 1e-6
    assert res.info["violation_lower_bound"] > 0 or res.info["min_violation"] > 0


def test_no_bounds_is_the_single_objective_optimum() -> None:
    p = small_planner()
    res = p.constrained(2, "G", method="colgen")
    assert_rel(res.value, ref_lp(2, "G").value, "max G without bounds", rel=1e-9)
    assert len(res.mixture) == 1 and res.mixture[0].probability == 1.0
    d = res.to_dict()
    json.dumps(d)
    assert d["status"] == "optimal" and d["objectives"]["G"] == pytest.approx(res.value)
    assert res.policy is not None and res.policy.at_initial() == res.mixture[0].option_at_x0


# ------------------------------------------------------------------------------ inaccurate exits
@pytest.fixture()
def clarabel_settings(monkeypatch: pytest.MonkeyPatch) -> Any:
    """Call the result with Clarabel settings to force on every cvxpy solve (e.g. ``{"max_iter": 2}``)."""
    import cvxpy as cp

    forced: dict[str, Any] = {}
    solve = cp.Problem.solve

    def patched(self: Any, *args: Any, **kwargs: Any) -> Any:
        kwargs.update(forced)
        return solve(self, *args, **kwargs)

    monkeypatch.setattr(cp.Problem, "solve", patched)
    return forced.update


def test_loose_lp_is_not_reported_optimal(clarabel_settings: Any) -> None:
    """Clarabel stopped at 1e-2 gap/feasibility: the post-solve check sees the residuals and downgrades."""
    clarabel_settings({"tol_gap_abs": 1e-2, "tol_gap_rel": 1e-2, "tol_feas": 1e-2, "tol_ktratio": 1e-2})
    p = Planner(capture_model("3x3"))
    res = p.solve(1, backend="lp")
    assert res.status is Status.INACCURATE, res.bound
    assert max(res.bound.residuals["gap"], res.bound.residuals["primal_residual"]) > 1e-6 * abs(
        res.objectives["weighted"])
    assert p.m0(backend="lp").status is Status.INACCURATE
    lo, hi = k_range(1)
    con = p.constrained(1, "G", [("K", "<=", 0.5 * (lo + hi))], method="lp")
    assert con.status is Status.INACCURATE, con.bound
    assert con.bound.residuals["primal_residual"] > 1e-6 * abs(con.value)


def test_iteration_capped_lp_gives_no_answer(clarabel_settings: Any) -> None:
    clarabel_settings({"max_iter": 2})
    p = Planner(capture_model("3x3"))
    res = p.solve(1, backend="lp")
    assert res.status is Status.MAX_ITERATIONS  # Clarabel stopped at its iteration cap, not at a time limit
    assert math.isnan(res.objectives["weighted"]) and not math.isfinite(res.bound.value_error)
    assert not p.m0(backend="lp").status.ok
    lo, hi = k_range(1)
    try:
        con = p.constrained(1, "G", [("K", "<=", 0.5 * (lo + hi))], method="lp")
    except SolverError:  # a backend failure may be an exception (STYLE.md), but never a silent answer
        pass
    else:
        assert not con.status.ok, con.status


@pytest.mark.parametrize("T", [1, 2])
def test_colgen_at_an_unreachable_tolerance_is_not_optimal(T: int) -> None:
    """tol=1e-15 is below what DP pricing can certify: the answer is returned but marked inaccurate."""
    p = small_planner()
    lo, hi = k_range(T)
    B = 0.5 * (lo + hi)
    res = p.constrained(T, "G", [("K", "<=", B)], method="colgen", tol=1e-15)
    assert res.status is Status.INACCURATE, (res.status, res.bound)
    assert_rel(res.value, ref_lp(T, "G", (("K", "<=", B),)).value, "the inaccurate answer is still close")
    assert res.bound.value_error > 1e-15 * abs(res.value) or res.info["dp_inaccurate_solves"] > 0


# ------------------------------------------------------------------------------------------- Pareto
@pytest.mark.parametrize("T", [1, 2])
def test_a_ceiling_is_proved_only_above_the_optimum(T: int) -> None:
    """The upper start between two priced weights and every Bellman sweep from it stay above the optimum at the
    weight in between (the reference occupancy LP, HiGHS); a ceiling the sweeps reach is proved without a policy,
    one below the optimum never is, and that weight is then solved to the reference optimum."""
    from solver.backends.dp import below_ceilings
    from solver.queries.evaluation import gif_weights
    from solver.queries.pricing import PriceJob, Pricer, price

    om = small_planner().option_model(T)
    pricer = Pricer(om, dp_tol=1e-10)
    ia, _, _ = pricer.solve(np.array([0.9, 0.1, 0.0]))
    ib, _, _ = pricer.solve(np.array([0.2, 0.8, 0.0]))
    c = np.array([0.6, 0.4, 0.0])
    best = reference.occupancy_lp(small_ref(T), {"G": 0.6, "I": 0.4}).value
    U = pricer.upper_start(c, [ia, ib])
    assert U is not None
    for k in range(6):
        _, ub, met, count = below_ceilings(om, [gif_weights(c)], U[:, None], np.array([-np.inf]), max_sweeps=k)
        assert not met[0] and count[0] == k and ub[0] >= best - 1e-9, (k, ub[0], best)
    _, ub8, _, _ = below_ceilings(om, [gif_weights(c)], U[:, None], np.array([-np.inf]))
    above, below = price(om, 1e-10, [PriceJob(c, U, (), float(ub8[0])), PriceJob(c, U, (), best - 1e-3)])
    assert above.bounded and best - 1e-9 <= above.ub <= float(ub8[0]) and above.choice.size == 0
    assert not below.bounded and float(c @ below.z) == pytest.approx(best, abs=1e-8)
    assert below.ub >= best - 1e-9


def front_checks(sm: reference.SemiMDP | None, res: Any) -> None:
    """Non-dominated vertices reproduced by their policies, faces, and the certified error against the
    reference LP: no policy improves on the front by more than ``res.error`` in any face's weight direction
    (the reference parts are skipped when ``sm`` is None)."""
    sign = np.array([1.0 if o != "K" else -1.0 for o in res.objectives])
    Z = res.points * sign  # maximisation orientation
    n = Z.shape[0]
    for i in range(n):
        for j in range(n):
            if i != j:
                assert not (Z[j] >= Z[i] - 1e-12).all(), f"vertex {i} dominated by {j}"
    for v in res.vertices if sm is not None else ():  # each vertex's policy, evaluated by the reference
        np.testing.assert_allclose(sm.mu0 @ reference.evaluate_option_policy(sm, v.policy.choice),
                                   vec(v.objectives), rtol=0, atol=1e-8)
    scale = max(1.0, float(np.abs(Z).max()))
    # a reference LP in one face direction (a middle face; each LP costs seconds): no policy is better there by
    # more than the certified error (the two ends of a 2-D front are checked against the single-objective LPs)
    probe = {len(res.faces) // 2} if sm is not None and res.faces else set()
    for i, face in enumerate(res.faces):  # the vertices of a face tie in its weight direction, no policy beats it
        w = np.array(face.weight)
        vals = Z[list(face.vertices)] @ w
        assert vals.max() - vals.min() <= 1e-7 * scale
        if sm is None or i not in probe:
            continue
        best = reference.occupancy_lp(sm, {o: float(wi * si) for o, wi, si in zip(res.objectives, w, sign)})
        assert best.value <= vals.max() + res.error + 1e-7 * scale, (face.weight, best.value, vals.max())
    assert res.error <= res.tol * scale + 1e-12
    assert res.status is Status.OPTIMAL
    for w, off in res.outer:  # the outer approximation contains every vertex
        assert (Z @ np.array(w) <= off + 1e-9).all()


@pytest.mark.parametrize("objectives", [("G", "I"), ("G", "K"), ("I", "K")])
def test_two_objective_front(objectives: tuple[str, str]) -> None:
    p = small_planner()
    res = p.pareto(2, objectives=objectives)
    front_checks(small_ref(2), res)
    assert res.method == "dichotomic" and len(res.vertices) >= 2
    # weight intervals partition [0, 1] from the first objective's optimum to the second's
    iv = [v.weight_interval for v in res.vertices]
    assert iv[0][1] == pytest.approx(1.0) and iv[-1][0] == pytest.approx(0.0)
    for (lo1, _), (_, hi2) in zip(iv, iv[1:]):
        assert lo1 == pytest.approx(hi2, abs=1e-12)
    # the extreme vertices are the single-objective optima of the reference LP
    first, last = res.vertices[0].objectives, res.vertices[-1].objectives
    assert_rel(first[objectives[0]], ref_lp(2, objectives[0]).value, f"{objectives[0]} end of the front")
    assert_rel(last[objectives[1]], ref_lp(2, objectives[1]).value, f"{objectives[1]} end of the front")
    json.dumps(res.to_dict())


def test_dichotomic_and_ols_agree() -> None:
    p = small_planner()
    a = p.pareto(2, ("G", "K"), method="dichotomic")
    b = p.pareto(2, ("G", "K"), method="ols")
    assert a.points.shape == b.points.shape
    np.testing.assert_allclose(a.points, b.points, atol=1e-9)


def test_three_objective_front() -> None:
    p = small_planner()
    res = p.pareto(1, ("G", "I", "K"), tol=1e-4)
    front_checks(small_ref(1), res)
    res2 = p.pareto(2, ("G", "I", "K"), tol=1e-3)
    front_checks(small_ref(2), res2)
    assert res2.method == "ols" and len(res2.vertices) >= 3


def test_weight_grid_points_lie_on_the_front() -> None:
    p = small_planner()
    res = p.pareto(2, ("G", "I"))
    grid = p.weight_grid(2)
    assert [pt.w_G for pt in grid.points] == pytest.approx([0.1 * i for i in range(1, 10)])
    Z = res.points
    for pt in grid.points:
        w = np.array([pt.w_G, pt.w_I])
        z = np.array([pt.objectives["G"], pt.objectives["I"]])
        best = float((Z @ w).max())
        assert w @ z == pytest.approx(best, abs=res.error + 1e-7)  # optimal for w, and the front has it
        assert w @ z <= best + res.error + 1e-7
    json.dumps(grid.to_dict())


# --------------------------------------------------------------------------- brute force on tiny models
def tiny_model(seed: int) -> CompiledMDP:
    """2 binary variables, 2 actions, random dynamics and task reward, one terminal state sometimes."""
    rng = np.random.default_rng(seed)
    S, A = 4, 2
    terminal = np.zeros(S, dtype=bool)
    if rng.random() < 0.5:
        terminal[3] = True
    P = []
    for _ in range(A):
        M = rng.random((S, S)) * (rng.random((S, S)) < 0.7) + np.eye(S) * 0.05
        M[terminal] = 0.0
        M[terminal, terminal] = 1.0
        M /= M.sum(axis=1, keepdims=True)
        P.append(sp.csr_matrix(M))
    R = rng.normal(0.0, 3.0, size=(1, A, S))
    R[:, :, terminal] = 0.0
    mu0 = np.zeros(S)
    mu0[0] = 1.0
    return CompiledMDP(variables=("X0", "X1"), domains=(("0", "1"), ("0", "1")), actions=("a", "b"),
                       transitions=JointTransitions((2, 2), tuple(P)), R=R, objectives=("task",), mu0=mu0,
                       terminal=terminal,
                       gamma=float(rng.uniform(0.6, 0.9)), sensing_costs=np.round(rng.uniform(0.5, 3.0, 2), 3),
                       modes=(AttentionMode("f1", (0,)), AttentionMode("f2", (1,)))).validate()


def brute_force_values(model: CompiledMDP, T: int, convention: str = "decision-full") -> np.ndarray:
    """Per-state ``(G, I, K)`` of every deterministic policy of the reference ``M_T`` (``(policies, S, 3)``), by
    exact linear solves."""
    sm = reference_semi_mdp(model, T, convention)
    active = np.flatnonzero(sm.active)
    out = []
    for opts in itertools.product(range(len(sm.D)), repeat=active.size):
        choice = np.full(model.n_states, -1)
        choice[active] = opts
        out.append(reference.evaluate_option_policy(sm, choice))
    return np.array(out)


def brute_force_vectors(model: CompiledMDP, T: int) -> np.ndarray:
    """``(G, I, K)`` at ``mu0`` of every deterministic policy of the reference ``M_T``, by exact linear solves."""
    return np.einsum("psk,s->pk", brute_force_values(model, T), np.asarray(model.mu0, dtype=float))


def hull_front_2d(Z: np.ndarray) -> np.ndarray:
    """Vertices of the upper-right hull of 2-D points (first coordinate descending), brute force."""
    pts = sorted({tuple(np.round(z, 10)) for z in Z}, key=lambda z: (-z[0], -z[1]))
    out: list[tuple[float, float]] = []
    for z in pts:
        if out and z[1] <= out[-1][1] + 1e-9:
            continue
        if out and z[0] >= out[-1][0] - 1e-9:
            out.pop()
        while len(out) >= 2:
            a, b = np.array(out[-2]), np.array(out[-1])
            c = np.array(z)
            if (c - a)[0] * (b - a)[1] - (c - a)[1] * (b - a)[0] >= -1e-9 * np.hypot(*(c - a)):
                out.pop()
            else:
                break
        out.append(z)
    return np.array(out)


PROPERTY = settings(max_examples=12, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@PROPERTY
@given(seed=st.integers(0, 2**31 - 1), T=st.integers(1, 2), frac=st.floats(0.05, 0.95))
def test_random_tiny_models_match_brute_force(seed: int, T: int, frac: float) -> None:
    model = tiny_model(seed)
    planner = Planner(model)
    Z = brute_force_vectors(model, T)
    # constrained: max G s.t. K <= B over the convex hull of the deterministic policies (an LP over lambda)
    Kmin, Kg = Z[:, 2].min(), Z[np.argmax(Z[:, 0]), 2]
    B = Kmin + frac * (Kg - Kmin)
    lp = linprog(-Z[:, 0], A_ub=Z[:, 2][None], b_ub=[B], A_eq=np.ones((1, len(Z))), b_eq=[1.0], method="highs")
    ref = -lp.fun
    for method in ("lp", "colgen"):
        res = planner.constrained(T, "G", [("K", "<=", B)], method=method, tol=1e-9)
        assert res.status.ok, (method, res.bound)
        assert res.value == pytest.approx(ref, abs=1e-6 * max(1.0, abs(ref))), method
        if method == "lp":
            assert res.info["lp_value"] == pytest.approx(ref, abs=1e-6 * max(1.0, abs(ref)))
    bad = planner.constrained(T, "G", [("K", "<=", Kmin - 0.1)], method="colgen")
    assert bad.status is Status.INFEASIBLE and bad.best_achievable["K <="] == pytest.approx(Kmin, abs=1e-8)
    # Pareto (G, I) and (G, K): every brute-force hull vertex is a reported vertex and vice versa
    for objs, sign in ((("G", "I"), np.array([1.0, 1.0])), (("G", "K"), np.array([1.0, -1.0]))):
        cols = [["G", "I", "K"].index(o) for o in objs]
        want = hull_front_2d(Z[:, cols] * sign)
        got = planner.pareto(T, objs, tol=1e-9)
        have = got.points * sign
        assert have.shape == want.shape, (objs, have, want)
        np.testing.assert_allclose(have, want, atol=1e-7)


# ------------------------------------------------------------------------------------------- Storm
def storm_mt(planner: Planner, T: int) -> storm.MultiObjective:
    """``M_T`` as the countdown MDP (built from the compiled model and the sub-policies' actions only) in Storm's
    multi-objective engine: ``G``, ``I`` maximised, ``K = F - I`` minimised."""
    storm.require_stormpy()
    cd = countdown_mdp(planner.option_model(T))
    r = cd["rewards"]
    data = {"n": cd["n"], "row_state": cd["row_state"], "P": cd["P"], "s0": cd["s0"],
            "rewards": {"G": r["G"], "I": r["I"], "K": r["F"] - r["I"]}}
    return storm.MultiObjective(data, cd["gamma"], {"G": "max", "I": "max", "K": "min"})


def check_against_storm(planner: Planner, T: int, queries: list[tuple[str, list[tuple[str, str, float]]]],
                        method: str = "colgen") -> None:
    sm = storm_mt(planner, T)
    for maximize, bounds in queries:
        want = sm.constrained(maximize, bounds, precision=1e-8)
        got = planner.constrained(T, maximize, bounds, method=method, tol=1e-8)
        if want is None:
            assert got.status is Status.INFEASIBLE, (maximize, bounds, got.value)
            continue
        assert got.status.ok, (maximize, bounds, got.status)
        # Storm's multi-objective precision 1e-8 is absolute with error about half of it
        assert got.value == pytest.approx(want, abs=1e-6), (maximize, bounds)


@pytest.mark.parametrize("T", [1, 2])
def test_constrained_matches_storm(T: int) -> None:
    p = small_planner()
    lo, hi = k_range(T)
    gmax = ref_lp(T, "G").value
    check_against_storm(p, T, [
        ("G", [("K", "<=", lo + 0.3 * (hi - lo))]),
        ("G", [("K", "<=", lo + 0.8 * (hi - lo))]),
        ("K", [("G", ">=", gmax - 0.2)]),
        ("I", [("G", ">=", gmax - 0.1), ("K", "<=", hi)]),
        ("G", [("K", "<=", lo - 0.5)]),  # infeasible
    ])


def check_pareto_against_storm(planner: Planner, T: int, objectives: tuple[str, str], prec: float) -> None:
    sm = storm_mt(planner, T)
    pts, halfspaces = sm.pareto(objectives, prec)
    ours = planner.pareto(T, objectives, tol=1e-7)
    sign = np.array([1.0 if o != "K" else -1.0 for o in objectives])
    scale = max(1.0, float(np.abs(ours.points).max()))
    # Storm's points are achieved by schedulers: inside our certified outer approximation
    for w, off in ours.outer:
        assert ((pts * sign) @ np.array(w) <= off + 1e-7 * scale).all()
    # our vertices are achieved by our policies: inside Storm's certified over-approximation
    for n, off in halfspaces:
        assert (ours.points @ n <= off + 1e-7 * scale).all()
    # and our front reaches every halfspace of Storm's over-approximation, to Storm's precision: no part missing
    eps = prec * max(scale, float(np.abs(pts).max()) + max(sm.offset.values())) + ours.error
    for n, off in halfspaces:
        assert (ours.points @ n).max() >= off - eps, (n, off)
    # Storm's under-approximation is never better than our front (also implied by the outer check above)
    for u in pts:
        assert dist_to_polyline(u * sign, ours.points * sign) < eps or dominated(u * sign, ours.points * sign, eps)


def dominated(u: np.ndarray, V: np.ndarray, eps: float) -> bool:
    """Whether ``u - eps`` is weakly dominated by a point of the polyline through the rows of ``V``."""
    for a, b in zip(V, V[1:]):
        for t in np.linspace(0.0, 1.0, 201):
            if (a + t * (b - a) >= u - eps).all():
                return True
    return bool((V >= u - eps).all(axis=1).any())


def dist_to_polyline(u: np.ndarray, V: np.ndarray) -> float:
    """Euclidean distance from ``u`` to the polyline through the rows of ``V``."""
    if len(V) == 1:
        return float(np.linalg.norm(u - V[0]))
    best = math.inf
    for a, b in zip(V, V[1:]):
        d = b - a
        t = min(1.0, max(0.0, float((u - a) @ d / max(1e-300, d @ d))))
        best = min(best, float(np.linalg.norm(u - (a + t * d))))
    return best


def test_pareto_matches_storm() -> None:
    p = small_planner()
    check_pareto_against_storm(p, 1, ("G", "K"), 1e-3)
    check_pareto_against_storm(p, 2, ("G", "K"), 1e-2)


@pytest.mark.slow
def test_pareto_matches_storm_slow() -> None:
    p = small_planner()
    check_pareto_against_storm(p, 2, ("G", "K"), 1e-3)
    check_pareto_against_storm(p, 2, ("G", "I"), 1e-2)


@pytest.mark.slow
def test_paper_constrained_matches_storm() -> None:
    p = paper_planner()
    T = 4
    lo = p.constrained(T, "K").value
    hi = p.constrained(T, "G").objectives["K"]
    check_against_storm(p, T, [("G", [("K", "<=", 70.0)]), ("G", [("K", "<=", 0.5 * (lo + hi))]),
                               ("K", [("G", ">=", 65.0)]), ("G", [("K", "<=", lo - 1.0)])])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["lp", "colgen"])
def test_paper_budget_matches_storm(method: str) -> None:
    check_against_storm(paper_planner(), 2, [("G", [("K", "<=", 75.0)])], method=method)


@pytest.mark.slow
def test_paper_front() -> None:
    p = paper_planner()
    res = p.pareto(4, ("G", "I"))
    front_checks(None, res)  # paper-4x4's M_T is too large for the dense reference: shape checks only
    assert len(res.vertices) > 50
    grid = p.weight_grid(4)
    for pt in grid.points:
        w = np.array([pt.w_G, pt.w_I])
        assert w @ [pt.objectives["G"], pt.objectives["I"]] == pytest.approx((res.points @ w).max(),
                                                                             abs=res.error + 1e-7)
