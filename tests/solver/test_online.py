"""The online planner (``solver.queries.online``) and the joint-free model it samples (``solver.model.factored``).

Oracles: the compiled model of the same spec (``compile_spec``: the DBN expanded to joint CSR rows by
``solver.model.dbn``, rewards broadcast over the state grid) for the sampler and the reward terms; the offline
solver's exact ``M_T`` (DP, certified) for the option the online planner converges to and for the values a
one-option controller must reproduce in expectation.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chisquare

from solver import Planner
from solver.common.errors import InvalidModelError, InvalidOptionError
from solver.model.presets import preset_spec
from solver.model.spec import compile_spec, factored_model
from solver.queries.controller import Controller
from solver.queries.online import OnlinePlanner
from solver.queries.simulate import simulate
from tests.controller_driver import drive_factored
from tests.random_models import random_factored_spec


def _models(seed: int, **changes):
    spec = {**random_factored_spec(seed), **changes}
    return compile_spec(spec), factored_model(spec)


# ---------------------------------------------------------------------------------------------- the sampler
@pytest.mark.parametrize("seed", [0, 3, 4, 7])
def test_sampler_matches_the_cpt_product(seed):
    """Next-state frequencies of the ancestral sampler against the joint row of the compiled DBN (chi-square,
    fixed seeds), from states drawn at random, terminal ones included (they must stay put)."""
    cm, fm = _models(seed)
    rng = np.random.default_rng(seed)
    N = 20000
    P = cm.joint()
    for _ in range(3):
        s = int(rng.integers(cm.n_states))
        a = int(rng.integers(cm.n_actions))
        x = np.array(np.unravel_index(s, cm.shape))
        nxt = fm.sample(np.repeat(x[None], N, axis=0), np.full(N, a), np.random.default_rng(1000 + s))
        flat = np.ravel_multi_index(nxt.T, cm.shape)
        counts = np.bincount(flat, minlength=cm.n_states)
        p = np.asarray(P[a][s].todense()).ravel()
        assert counts[p == 0].sum() == 0, "a successor of probability 0 was drawn"
        if cm.terminal[s]:
            assert counts[s] == N
            continue
        big = N * p >= 5
        obs = np.append(counts[big], counts[~big].sum())
        exp = np.append(N * p[big], N * p[~big].sum())
        keep = exp > 0
        if keep.sum() > 1:
            assert chisquare(obs[keep], exp[keep]).pvalue > 1e-4


def test_sampler_catches_a_wrong_parent_order():
    """The chi-square above can fail: sampling with the CPT rows of the wrong action is rejected."""
    cm, fm = _models(3)
    s, a, N = 5, 0, 20000
    x = np.array(np.unravel_index(s, cm.shape))
    nxt = fm.sample(np.repeat(x[None], N, axis=0), np.full(N, 1), np.random.default_rng(0))
    counts = np.bincount(np.ravel_multi_index(nxt.T, cm.shape), minlength=cm.n_states)
    p = np.asarray(cm.joint()[a][s].todense()).ravel()
    bad = counts[p == 0].sum() > 0
    if not bad:
        big = N * p >= 5
        obs = np.append(counts[big], counts[~big].sum())
        exp = np.append(N * p[big], N * p[~big].sum())
        bad = chisquare(obs[exp > 0], exp[exp > 0]).pvalue < 1e-4
    assert bad


@pytest.mark.parametrize("seed", range(8))
def test_reward_terms_and_terminal_table_match_the_compiled_model(seed):
    cm, fm = _models(seed)
    X = cm.state_matrix().astype(np.int64)
    for a in range(cm.n_actions):
        np.testing.assert_allclose(fm.reward(X, np.full(cm.n_states, a)), cm.r_task[a], atol=1e-12)
    np.testing.assert_array_equal(fm.is_terminal(X), cm.terminal)


def test_large_models_are_never_enumerated():
    pytest.importorskip("pyRDDLGym")
    pytest.importorskip("rddlrepository")
    fm = factored_model({"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "10", "gamma": 0.9})
    pl = OnlinePlanner(fm, T=2, simulations=256, batch=8, depth=5)
    d = pl.decide(fm.initial_states[0])
    assert 0 <= d.option < len(pl.options) and d.simulations >= 8


def test_explicit_models_are_refused_by_kind():
    spec = {"kind": "explicit", "gamma": 0.9, "variables": [{"name": "x", "values": ["0"]}], "actions": ["a"],
            "transitions": [], "objectives": {"r": []}, "sensing_costs": [1]}
    with pytest.raises(InvalidModelError) as ei:
        factored_model(spec)
    assert ei.value.field == "/kind"


# ---------------------------------------------------------------------------------------------- the planner
def test_a_decision_is_deterministic_given_the_seed():
    fm = factored_model(preset_spec("paper-4x4"))
    x = fm.initial_states[0]
    a = OnlinePlanner(fm, T=3, simulations=3000, seed=5).decide(x, key=(2, 7))
    b = OnlinePlanner(fm, T=3, simulations=3000, seed=5).decide(x, key=(2, 7))
    assert a.option == b.option and a.simulations == b.simulations
    np.testing.assert_array_equal(a.q, b.q)
    c = OnlinePlanner(fm, T=3, simulations=3000, seed=6).decide(x, key=(2, 7))
    assert not np.array_equal(a.q, c.q, equal_nan=True)  # the seed is used


def test_episodes_are_deterministic_given_the_seeds():
    fm = factored_model(preset_spec("paper-4x4"))
    runs = [simulate(fm, OnlinePlanner(fm, T=2, simulations=400, seed=1), episodes=3, seed=9, horizon=12)
            for _ in range(2)]
    assert [s.to_dict() for s in runs[0].trace] == [s.to_dict() for s in runs[1].trace]
    assert runs[0].estimates["weighted"].mean == runs[1].estimates["weighted"].mean


@pytest.mark.parametrize("seed", [2, 3, 6, 9])
def test_with_a_large_budget_the_choice_is_the_exact_M_T_option(seed):
    """Random models whose exact option values at x0 (the offline DP solve of M_T, certified) separate the best
    option from the others by >= 2.5% (chosen by the exact values, not by the planner): one level of sparse
    sampling over the rollouts picks the exact best option."""
    spec = {**random_factored_spec(seed), "gamma": 0.6}
    cm, fm = compile_spec(spec), factored_model(spec)
    T, w = 2, (0.7, 0.3)
    pl = Planner(cm)
    res = pl.solve(T, w, backend="dp")
    s0 = int(np.argmax(cm.mu0))
    Q = pl.option_model(T).q_values(res.weighted_values, w)[:, s0]
    order = np.sort(Q)[::-1]
    assert order[0] - order[1] >= 0.025 * max(1.0, abs(order[0]))
    online = OnlinePlanner(fm, T=T, weights=w, levels=1, width=8, batch=32, simulations=300_000, race=0, seed=0)
    d = online.decide(fm.initial_states[0])
    assert d.option == int(np.argmax(Q)) == int(res.policy.choice[s0]), (np.round(d.q, 3), np.round(Q, 3))


@pytest.mark.parametrize("convention", ["decision-full", "paper-formula"])
def test_a_single_option_controller_estimates_the_exact_values(convention):
    """One mode and T = 1: the online planner has one option, so its episodes run the offline M_1 policy; their
    G, I, K must match the exact evaluation of that policy (within 4 standard errors plus the truncation)."""
    spec = {**random_factored_spec(6), "gamma": 0.7}
    spec["modes"] = spec["modes"][:1]
    cm, fm = compile_spec(spec), factored_model(spec)
    exact = Planner(cm, convention=convention).solve(1, (0.5, 0.5), backend="dp").objectives
    assert exact["K"] > 1 and cm.mode_saving(0) > 1  # not vacuous: sensing is paid and a saving is possible
    online = OnlinePlanner(fm, T=1, weights=(0.5, 0.5), convention=convention, simulations=32, seed=0)
    sim = simulate(fm, online, weights=(0.5, 0.5), episodes=2000, seed=2)
    for k in ("G", "I", "K"):
        e = sim.estimates[k]
        assert abs(e.mean - exact[k]) <= 4 * e.std_err + sim.truncation_bound + 1e-9, (k, e.mean, exact[k])
    if convention == "decision-full":
        assert sim.estimates["I"].mean == 0.0


def test_options_budget_and_argument_errors_name_the_field():
    fm = factored_model(preset_spec("paper-4x4"))
    for kw, field in [({"T": 0}, "/T"), ({"simulations": 0}, "/simulations"), ({"time_limit": -1}, "/time_limit"),
                      ({"convention": "x"}, "/convention"), ({"weights": (0, 0)}, "/weights"),
                      ({"race": -1}, "/race"), ({"levels": -1}, "/levels")]:
        with pytest.raises(InvalidOptionError) as ei:
            OnlinePlanner(fm, **kw)
        assert ei.value.field == field, kw


def test_the_budget_is_respected():
    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=4, simulations=1000, batch=16, race=0)
    d = pl.decide(fm.initial_states[0])
    assert d.simulations <= 1000 and d.rounds == 1000 // (16 * 8)


# ---------------------------------------------------------------------------------------------- the controller
def test_the_controller_reads_only_what_it_may_sense():
    fm = factored_model(preset_spec("paper-4x4"))
    ctrl = Controller(fm, OnlinePlanner(fm, T=4, simulations=512, seed=0))
    ep = ctrl.episode(0)
    x0 = fm.state_values(fm.initial_states[0])
    assert ep.sense_now == fm.variables
    out = ep.step(x0)
    assert out.decision and out.step == 1 and out.action in fm.actions
    if out.steps_left:
        assert set(ep.sense_now) == set(out.attended) and len(ep.sense_now) < len(fm.variables)
        with pytest.raises(InvalidModelError) as ei:
            ep.step(x0)  # an unattended variable sent while the option runs
        assert ei.value.field.startswith("/observation/")
    with pytest.raises(InvalidModelError) as ei:
        ctrl.step(ctrl.start(1), {**x0, "robot": "nowhere"})
    assert ei.value.field == "/observation/robot"


def test_full_observation_planner_decides_every_step():
    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=4, simulations=256, full_observation=True, seed=0)
    sim = simulate(fm, pl, episodes=2, seed=0, horizon=6)
    assert all(s.full_sensing and s.t == 1 for s in sim.trace)
    assert sim.estimates["I"].mean == 0.0 and sim.estimates["K"].mean == 0.0


# ---------------------------------------------------------------------------------------------- the CLI
def test_cli_online_runs_episodes_and_prints_the_estimates(capsys):
    from solver.cli import main

    assert main(["online", "--episodes", "2", "--simulations", "64", "--horizon", "4", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    assert "online planner on paper-4x4" in out and "online policy" in out and "weighted" in out


def test_cli_online_json_is_deterministic(capsys):
    import json

    from solver.cli import main

    runs = []
    for _ in range(2):
        assert main(["online", "--episodes", "2", "--simulations", "64", "--horizon", "4", "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        runs.append((d["estimates"], d["trace"]))
    assert runs[0] == runs[1]


@pytest.mark.parametrize("argv, words", [
    (["online", "--T", "0"], "--T: "),
    (["online", "--simulations", "0"], "--simulations: "),
    (["online", "--time-limit", "0"], "--time-limit: "),
])
def test_cli_online_bad_input_is_one_line_and_exit_2(capsys, argv, words):
    from solver.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("attnplan: error: ") and words in err


def test_cli_online_refuses_an_explicit_model_by_kind(tmp_path, capsys):
    import json

    from solver.cli import main

    spec = tmp_path / "m.json"
    spec.write_text(json.dumps({"kind": "explicit", "gamma": 0.9, "variables": [{"name": "x", "values": ["0"]}],
                                "actions": ["a"], "transitions": [], "objectives": {"r": []}, "sensing_costs": [1]}))
    assert main(["online", "--model", str(spec)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "online planning needs a DBN" in err


# ---------------------------------------------------------------------------------------------- one policy mechanism
@pytest.mark.parametrize("full_observation", [False, True])
def test_the_controller_and_simulate_run_one_online_policy(full_observation):
    """``Controller(fm, planner)`` driven with the simulator's draws answers, step for step, the trace of
    ``simulate(fm, planner)``: the two run the one policy mechanism (``OptionChooser.choose`` keyed (episode,
    time), ``OptionView`` for what the options run)."""
    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=3, simulations=256, seed=4, full_observation=full_observation)
    sim = simulate(fm, pl, episodes=2, seed=11, horizon=14)
    ctrl = Controller(fm, pl)
    ep = ctrl.episode(0)
    trace, terminal = drive_factored(fm, lambda obs, u: ep.step(obs, u).to_dict(), 11, 14)
    assert len(sim.trace) >= 5
    assert [s.to_dict() for s in trace] == [s.to_dict() for s in sim.trace] and terminal == sim.trace_terminal
    assert sim.policy_kind == "online" and sim.info["decisions"] >= 2


def test_online_and_offline_policies_need_their_own_model():
    """An online planner runs in its own FactoredMDP, an offline policy in its M_T: each mix-up is an error at
    /policy, never silently run."""
    spec = preset_spec("paper-4x4")
    fm, other = factored_model(spec), factored_model(spec)
    pl = OnlinePlanner(fm, T=1, simulations=8)
    offline = Planner(compile_spec(spec))
    om = offline.option_model(1)
    res = offline.solve(1, (0.7, 0.3), backend="dp")
    for call in (lambda: simulate(om, pl), lambda: Controller(om, pl), lambda: simulate(other, pl),
                 lambda: Controller(other, pl), lambda: simulate(fm, res), lambda: Controller(fm, res.policy)):
        with pytest.raises(InvalidOptionError) as ei:
            call()
        assert ei.value.field == "/policy"
    with pytest.raises(InvalidOptionError) as ei:
        Controller(fm, pl, randomization="mixture")
    assert ei.value.field == "/randomization"


def test_ranges_of_online_episodes_are_the_run_of_the_whole():
    """In a factored model episode e draws from (seed, e) and its decisions are keyed (episode, time): the
    returns of episodes 3..5 run alone are those of episodes 3..5 of a run of 0..5."""
    from solver.queries.simulate import run_episodes

    fm = factored_model(preset_spec("paper-4x4"))
    pl = OnlinePlanner(fm, T=2, simulations=128, seed=3)
    whole = run_episodes(fm, pl, 6, seed=5, horizon=10)
    part = run_episodes(fm, pl, 3, seed=5, horizon=10, first=3)
    for name in "GIK":
        np.testing.assert_array_equal(getattr(whole, name)[3:], getattr(part, name))
    assert len(set(np.round(whole.G, 9))) > 1  # the episodes differ (not one episode repeated)


# ---------------------------------------------------------------------------------------------- terminal rewards
def _terminal_seeds() -> list[int]:
    return [s for s in range(12) if "terminal" in random_factored_spec(s)][:5]


@pytest.mark.parametrize("seed", _terminal_seeds())
def test_a_reward_in_a_terminal_state_is_refused_by_both_builders_at_the_same_field(seed):
    """SPEC §1: every reward is 0 in terminal states.  A term given a non-zero value on a terminal combination (by
    construction: the combination of a conjunct of the terminal set) is refused by compile_spec and by
    factored_model alike, at that term's table; two terms that cancel there are accepted by both (the rule is on
    the sum)."""
    import copy

    spec = random_factored_spec(seed)
    names = [v["name"] for v in spec["variables"]]
    conj = spec["terminal"]["any_of"][0]
    tv = sorted(conj, key=names.index)
    table = np.zeros(tuple(len(spec["variables"][names.index(v)]["values"]) for v in tv))
    table[tuple(int(conj[v]) for v in tv)] = 1.5
    bad = copy.deepcopy(spec)
    bad["objectives"]["task"]["terms"].append({"vars": tv, "table": table})
    k = len(bad["objectives"]["task"]["terms"]) - 1
    for build in (compile_spec, factored_model):
        with pytest.raises(InvalidModelError) as ei:
            build(bad)
        assert ei.value.field == f"/objectives/task/terms/{k}/table", (build.__name__, ei.value)
        assert "terminal" in ei.value.reason
    fine = copy.deepcopy(bad)
    fine["objectives"]["task"]["terms"].append({"vars": tv, "table": -table})
    compile_spec(fine)
    factored_model(fine)


def _wide_spec(term_vars: list[list[str]], table_of) -> dict:
    """22 binary variables (2^22 states: beyond what the sum check lists), terminal when v0 = 1."""
    names = [f"v{i}" for i in range(22)]
    return {"kind": "factored", "gamma": 0.9, "variables": [{"name": n, "values": ["0", "1"]} for n in names],
            "actions": ["a"], "transitions": {n: {"parents": [], "cpt": {"default": [0.5, 0.5]}} for n in names},
            "objectives": {"task": {"terms": [{"vars": vs, "table": table_of(vs)} for vs in term_vars]}},
            "x0": ["0"] * 22, "sensing_costs": [1.0] * 22, "terminal": {"any_of": [{"v0": "1"}]},
            "modes": [{"name": "m", "attended": ["v0", "v1"]}]}


def test_terminal_rewards_of_a_model_beyond_enumeration_are_checked_term_by_term():
    """Too many terminal states to sum the terms over (2^21 with v0 = 1): each term must be 0 wherever v0 = 1 --
    a term over (v0, vi) that is, is accepted; a term over vi alone is non-zero in terminal states and refused at
    its table."""
    ok = _wide_spec([["v0", f"v{i}"] for i in range(1, 22)], lambda vs: [[0.0, 1.0], [0.0, 0.0]])
    fm = factored_model(ok)
    assert fm.n_states == 2 ** 22
    bad = _wide_spec([["v0", f"v{i}"] for i in range(1, 21)] + [["v21"]],
                     lambda vs: [[0.0, 1.0], [0.0, 0.0]] if len(vs) == 2 else [0.0, 1.0])
    with pytest.raises(InvalidModelError) as ei:
        factored_model(bad)
    assert ei.value.field == "/objectives/task/terms/20/table" and "terminal" in ei.value.reason
