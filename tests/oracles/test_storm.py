"""Storm (through stormpy) as an independent oracle for ``M_0``, ``M_k`` and ``M_T``, and the export formats.

Known answers come from Storm on models written by ``solver.export`` -- ``M_T`` as the countdown MDP, built
from the compiled model and the sub-policies' actions only -- never from the code under test.  Tests that call
Storm skip only when ``stormpy`` cannot be imported (``tests/oracles/storm.py``); the random-model properties
that need no Storm (LP = DP, Lemma 1, monotone in ``T``) are in ``tests/solver/test_properties.py``.
"""

from __future__ import annotations

import subprocess
import sys
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver import AttentionResult, Planner
from solver.attention.abstraction import attentional_mdp
from solver.export import (
    abstract_mdp,
    countdown_mdp,
    countdown_policy_rows,
    flat_mdp,
    to_prism_explicit,
    to_stormpy,
)
from tests.known_models import capture_model
from tests.oracles import storm
from tests.oracles.reference import evaluate_rows, q_values
from tests.random_models import random_factored_model

storm_discounted = storm.discounted

WEIGHTS = (0.7, 0.3)
REL = 1e-6  # SPEC §7
CONVENTIONS = ("decision-full", "paper-formula")
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)


def assert_close(got: Any, want: Any, what: str, rel: float = REL) -> None:
    """``|got - want| <= rel * max(1, |want|)`` element-wise, scaled by the largest ``|want|`` for vectors."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    scale = max(1.0, float(np.abs(want).max(initial=0.0)))
    err = float(np.abs(got - want).max(initial=0.0))
    assert err <= rel * scale, f"{what}: max |ours - oracle| = {err:.3e} > {rel:.0e} * {scale:.6g}"


@cache
def planner(name: str, slip: str = "lateral", convention: str = "decision-full") -> Planner:
    return Planner(capture_model(name, slip), convention=convention)


@cache
def solved(name: str, convention: str, T: int, backend: str) -> AttentionResult:
    return planner(name, "lateral", convention).solve(T, WEIGHTS, backend=backend)


@cache
def countdown(name: str, convention: str, T: int) -> dict[str, Any]:
    """The countdown MDP with the weighted reward ``w = 0.7 G + 0.3 I``, and Storm's optimal value of it."""
    cd = countdown_mdp(planner(name, "lateral", convention).option_model(T))
    cd["rewards"]["w"] = WEIGHTS[0] * cd["rewards"]["G"] + WEIGHTS[1] * cd["rewards"]["I"]
    cd["storm_w"] = storm_discounted(cd, "w", cd["gamma"])
    return cd


def greedy_gap(cd: dict[str, Any], choice: np.ndarray, V: np.ndarray) -> float:
    """Largest loss of our option choice against the best one at a decision state, under Storm's values."""
    Q = q_values(cd, cd["rewards"]["w"], cd["gamma"], V)
    nA, n_opt = cd["n_decide"], cd["n_options"]
    Qd = Q[: nA * n_opt].reshape(nA, n_opt)
    x = np.flatnonzero(cd["decision_state"] < nA)  # decision states in flat order == d order
    ours = Qd[np.arange(nA), choice[x]]
    return float((Qd.max(axis=1) - ours).max(initial=0.0))


# --------------------------------------------------------------------------------------------- M_0
@pytest.mark.parametrize("name,slip", [("paper-4x4", "lateral"), ("paper-4x4", "diagonal"),
                                       ("3x3", "lateral"), ("3x3", "diagonal")])
def test_m0_matches_storm(name: str, slip: str) -> None:
    model = capture_model(name, slip)
    fm = flat_mdp(model)
    V = storm_discounted(fm, "G", model.gamma)
    res = planner(name, slip).m0()
    assert res.status.ok, res.status
    assert_close(res.objectives["G"], V[fm["s0"]], f"M_0 task value at x0 ({name}, {slip})")
    assert_close(res.V, V, f"M_0 task value per state ({name}, {slip})")
    # Our policy is greedy with respect to Storm's value function (optimal to the tolerance).
    Q = q_values(fm, fm["rewards"]["G"], model.gamma, V).reshape(model.n_states, model.n_actions)
    gap = Q.max(axis=1) - Q[np.arange(model.n_states), res.policy.action]
    assert gap.max() <= REL * max(1.0, np.abs(V).max()), f"M_0 policy loses {gap.max():.3e} somewhere"


# --------------------------------------------------------------------------------------------- M_k
@pytest.mark.parametrize("name", ["paper-4x4", "3x3"])
@pytest.mark.parametrize("k", [0, 1])
def test_attentional_mdp_values_match_storm(name: str, k: int) -> None:
    model = capture_model(name)
    ab = attentional_mdp(model, k)
    data = abstract_mdp(ab)
    V = storm_discounted(data, "G", model.gamma)
    sub = planner(name).subpolicies()[k]
    assert_close(sub.value_of_y, V, f"M_{k + 1} optimal value per abstract state ({name})")
    Q = q_values(data, data["rewards"]["G"], model.gamma, V).reshape(ab.n_states, model.n_actions)
    gap = Q.max(axis=1) - Q[np.arange(ab.n_states), sub.action_of_y]
    assert gap.max() <= REL * max(1.0, np.abs(V).max()), f"pi_{k + 1} loses {gap.max():.3e} in M_{k + 1}"


# --------------------------------------------------------------------------------------------- M_T
M_T_CASES = ([("3x3", c, T, b) for c in CONVENTIONS for T in (1, 2, 3, 4) for b in ("dp", "lp")]
             + [("paper-4x4", c, T, "dp") for c in CONVENTIONS for T in (1, 2, 3, 4)])


@pytest.mark.parametrize("name,convention,T,backend", M_T_CASES)
def test_weighted_m_t_matches_storm_countdown(name: str, convention: str, T: int, backend: str) -> None:
    cd = countdown(name, convention, T)
    res = solved(name, convention, T, backend)
    assert res.status.ok, f"{res.status} {res.bound}"
    V = cd["storm_w"]
    assert_close(res.objectives["weighted"], V[cd["s0"]], f"weighted Vhat_{T} at x0 ({name}, {convention})")
    assert_close(res.values[:, 3], np.where(res.policy.choice >= 0, V[cd["decision_state"]], 0.0),
                 f"weighted Vhat_{T} per state ({name}, {convention}, {backend})")
    gap = greedy_gap(cd, res.policy.choice, V)
    assert gap <= REL * max(1.0, np.abs(V).max()), f"our M_{T} policy loses {gap:.3e} under Storm's values"


@pytest.mark.parametrize("name,convention,T,backend", M_T_CASES)
def test_policy_components_in_countdown(name: str, convention: str, T: int, backend: str) -> None:
    """G, I and K = F - I of the returned policy, evaluated by a linear solve on the countdown chain."""
    cd = countdown(name, convention, T)
    res = solved(name, convention, T, backend)
    rows = countdown_policy_rows(cd, res.policy.choice)
    X, bound = evaluate_rows(cd, rows, ["G", "I", "F"], cd["gamma"])
    assert bound <= 1e-8, f"countdown policy evaluation not converged (bound {bound:.2e})"
    G, I, K = X[:, 0], X[:, 1], X[:, 2] - X[:, 1]
    s0 = cd["s0"]
    for key, ref in (("G", G), ("I", I), ("K", K)):
        assert_close(res.objectives[key], ref[s0], f"{key} at x0 ({name}, {convention}, T={T}, {backend})")
    ds = cd["decision_state"]
    for j, ref in enumerate((G, I, K)):
        assert_close(res.values[:, j], ref[ds], f"{'GIK'[j]} per state ({name}, {convention}, T={T})")
    assert_close(res.objectives["weighted"], WEIGHTS[0] * G[s0] + WEIGHTS[1] * I[s0], "weighted = w . (G, I)")


def test_countdown_layout() -> None:
    """Countdown MDP layout: state/row counts, grouping, stochastic rows, zero-reward absorbing state."""
    for T in (1, 3):
        for conv in CONVENTIONS:
            om = planner("3x3", "lateral", conv).option_model(T)
            cd = countdown_mdp(om)
            model = om.model
            nA, m = int((~model.terminal).sum()), len(om.subpolicies)
            assert cd["n_decide"] == nA and cd["n_options"] == m * T
            assert cd["n"] == nA * (1 + m * (T - 1)) + 1
            assert cd["P"].shape == (nA * m * T + nA * m * (T - 1) + 1, cd["n"])
            assert np.all(np.diff(cd["row_state"]) >= 0)
            np.testing.assert_allclose(np.asarray(cd["P"].sum(axis=1)).ravel(), 1.0, atol=1e-12)
            last = cd["n"] - 1
            assert cd["P"][-1, last] == 1.0 and all(r[-1] == 0.0 for r in cd["rewards"].values())
            I_dec = cd["rewards"]["I"][: nA * m * T]
            assert (I_dec == 0).all() if conv == "decision-full" else (I_dec > 0).any()
            assert np.allclose(cd["rewards"]["F"][:-1], model.full_cost)


def test_factored_only_model_matches_storm() -> None:
    """A capture model kept as the matrix-free DBN operator (no joint matrices) vs Storm on the joint export."""
    factored = capture_model("3x3", "lateral", "factored")
    joint = capture_model("3x3", "lateral", "joint")
    assert type(factored.transitions).__name__ == "DBNTransitions"
    fm = flat_mdp(joint)
    V0 = storm_discounted(fm, "G", joint.gamma)
    for conv in CONVENTIONS:
        p, pj = Planner(factored, convention=conv), Planner(joint, convention=conv)
        m0 = p.m0()
        assert m0.status.ok, m0.status
        assert_close(m0.V, V0, "M_0 of the factored-only model per state")
        for k, sub in enumerate(p.subpolicies()):
            Vk = storm_discounted(abstract_mdp(attentional_mdp(joint, k)), "G", joint.gamma)
            assert_close(sub.value_of_y, Vk, f"M_{k + 1} of the factored-only model")
        for T in (1, 2, 3):
            cd = countdown_mdp(pj.option_model(T))
            cd["rewards"]["w"] = WEIGHTS[0] * cd["rewards"]["G"] + WEIGHTS[1] * cd["rewards"]["I"]
            V = storm_discounted(cd, "w", joint.gamma)
            res = p.solve(T, WEIGHTS, backend="dp")
            assert res.status.ok, res.status
            assert_close(res.values[:, 3], np.where(joint.terminal, 0.0, V[cd["decision_state"]]),
                         f"Vhat_{T} of the factored-only model ({conv})")
            rows = countdown_policy_rows(cd, res.policy.choice)
            X, _ = evaluate_rows(cd, rows, ["G", "I", "F"], joint.gamma)
            s0 = cd["s0"]
            assert_close([res.objectives[k] for k in "GIK"], [X[s0, 0], X[s0, 1], X[s0, 2] - X[s0, 1]],
                         f"G, I, K of the factored-only model's T={T} policy ({conv})")


# -------------------------------------------------------------------------------- random models
@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=SEEDS)
def test_storm_agrees_with_dp_on_random_models(seed: int) -> None:
    model = random_factored_model(np.random.default_rng(seed))
    for conv in CONVENTIONS:
        p = Planner(model, convention=conv)
        for k, sub in enumerate(p.subpolicies()):
            V = storm_discounted(abstract_mdp(sub.abstraction), "G", model.gamma)
            assert_close(sub.value_of_y, V, f"M_{k + 1} value per abstract state")
        for T in (1, 2, 3):
            cd = countdown_mdp(p.option_model(T))
            cd["rewards"]["w"] = WEIGHTS[0] * cd["rewards"]["G"] + WEIGHTS[1] * cd["rewards"]["I"]
            V = storm_discounted(cd, "w", model.gamma)
            res = p.solve(T, WEIGHTS, backend="dp")
            assert_close(res.values[:, 3], np.where(model.terminal, 0.0, V[cd["decision_state"]]),
                         f"Vhat_{T} per state vs Storm ({conv})")
            X, bound = evaluate_rows(cd, countdown_policy_rows(cd, res.policy.choice), ["G", "I", "F"],
                                     model.gamma)
            ds = cd["decision_state"]
            assert_close(res.values[:, :3], np.column_stack([X[ds, 0], X[ds, 1], X[ds, 2] - X[ds, 1]]),
                         f"G, I, K of the T={T} policy ({conv})")


# ------------------------------------------------------------------------------ explicit files
def _explicit_values(paths: dict[str, Any], objective: str, formula: str) -> np.ndarray:
    stormpy = storm.require_stormpy()
    M = stormpy.build_model_from_explicit(paths["tra"], paths["lab"],
                                          transition_rewards=paths["transrew"][objective])
    return storm.values(M, formula)


def test_explicit_round_trip_flat(tmp_path: Path) -> None:
    model = capture_model("3x3")
    fm = flat_mdp(model)
    g = model.gamma
    paths = to_prism_explicit(model, tmp_path, "m0")
    assert set(paths["transrew"]) == {"task", "G"}
    for obj in ("task", "G"):
        V_file = _explicit_values(paths, obj, f"Rmax=? [ Cdiscount={g!r} ]") - paths["shift"][obj] / (1 - g)
        V_mem = storm_discounted(fm, obj, g)
        assert_close(V_file, V_mem, f"M_0 {obj}: explicit files vs in-memory model", rel=1e-8)
    M = storm.require_stormpy().build_model_from_explicit(paths["tra"], paths["lab"])
    assert list(M.initial_states) == [fm["s0"]]
    assert sorted(M.labeling.get_states("terminal")) == np.flatnonzero(model.terminal).tolist()


def test_explicit_round_trip_countdown_with_sink(tmp_path: Path) -> None:
    """M_T (T=2) via files, both as is (Cdiscount) and with the sink trick (undiscounted total reward)."""
    cd = dict(countdown("3x3", "decision-full", 2))
    g = cd["gamma"]
    for sink in (False, True):
        paths = to_prism_explicit(cd, tmp_path, f"mt_{sink}", gamma=g if sink else None)
        formula = "Rmax=? [ C ]" if sink else f"Rmax=? [ Cdiscount={g!r} ]"
        V = _explicit_values(paths, "w", formula)[: cd["n"]] - paths["shift"]["w"] / (1 - g)
        assert_close(V, cd["storm_w"], f"countdown w: explicit files (sink={sink}) vs in-memory", rel=1e-8)
        # The in-memory sink model answers the same undiscounted query (Storm's total reward needs r >= 0).
        if sink:
            c = paths["shift"]["w"]
            shifted = dict(cd, rewards={"w": cd["rewards"]["w"] + c})
            V_mem = storm.values(to_stormpy(shifted, gamma=g), 'R{"w"}max=? [ C ]')[: cd["n"]] - c / (1 - g)
            assert_close(V_mem, cd["storm_w"], "countdown w: in-memory sink model vs Cdiscount", rel=1e-8)


def test_explicit_round_trip_option_model_and_abstraction(tmp_path: Path) -> None:
    """``to_prism_explicit`` takes an ``OptionModel`` (written as its countdown) and an ``AttentionalMDP``."""
    p = planner("3x3", "lateral", "paper-formula")
    om = p.option_model(3)
    paths = to_prism_explicit(om, tmp_path, "mt")
    assert set(paths["transrew"]) == {"G", "I", "F"}
    cd = countdown_mdp(om)
    g = cd["gamma"]
    for obj in ("G", "I"):
        V = _explicit_values(paths, obj, f"Rmax=? [ Cdiscount={g!r} ]") - paths["shift"][obj] / (1 - g)
        assert_close(V, storm_discounted(cd, obj, g), f"countdown {obj}: files vs in-memory", rel=1e-8)
    ab = p.subpolicies()[1].abstraction
    paths = to_prism_explicit(ab, tmp_path, "mk")
    V = _explicit_values(paths, "G", f"Rmax=? [ Cdiscount={g!r} ]") - paths["shift"]["G"] / (1 - g)
    assert_close(V, p.subpolicies()[1].value_of_y, "M_2 from files vs our sub-policy value")


def test_explicit_file_contents(tmp_path: Path) -> None:
    """Both dialects: headers, labels, transitions and rewards read back equal the MDP data."""
    model = capture_model("3x3")
    fm = flat_mdp(model)
    coo = fm["P"].tocoo()
    for dialect in ("storm", "prism"):
        paths = to_prism_explicit(model, tmp_path / dialect, "m0", dialect=dialect)
        first = paths["tra"].read_text().splitlines()[0]
        assert first == ("mdp" if dialect == "storm" else f"{fm['n']} {fm['P'].shape[0]} {fm['P'].nnz}")
        tra = np.loadtxt(paths["tra"], skiprows=1)
        np.testing.assert_array_equal(tra[:, 0], fm["row_state"][coo.row])
        np.testing.assert_array_equal(tra[:, 0] * model.n_actions + tra[:, 1], coo.row)
        np.testing.assert_array_equal(tra[:, 2], coo.col)
        np.testing.assert_array_equal(tra[:, 3], coo.data)  # %.17g round-trips exactly
        rew = np.loadtxt(paths["transrew"]["task"], skiprows=0 if dialect == "storm" else 1)
        rows = (rew[:, 0] * model.n_actions + rew[:, 1]).astype(int)
        np.testing.assert_allclose(rew[:, 3] - paths["shift"]["task"], fm["rewards"]["task"][rows],
                                   rtol=0, atol=1e-12)
        lab = paths["lab"].read_text()
        if dialect == "storm":
            assert lab.startswith("#DECLARATION\ninit terminal\n#END\n") and f"\n{fm['s0']} init\n" in lab
        else:
            assert lab.startswith('0="init" 1="terminal"\n') and f"\n{fm['s0']}: 0\n" in lab
            assert paths["shift"]["task"] == 0.0  # PRISM takes negative rewards as they are


def test_export_does_not_import_stormpy() -> None:
    code = "import sys, solver.export; assert 'stormpy' not in sys.modules, 'stormpy imported at import time'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_to_stormpy_matches_the_reference_builder() -> None:
    """``solver.export.to_stormpy`` (with and without the sink trick) builds the model the tests' own builder does."""
    cd = countdown("3x3", "paper-formula", 2)
    g = cd["gamma"]
    data = {k: cd[k] for k in ("n", "row_state", "P", "s0")}
    data["rewards"] = {"G": cd["rewards"]["G"] - min(0.0, float(cd["rewards"]["G"].min()))}
    for gamma, formula in ((None, f'R{{"G"}}max=? [ Cdiscount={g!r} ]'), (g, 'R{"G"}max=? [ C ]')):
        ours = storm.values(to_stormpy(data, gamma=gamma), formula)[: cd["n"]]
        ref = storm.values(storm.build(data, gamma=gamma), formula)[: cd["n"]]
        assert_close(ours, ref, f"to_stormpy vs the reference builder (gamma={gamma})", rel=1e-9)
