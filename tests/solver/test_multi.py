"""Constrained optima, exact Pareto fronts and the weight grid (SPEC §5).

Independent references: Storm on ``M_T`` written as an ordinary MDP (the countdown MDP of ``solver.export``,
built from the compiled model and the sub-policies' actions only) with the sink trick, and a brute force over
every deterministic policy of tiny random models, evaluated on that countdown MDP.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from solver import InvalidOptionError, Planner, Status
from solver.compiled import AttentionMode, CompiledMDP
from solver.evaluation import evaluate_randomized
from solver.export import countdown_mdp, countdown_policy_rows
from solver.gridworld import CaptureSpec, build_capture
from solver.multi import mix_policies
from solver.presets import preset_model
from solver.transitions import JointTransitions

SMALL = CaptureSpec(rows=3, cols=3, walls=((1, 1),), robot=(0, 0), agents=((2, 2), (0, 2)), penalty_cells=((2, 0),))
STORM_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "oracles" / "storm"


@cache
def small_planner() -> Planner:
    return Planner(build_capture(SMALL))


@cache
def paper_planner() -> Planner:
    return Planner(preset_model("paper-4x4"))


@cache
def k_range(T: int) -> tuple[float, float]:
    """(min achievable K, K of the G-optimal policy) on the small model."""
    p = small_planner()
    return (p.constrained(T, "K", method="colgen").value, p.constrained(T, "G", method="colgen").objectives["K"])


def vec(d: dict[str, float]) -> np.ndarray:
    return np.array([d["G"], d["I"], d["K"]])


def evaluate_mixture(planner: Planner, T: int, res: Any) -> np.ndarray:
    """``G, I, K`` of a mixture, each component's policy evaluated afresh."""
    om = planner.option_model(T)
    out = np.zeros(3)
    for comp in res.mixture:
        GIK, _ = planner.evaluate_choice(om, comp.policy.choice)
        out += comp.probability * (om.model.mu0 @ GIK)
    return out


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
@pytest.mark.parametrize("T", [1, 2])
@pytest.mark.parametrize("frac", [0.25, 0.6])
def test_lp_and_colgen_agree(T: int, frac: float) -> None:
    p = small_planner()
    lo, hi = k_range(T)
    B = lo + frac * (hi - lo)
    lp = p.constrained(T, "G", [("K", "<=", B)], method="lp")
    cg = p.constrained(T, "G", [("K", "<=", B)], method="colgen")
    assert lp.status is Status.OPTIMAL and cg.status is Status.OPTIMAL, (lp.bound, cg.bound)
    assert lp.method == "lp" and cg.method == "colgen"
    # the LP's own optimum (its occupancy measure) and column generation's agree; the LP method reports the
    # mixture it certifies, so its value agrees as well
    assert abs(lp.info["lp_value"] - cg.value) <= 1e-6 * max(1.0, abs(cg.value))
    assert abs(lp.value - cg.value) <= 1e-6 * max(1.0, abs(lp.value))
    # both certify their answer: value <= dual bound, gap within the tolerance
    for r in (lp, cg):
        assert r.value <= r.dual_bound + 1e-9 and r.dual_bound - r.value <= 1e-6 * max(1.0, abs(r.value))
        assert r.objectives["K"] <= B + 1e-6
    # I-bounded and K-minimising variants
    I_lvl = 0.5 * p.constrained(T, "I", method="colgen").value
    a = p.constrained(T, "K", [("I", ">=", I_lvl), ("G", ">=", cg.value - 0.5)], method="lp")
    b = p.constrained(T, "K", [("I", ">=", I_lvl), ("G", ">=", cg.value - 0.5)], method="colgen")
    assert a.status.ok and b.status.ok
    assert abs(a.info["lp_value"] - b.value) <= 1e-6 * max(1.0, abs(b.value))
    assert abs(a.value - b.value) <= 1e-6 * max(1.0, abs(a.value))
    assert len(b.mixture) <= 3


@pytest.mark.parametrize("T", [1, 2])
def test_budget_between_vertices_is_active(T: int) -> None:
    p = small_planner()
    om = p.option_model(T)
    lo, hi = k_range(T)
    B = 0.5 * (lo + hi)
    res = p.constrained(T, "G", [("K", "<=", B)], method="colgen")
    assert res.status is Status.OPTIMAL
    assert 1 <= len(res.mixture) <= 2  # at most #bounds + 1 deterministic policies
    assert sum(c.probability for c in res.mixture) == pytest.approx(1.0, abs=1e-12)
    mixed = evaluate_mixture(p, T, res)
    assert mixed[2] == pytest.approx(B, abs=1e-7)  # the budget is active: K equals it
    np.testing.assert_allclose(mixed, vec(res.objectives), atol=1e-7)
    # the stationary randomized policy (from the mixed occupancy) achieves the same vector
    X, bound = evaluate_randomized(om, res.policy.probs)
    np.testing.assert_allclose(om.model.mu0 @ X, vec(res.objectives), atol=1e-7)
    assert res.value == pytest.approx(res.objectives["G"])
    # and nothing with K <= B does better: the G-optimum alone violates the budget
    assert p.constrained(T, "G", method="colgen").objectives["K"] > B


def test_lp_stationary_policy_achieves_lp_vector() -> None:
    p = small_planner()
    om = p.option_model(2)
    lo, hi = k_range(2)
    # the LP honours the asked tolerance (Clarabel's gap and feasibility), so ask for the accuracy checked here
    res = p.constrained(2, "G", [("K", "<=", 0.5 * (lo + hi))], method="lp", tol=1e-9)
    assert res.lp_policy is not None
    X, _ = evaluate_randomized(om, res.lp_policy.probs)
    np.testing.assert_allclose(om.model.mu0 @ X, vec(res.info["lp_objectives"]), atol=1e-6)
    # the reported answer is the mixture's: policy, mixture and objectives agree
    X, _ = evaluate_randomized(om, res.policy.probs)
    np.testing.assert_allclose(om.model.mu0 @ X, vec(res.objectives), atol=1e-7)
    np.testing.assert_allclose(evaluate_mixture(p, 2, res), vec(res.objectives), atol=1e-7)
    # G and K agree with the LP's own answer (I is free at this optimum: it may differ)
    assert res.objectives["G"] == pytest.approx(res.info["lp_objectives"]["G"], abs=1e-6)


@pytest.mark.parametrize("method", ["lp", "colgen"])
def test_infeasible_is_a_status(method: str) -> None:
    p = small_planner()
    lo, _ = k_range(1)
    res = p.constrained(1, "G", [("K", "<=", lo - 1.0)], method=method)
    assert res.status is Status.INFEASIBLE
    assert math.isnan(res.value) and res.policy is None and res.mixture == ()
    assert res.best_achievable["K <="] == pytest.approx(lo, rel=1e-8)
    json.dumps(res.to_dict())  # JSON-safe (NaN -> null)
    res2 = p.constrained(1, "G", [("I", ">=", 1e9), ("K", "<=", 1e9)], method=method)
    assert res2.status is Status.INFEASIBLE and res2.best_achievable["I >="] == pytest.approx(0.0, abs=1e-9)


def test_jointly_infeasible_bounds() -> None:
    # Each bound alone is achievable, both together are not: best_achievable reports each one's best.
    p = small_planner()
    lo, hi = k_range(2)
    gmax = p.constrained(2, "G", method="colgen").value
    res = p.constrained(2, "I", [("K", "<=", lo + 1e-3), ("G", ">=", gmax - 1e-6)], method="colgen")
    assert res.status is Status.INFEASIBLE
    assert res.best_achievable["K <="] <= lo + 1e-3 and res.best_achievable["G >="] >= gmax - 1e-6
    assert res.info["violation_lower_bound"] > 0 or res.info["min_violation"] > 0


def test_no_bounds_is_the_single_objective_optimum() -> None:
    p = small_planner()
    res = p.constrained(2, "G", method="colgen")
    ref = p.solve(2, weights=(1.0, 0.0), backend="dp", tol=1e-10)
    assert res.value == pytest.approx(ref.objectives["G"], rel=1e-9)
    assert len(res.mixture) == 1 and res.mixture[0].probability == 1.0
    d = res.to_dict()
    json.dumps(d)
    assert d["status"] == "optimal" and d["objectives"]["G"] == pytest.approx(res.value)
    assert res.policy is not None and res.policy.at_initial() == res.mixture[0].option_at_x0


# ------------------------------------------------------------------------------------------- Pareto
def front_checks(planner: Planner, T: int, res: Any) -> None:
    """Non-dominated vertices, achievable segments, policies reproducing their vertices, certified error."""
    om = planner.option_model(T)
    sign = np.array([1.0 if o != "K" else -1.0 for o in res.objectives])
    Z = res.points * sign  # maximisation orientation
    n = Z.shape[0]
    for i in range(n):
        for j in range(n):
            if i != j:
                assert not (Z[j] >= Z[i] - 1e-12).all(), f"vertex {i} dominated by {j}"
    for v in res.vertices:  # each vertex's policy evaluated afresh gives the vertex
        GIK, _ = planner.evaluate_choice(om, v.policy.choice)
        np.testing.assert_allclose(om.model.mu0 @ GIK, vec(v.objectives), atol=1e-8)
    for face in res.faces:  # every face is achieved by mixing its vertices (checked through the occupancy)
        idx = list(face.vertices)
        lam = np.full(len(idx), 1.0 / len(idx))
        pol = mix_policies(om, [res.vertices[i].policy.choice for i in idx], lam)
        X, _ = evaluate_randomized(om, pol.probs)
        want = sum(l_i * vec(res.vertices[i].objectives) for l_i, i in zip(lam, idx))
        np.testing.assert_allclose(om.model.mu0 @ X, want, atol=1e-7)
        w = np.array(face.weight)
        vals = Z[idx] @ w
        assert vals.max() - vals.min() <= 1e-7 * max(1.0, np.abs(Z).max())
    assert res.error <= res.tol * max(1.0, float(np.abs(Z).max())) + 1e-12
    assert res.status is Status.OPTIMAL
    for w, off in res.outer:  # the outer approximation contains every vertex
        assert (Z @ np.array(w) <= off + 1e-9).all()


@pytest.mark.parametrize("objectives", [("G", "I"), ("G", "K"), ("I", "K")])
def test_two_objective_front(objectives: tuple[str, str]) -> None:
    p = small_planner()
    res = p.pareto(2, objectives=objectives)
    front_checks(p, 2, res)
    assert res.method == "dichotomic" and len(res.vertices) >= 2
    # weight intervals partition [0, 1] from the first objective's optimum to the second's
    iv = [v.weight_interval for v in res.vertices]
    assert iv[0][1] == pytest.approx(1.0) and iv[-1][0] == pytest.approx(0.0)
    for (lo1, _), (_, hi2) in zip(iv, iv[1:]):
        assert lo1 == pytest.approx(hi2, abs=1e-12)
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
    front_checks(p, 1, res)
    res2 = p.pareto(2, ("G", "I", "K"), tol=1e-3)
    front_checks(p, 2, res2)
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


def brute_force_vectors(planner: Planner, T: int) -> np.ndarray:
    """``(G, I, K)`` of every deterministic policy, by exact linear solves on the countdown MDP."""
    om = planner.option_model(T)
    cd = countdown_mdp(om)
    g = cd["gamma"]
    R = np.stack([cd["rewards"]["G"], cd["rewards"]["I"], cd["rewards"]["F"] - cd["rewards"]["I"]], axis=1)
    active = np.flatnonzero(om.active)
    out = []
    for opts in itertools.product(range(om.n_options), repeat=active.size):
        choice = np.full(om.model.n_states, -1)
        choice[active] = opts
        rows = countdown_policy_rows(cd, choice)
        Ppi = cd["P"][rows].toarray()
        V = np.linalg.solve(np.eye(cd["n"]) - g * Ppi, R[rows])
        out.append(cd["mu0"] @ V)
    return np.array(out)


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
    planner = Planner(tiny_model(seed))
    Z = brute_force_vectors(planner, T)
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
def storm() -> Any:
    if not STORM_DIR.is_dir():
        pytest.skip(f"Storm oracle helpers not found at {STORM_DIR}")
    pytest.importorskip("stormpy")
    if str(STORM_DIR) not in sys.path:
        sys.path.insert(0, str(STORM_DIR))
    import mdp_build
    import storm_oracle

    return mdp_build, storm_oracle


class StormMT:
    """``M_T`` as Storm's sink-trick MDP: rewards ``G`` (shifted to be >= 0), ``I`` and ``K = F - I``."""

    def __init__(self, planner: Planner, T: int) -> None:
        import stormpy

        mdp_build, oracle = storm()
        self.stormpy, self.env = stormpy, oracle._env
        cd = countdown_mdp(planner.option_model(T))
        r = cd["rewards"]
        self.gamma = cd["gamma"]
        self.shift = max(0.0, -float(r["G"].min()))
        self.offset = self.shift / (1.0 - self.gamma)  # every value of the shifted G moves by this
        self.s0 = cd["s0"]
        data = {"n": cd["n"], "row_state": cd["row_state"], "P": cd["P"], "s0": cd["s0"],
                "rewards": {"G": r["G"] + self.shift, "I": r["I"], "K": r["F"] - r["I"]}}
        self.model = mdp_build.build_storm_mdp(data, gamma=self.gamma)

    def _shift(self, obj: str, v: float) -> float:
        return v + self.offset if obj == "G" else v

    def constrained(self, maximize: str, bounds: list[tuple[str, str, float]], prec: float = 1e-8) -> float | None:
        d = "min" if maximize == "K" else "max"
        cons = ", ".join(f'R{{"{o}"}}{op}{float(self._shift(o, v))!r} [ C ]' for o, op, v in bounds)
        f = f'multi(R{{"{maximize}"}}{d}=? [ C ]{", " + cons if cons else ""})'
        res = self.stormpy.model_checking(self.model, self.stormpy.parse_properties(f)[0],
                                          environment=self.env(1e-12, prec))
        if not res.is_quantitative():
            return None
        return res.get_value(self.s0) - (self.offset if maximize == "G" else 0.0)

    def pareto(self, objectives: tuple[str, ...], prec: float) -> tuple[np.ndarray, list[tuple[np.ndarray, float]]]:
        f = "multi(" + ", ".join(f'R{{"{o}"}}{"min" if o == "K" else "max"}=? [ C ]' for o in objectives) + ")"
        res = self.stormpy.model_checking(self.model, self.stormpy.parse_properties(f)[0],
                                          environment=self.env(1e-10, prec))
        shift = np.array([self.offset if o == "G" else 0.0 for o in objectives])
        pts = np.array(res.get_under_approximation().vertices) - shift
        halfspaces = [(np.array(h.normal_vector), h.offset - float(np.array(h.normal_vector) @ shift))
                      for h in res.get_over_approximation().halfspaces]
        return pts, halfspaces  # points in the objectives' own units; n . z <= offset over the achievable set


def check_against_storm(planner: Planner, T: int, queries: list[tuple[str, list[tuple[str, str, float]]]]) -> None:
    sm = StormMT(planner, T)
    for maximize, bounds in queries:
        want = sm.constrained(maximize, bounds)
        got = planner.constrained(T, maximize, bounds, method="colgen", tol=1e-8)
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
    gmax = p.constrained(T, "G", method="colgen").value
    check_against_storm(p, T, [
        ("G", [("K", "<=", lo + 0.3 * (hi - lo))]),
        ("G", [("K", "<=", lo + 0.8 * (hi - lo))]),
        ("K", [("G", ">=", gmax - 0.2)]),
        ("I", [("G", ">=", gmax - 0.1), ("K", "<=", hi)]),
        ("G", [("K", "<=", lo - 0.5)]),  # infeasible
    ])


def check_pareto_against_storm(planner: Planner, T: int, objectives: tuple[str, str], prec: float) -> None:
    sm = StormMT(planner, T)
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
    eps = prec * max(scale, float(np.abs(pts).max()) + sm.offset) + ours.error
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
def test_paper_lp_and_colgen_agree() -> None:
    p = paper_planner()
    lp = p.constrained(2, "G", [("K", "<=", 75.0)], method="lp")
    cg = p.constrained(2, "G", [("K", "<=", 75.0)], method="colgen")
    assert lp.status is Status.OPTIMAL and cg.status is Status.OPTIMAL
    assert abs(lp.info["lp_value"] - cg.value) <= 1e-6 * abs(cg.value)
    assert abs(lp.value - cg.value) <= 1e-6 * abs(lp.value)
    np.testing.assert_allclose(evaluate_mixture(p, 2, cg)[2], 75.0, atol=1e-7)


@pytest.mark.slow
def test_paper_front() -> None:
    p = paper_planner()
    res = p.pareto(4, ("G", "I"))
    front_checks(p, 4, res)
    assert len(res.vertices) > 50
    grid = p.weight_grid(4)
    for pt in grid.points:
        w = np.array([pt.w_G, pt.w_I])
        assert w @ [pt.objectives["G"], pt.objectives["I"]] == pytest.approx((res.points @ w).max(),
                                                                             abs=res.error + 1e-7)
