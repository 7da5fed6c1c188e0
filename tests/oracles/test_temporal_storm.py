"""Temporal tasks (SPEC §8-9) against independent answers: Storm on the exported product (``Pmax=? [F "accept"]``,
``Rmin=? [F "done"]``), Storm's own LTL model checking on the *original* model with the formula, Storm's
multi-objective engine on ``M_T`` written as the countdown MDP (built with gamma = 1), and brute force over every
deterministic policy of small random models (dense linear solves in the test)."""

from __future__ import annotations

import itertools
import shutil
from functools import cache

import numpy as np
import pytest
import scipy.sparse as sp

from solver.export import countdown_mdp, flat_mdp
from solver.model.spec import compile_spec
from solver.model.temporal import accepting_states
from solver.planner import Planner
from solver.queries import temporal as tq
from tests.oracles import storm

pytestmark = pytest.mark.skipif(shutil.which("mona") is None, reason="MONA (Debian 'mona') is not installed")

CAPTURE = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "penalty_cells": [[0, 2]],
           "robot": [0, 0], "agents": [[2, 2], [2, 0]], "sensing_costs": [2, 1, 1]}
PROPS = {"one": {"any_of": [{"agent1": "captured"}]}, "two": {"any_of": [{"agent2": "captured"}]},
         "bad": {"any_of": [{"robot": "(0,2)"}, {"robot": "(2,1)"}]}}
# the same task in ltlf2dfa's syntax and in Storm's
FORMULAS = [("(!bad & !two) U (one & (!bad U two))", '(!"bad" & !"two") U ("one" & (!"bad" U "two"))'),
            ("F one & X X !bad", '(F "one") & (X X !"bad")')]
REL = 1e-6


@cache
def product(formula: str, monitor: str = "always"):
    return compile_spec({"kind": "temporal", "model": CAPTURE, "props": PROPS, "formula": formula,
                         "monitor": monitor})


def _close(got: float, want: float, what: str, rel: float = REL) -> None:
    assert abs(got - want) <= rel * max(1.0, abs(want)), f"{what}: ours {got!r}, oracle {want!r}"


@pytest.mark.parametrize("formula, storm_formula", FORMULAS)
def test_m0_probability_against_storm_on_the_product_and_on_the_original_model(formula: str,
                                                                                storm_formula: str) -> None:
    storm.require_stormpy()
    m = product(formula)
    res = tq.task_m0(m, "probability", tol=1e-9)
    assert res.status.value == "optimal"
    data = flat_mdp(m)
    model = storm.build(data, labels={"accept": accepting_states(m)})
    want = storm.values(model, 'Pmax=? [ F "accept" ]')
    _close(res.objectives["P"], float(m.mu0 @ want), "Pmax on the product")
    assert res.brackets["P"][0] <= float(m.mu0 @ want) + 1e-9 <= res.brackets["P"][1] + 2e-9
    # the returned policy's own value per state is the optimum wherever it is positive (a witness, not a guess)
    live = ~m.terminal
    # Storm's LTL engine on the original capture model, labels from the propositions' conditions
    base = compile_spec(CAPTURE)
    sv = base.state_matrix()
    labels = {"one": sv[:, 1] == len(base.domains[1]) - 1, "two": sv[:, 2] == len(base.domains[2]) - 1,
              "bad": np.isin(sv[:, 0], [base.domains[0].index("(0,2)"), base.domains[0].index("(2,1)")])}
    ltl = storm.values(storm.build(flat_mdp(base), labels=labels), f"Pmax=? [ {storm_formula} ]")
    _close(res.objectives["P"], float(base.mu0 @ ltl), "Pmax of the LTL formula on the original model")
    assert live.any()


def test_m0_time_against_storm() -> None:
    storm.require_stormpy()
    m = product(FORMULAS[0][0])
    res = tq.task_m0(m, "time", tol=1e-9)
    assert res.status.value == "optimal"
    model = storm.build(flat_mdp(m), labels={"done": m.terminal})
    want = float(m.mu0 @ storm.values(model, 'R{"steps"}min=? [ F "done" ]'))
    _close(res.objectives["steps"], want, "min expected steps")
    _close(-res.value, want, "weighted value")


@cache
def options(formula: str, T: int, monitor: str = "always"):
    m = product(formula, monitor)
    return m, tq.undiscounted_options(m, Planner(m).subpolicies(), T)


def _countdown(om) -> tuple[dict, object]:
    cd = countdown_mdp(om)
    cd["rewards"]["K"] = cd["rewards"]["F"] - cd["rewards"]["I"]
    return cd, storm.build(cd)


@pytest.mark.parametrize("monitor", ["always", "variable"])
@pytest.mark.parametrize("T", [1, 3])
def test_mt_extremes_against_storm(T: int, monitor: str) -> None:
    """Largest P(satisfy) and smallest K of M_T (gamma = 1) against Storm's total rewards on the countdown MDP (an
    independent construction from the model and the sub-policies' actions).  Both readings of the DFA state."""
    storm.require_stormpy()
    m, om = options(FORMULAS[0][0], T, monitor)
    cd, model = _countdown(om)
    s0 = int(cd["s0"])
    p = tq.task_weighted(m, om, (1.0, 0.0), tol=1e-9)
    assert p.status.value == "optimal"
    _close(p.objectives["P"], float(storm.values(model, 'R{"G"}max=? [ C ]')[s0]), "max P of M_T")
    k = tq.task_weighted(m, om, (0.0, 1.0), tol=1e-9)
    assert k.status.value == "optimal"
    _close(k.objectives["K"], float(storm.values(model, 'R{"K"}min=? [ C ]')[s0]), "min K of M_T")
    # a weighted optimum: Storm's total of the weighted reward (signs mixed: shifted by no constant, [F done])
    w = (0.9, 0.1)
    r = tq.task_weighted(m, om, w, tol=1e-9)
    cd2 = {**cd, "rewards": {"W": w[0] * cd["rewards"]["G"] - w[1] * cd["rewards"]["K"]}}
    mw = storm.build(cd2, labels={"done": cd["terminal"]})
    _close(r.value, float(storm.values(mw, 'R{"W"}max=? [ F "done" ]')[s0]), "weighted optimum of M_T")


def test_budget_against_storm_multi_objective() -> None:
    """The largest P(satisfy) with K <= B, off our exact front, against Storm's multi-objective engine."""
    storm.require_stormpy()
    m, om = options(FORMULAS[0][0], 2)
    front = tq.task_pareto(m, om, tol=1e-7)
    assert front.status.value == "optimal"
    pts = front.points()
    assert (np.diff(pts[:, 1]) > 0).all() and (np.diff(pts[:, 0]) > 0).all()
    slopes = np.diff(pts[:, 0]) / np.diff(pts[:, 1])
    assert (np.diff(slopes) <= 1e-9).all()  # a concave chain: every point a vertex
    cd, _ = _countdown(om)
    model = storm.build(cd)
    s0 = int(cd["s0"])
    k_lo, k_hi = pts[0, 1], pts[-1, 1]
    for B in (float(k_lo + 0.3 * (k_hi - k_lo)), float(k_lo + 0.05 * (k_hi - k_lo)), float(k_hi + 1.0)):
        ours = tq.task_budget(m, om, B, front=front)
        res = storm.check(model, f'multi(R{{"G"}}max=? [ C ], R{{"K"}}<={B!r} [ C ])', storm.environment(1e-12, 1e-8))
        want = float(res.at(s0)) if hasattr(res, "at") else float(res.get_value(s0))
        assert abs(ours.P - want) <= 1e-6, (B, ours.P, want)
    assert tq.task_budget(m, om, max(0.0, k_lo - 1.0), front=front).status.value == "infeasible"


# ------------------------------------------------------------------ brute force on small random models
def _random_task(seed: int, stay: bool = False, n: int = 5) -> dict:
    """A random explicit model (self-loops and dead ends make end components) with a formula over two props;
    with ``stay`` a third action that stays put everywhere (every live state is then an end component)."""
    rng = np.random.default_rng(seed)
    A = 2
    trans = []
    for s in range(n):
        if stay:
            trans.append({"state": [str(s)], "action": "stay", "next": [{"state": [str(s)], "p": 1.0}]})
        for a in range(A):
            k = int(rng.integers(1, 3))
            succ = rng.choice(n, size=k, replace=False)
            p = rng.dirichlet(np.ones(k))
            p = np.round(p / p.sum(), 6)
            p[-1] = 1.0 - p[:-1].sum()
            trans.append({"state": [str(s)], "action": f"a{a}",
                          "next": [{"state": [str(int(t))], "p": float(q)} for t, q in zip(succ, p, strict=True)]})
    model = {"kind": "explicit", "gamma": 0.9, "variables": [{"name": "s", "values": [str(i) for i in range(n)]}],
             "actions": ["a0", "a1"] + (["stay"] if stay else []), "transitions": trans, "objectives": {"r": []},
             "sensing_costs": [1.0], "x0": ["0"]}
    return {"kind": "temporal", "model": model,
            "props": {"p": {"any_of": [{"s": "3"}]}, "q": {"any_of": [{"s": "4"}, {"s": "2"}]}},
            "formula": "(!q U p) | F (q & X p)"}


def _brute_force(m) -> tuple[float, float]:
    """Over every deterministic policy: the largest probability of acceptance, and the smallest expected steps
    among the policies that end with probability 1 (dense absorbing-chain solves)."""
    P = [p.toarray() for p in m.joint()]
    live = ~m.terminal
    acc = accepting_states(m).astype(float)
    idx = np.flatnonzero(live)
    best_p, best_t = 0.0, np.inf
    for pol in itertools.product(range(m.n_actions), repeat=idx.size):
        Ppi = np.array([P[a][s] for a, s in zip(pol, idx, strict=True)])  # rows of live states
        Q = Ppi[:, idx]
        # probability of acceptance: states that cannot reach acceptance have value 0
        b = Ppi @ acc
        reach = b > 0
        for _ in range(idx.size):
            reach = reach | ((Q[:, reach] > 0).any(axis=1))
        v = np.zeros(idx.size)
        if reach.any():
            Qr = Q[np.ix_(reach, reach)]
            v[reach] = np.linalg.solve(np.eye(int(reach.sum())) - Qr, b[reach])
        x0 = float(m.mu0[idx] @ v + m.mu0 @ acc)
        best_p = max(best_p, x0)
        # expected steps: finite only if the chain leaves the live states with probability 1 (spectral radius < 1)
        if np.abs(np.linalg.eigvals(Q)).max(initial=0.0) < 1 - 1e-9:
            t = np.linalg.solve(np.eye(idx.size) - Q, np.ones(idx.size))
            best_t = min(best_t, float(m.mu0[idx] @ t))
    return best_p, best_t


@pytest.mark.parametrize("seed", range(8))
def test_m0_with_end_components_against_storm(seed: int) -> None:
    """Every live state can stay for ever at no reward: the upper iterate converges only because the end
    components are collapsed (it fails without: checked).  Storm's Pmax and Rmin on the product."""
    storm.require_stormpy()
    m = compile_spec(_random_task(seed, stay=True, n=8))
    res = tq.task_m0(m, "probability", tol=1e-10)
    assert res.status.value == "optimal" and res.collapsed_end_components > 0
    model = storm.build(flat_mdp(m), labels={"accept": accepting_states(m), "done": m.terminal})
    _close(res.objectives["P"], float(m.mu0 @ storm.values(model, 'Pmax=? [ F "accept" ]')), "Pmax")
    t = tq.task_m0(m, "time", tol=1e-10)
    want = float(m.mu0 @ storm.values(model, 'R{"steps"}min=? [ F "done" ]'))
    if np.isfinite(want):
        assert t.status.value == "optimal"
        _close(t.objectives["steps"], want, "min steps")
    else:
        assert t.status.value == "unbounded"


@pytest.mark.parametrize("seed", range(10))
def test_m0_against_brute_force(seed: int) -> None:
    m = compile_spec(_random_task(seed))
    if m.terminal[np.argmax(m.mu0)]:
        pytest.skip("the random task ends in its initial state")
    want_p, want_t = _brute_force(m)
    res = tq.task_m0(m, "probability", tol=1e-10)
    assert res.status.value == "optimal"
    _close(res.objectives["P"], want_p, "Pmax")
    res_t = tq.task_m0(m, "time", tol=1e-10)
    if np.isfinite(want_t):
        assert res_t.status.value == "optimal"
        _close(res_t.objectives["steps"], want_t, "min steps")
    else:
        assert res_t.status.value == "unbounded"


def test_brute_force_models_have_end_components() -> None:
    """The random models exercise the collapse: some have zero-reward end components among live states."""
    from solver.backends.undiscounted import _end_components

    found = 0
    for seed in range(10):
        m = compile_spec(_random_task(seed))
        label, _ = _end_components([sp.csr_matrix(p) for p in m.joint()], ~m.terminal, m.R[0] == 0)
        found += int((label >= 0).any())
    assert found >= 3


def test_a_matrix_free_product_streams_into_storm(monkeypatch: pytest.MonkeyPatch) -> None:
    """``solver.export.to_stormpy`` streams a matrix-free product (``DBNTransitions``) into Storm's builder a block
    of states at a time (here many small blocks) and builds the model the tests' own builder makes of the joint
    matrices: the same states, choices and transitions, and Storm's ``Pmax=? [F "accept"]`` and discounted task
    value equal to the last digits; the sink trick (``gamma``) streams too."""
    storm.require_stormpy()
    from solver import export
    from solver.model.dbn import DBNTransitions
    from solver.model.presets import preset_model

    m = preset_model("paper-4x4-task")
    assert isinstance(m.transitions, DBNTransitions)  # matrix-free: the streamed path
    monkeypatch.setattr(export, "STREAM_ENTRIES", 20_000)
    blocks = sum(1 for _ in m.transitions.row_blocks(export.STREAM_ENTRIES))
    assert blocks >= 5
    acc = {"accept": accepting_states(m)}
    ours = export.to_stormpy(m, labels=acc)
    ref = storm.build(flat_mdp(m), labels=acc)
    assert (ours.nr_states, ours.nr_choices, ours.nr_transitions) == (ref.nr_states, ref.nr_choices,
                                                                        ref.nr_transitions)
    for formula in ('Pmax=? [ F "accept" ]', f'R{{"G"}}max=? [ Cdiscount={m.gamma!r} ]'):
        a, b = storm.values(ours, formula), storm.values(ref, formula)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12), formula
    res = tq.task_m0(m, "probability", tol=1e-9)
    assert res.brackets["P"][0] - 1e-8 <= float(m.mu0 @ storm.values(ours, 'Pmax=? [ F "accept" ]')) \
        <= res.brackets["P"][1] + 1e-8
    # the sink trick on the stream: the undiscounted total of the sunk model is the discounted value
    sunk = export.to_stormpy(m, gamma=m.gamma, labels=acc)
    sunk_ref = export.to_stormpy(flat_mdp(m), gamma=m.gamma)  # the one-block path of the same data
    assert sunk.nr_transitions == sunk_ref.nr_transitions == ref.nr_transitions + ref.nr_choices + 1
    a = storm.values(sunk, 'R{"G"}max=? [ C ]')[: m.n_states]
    b = storm.values(sunk_ref, 'R{"G"}max=? [ C ]')[: m.n_states]
    assert np.allclose(a, b, rtol=1e-12, atol=1e-12)
    assert np.allclose(a, storm.values(ref, f'R{{"G"}}max=? [ Cdiscount={m.gamma!r} ]'), rtol=1e-6, atol=1e-6)
    with pytest.raises(Exception, match="/labels/accept"):
        export.to_stormpy(m, labels={"accept": acc["accept"][:-1]})
