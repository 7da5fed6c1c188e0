"""RDDL import (#14): exact CPTs from the CPFs, checked against hand calculation and against pyRDDLGym's own simulator.

Oracles: the lamps example (examples/lamps.rddl) by hand; SysAdmin and Game of Life (IPPC 2011, shipped by
rddlrepository) against pyRDDLGym's simulator — empirical next-state frequencies (chi-square) and a policy's
Monte-Carlo discounted return against attnplan's exact policy evaluation.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

pytest.importorskip("pyRDDLGym")
rddlrepository = pytest.importorskip("rddlrepository")

from solver.common.errors import InvalidModelError  # noqa: E402
from solver.model.spec import compile_spec, spec_id  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
LAMPS = (ROOT / "examples" / "lamps.rddl").read_text()


# ============================================================================ hand-computed example
@pytest.fixture(scope="module")
def lamps():
    return compile_spec({"kind": "rddl", "domain": LAMPS})


def test_lamps_structure(lamps):
    assert lamps.variables == ("lit(r1)", "lit(r2)", "charge", "surge")
    assert lamps.domains == (("false", "true"), ("false", "true"), ("low", "high"), ("false", "true"))
    assert lamps.actions == ("noop", "flip(r1)", "flip(r2)")  # max-nondef-actions = 1
    assert lamps.gamma == 0.9
    assert [(m.name, m.attended) for m in lamps.modes] == [("r1", (0,)), ("r2", (1,))]
    assert lamps.state_values(int(np.argmax(lamps.mu0))) == {
        "lit(r1)": "false", "lit(r2)": "false", "charge": "high", "surge": "false"}


def _row(model, state, action):
    s = model.state_index(state)
    P = model.joint()[model.actions.index(action)]
    return np.asarray(P[s].todense()).ravel()


def test_lamps_transition_by_hand(lamps):
    # From (off, off, high): surge' ~ Bernoulli(0.5) (charge high).  With a surge each lamp lights with 0.8,
    # independently; without one, flip(r1) turns r1 on.  No lamp is lit now, so charge' = low w.p. 0.2.
    row = _row(lamps, {"lit(r1)": "false", "lit(r2)": "false", "charge": "high", "surge": "false"}, "flip(r1)")
    P = row.reshape(2, 2, 2, 2)  # lit1, lit2, charge, surge
    charge = np.array([0.2, 0.8])
    surge = {(1, 1): 0.5 * 0.64, (1, 0): 0.5 * 0.16, (0, 1): 0.5 * 0.16, (0, 0): 0.5 * 0.04}
    calm = {(1, 0): 0.5}
    for l1, l2 in itertools.product((0, 1), repeat=2):
        np.testing.assert_allclose(P[l1, l2, :, 1], surge[(l1, l2)] * charge, atol=1e-12)
        np.testing.assert_allclose(P[l1, l2, :, 0], calm.get((l1, l2), 0.0) * charge, atol=1e-12)
    # the surge is one draw shared by both lamps: lit' are correlated (not the product of their marginals)
    m1, m2 = P.sum(axis=(1, 2, 3)), P.sum(axis=(0, 2, 3))
    assert abs(P[1, 1].sum() - m1[1] * m2[1]) > 0.01
    # From (on, off, low): surge' w.p. 0.1; a lamp is lit so charge' = low w.p. 0.7; noop keeps r1 on.
    row = _row(lamps, {"lit(r1)": "true", "lit(r2)": "false", "charge": "low", "surge": "true"}, "noop")
    P = row.reshape(2, 2, 2, 2)
    np.testing.assert_allclose(P[1, 0, :, 0], 0.9 * np.array([0.7, 0.3]), atol=1e-12)
    np.testing.assert_allclose(P[1, 1, :, 1], 0.1 * 0.64 * np.array([0.7, 0.3]), atol=1e-12)


def test_lamps_reward_by_hand(lamps):
    s = lamps.state_index({"lit(r1)": "true", "lit(r2)": "false", "charge": "low", "surge": "false"})
    np.testing.assert_allclose(lamps.R[lamps.task, :, s], [1.0, 0.5, 0.5])


def test_sidecar_costs_modes_and_gamma():
    src = {"kind": "rddl", "domain": LAMPS, "gamma": 0.5, "sensing_costs": {"lit": 2, "lit(r2)": 3},
           "modes": [{"name": "lamps", "attended": ["lit"]}, {"name": "power", "attended": ["charge", "surge"]}]}
    m = compile_spec(src)
    assert m.gamma == 0.5
    np.testing.assert_allclose(m.sensing_costs, [2, 3, 1, 1])
    assert [(x.name, x.attended) for x in m.modes] == [("lamps", (0, 1)), ("power", (2, 3))]
    assert [x.name for x in compile_spec({**src, "modes": "by-fluent"}).modes] == ["lit", "charge", "surge"]
    assert spec_id(src) != spec_id({**src, "gamma": 0.6})


@pytest.mark.parametrize("patch, field, words", [
    (("bool, default = false };\n\t\tcharge", "real, default = 0.0 };\n\t\tcharge"), "/domain", "real"),
    (("Bernoulli(P-LIGHT)", "Bernoulli(Bernoulli(0.5))"), "/domain", "nested distribution"),
    (("Bernoulli(P-LIGHT)", "Normal(0, 1)"), "/domain", "Normal"),
    (("discount = 0.9", "discount = 1.0"), "/gamma", "discount 1.0"),
])
def test_unsupported_constructs_are_named(patch, field, words):
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": LAMPS.replace(*patch)})
    assert ei.value.field == field
    assert words in ei.value.reason


@pytest.mark.parametrize("extra, field", [
    ({"sensing_costs": {"lamp": 1}}, "/sensing_costs/lamp"),
    ({"sensing_costs": {"lit": -1}}, "/sensing_costs/lit"),
    ({"modes": [{"name": "x", "attended": ["nope"]}]}, "/modes/0/attended/0"),
    ({"modes": "by-room"}, "/modes"),
    ({"colour": 1}, "/colour"),
    ({"int_ranges": {"nope": [0, 1]}}, "/int_ranges/nope"),
])
def test_bad_sidecar_names_the_field(extra, field):
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": LAMPS, **extra})
    assert ei.value.field == field


def test_unknown_repository_problem():
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": "NoSuchDomain_MDP", "instance": "1"})
    assert ei.value.field == "/domain"
    # one line, with the names closest to a misspelt one and where to find the rest (rddlrepository's own error
    # lists all 90 problems over 40 lines)
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": "sysadmin_mdp_ippc2012", "instance": "1"})
    assert "\n" not in ei.value.reason and "close: SysAdmin_MDP_ippc2011" in ei.value.reason
    assert "attnplan import rddl --list" in ei.value.reason
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": "SysAdmin_MDP_ippc2011", "instance": "11"})
    assert ei.value.field == "/instance" and "its instances: 1, 2, 3" in ei.value.reason


# ============================================================================ against pyRDDLGym's simulator
def _env(problem: str, instance: str):
    from pyRDDLGym.core.env import RDDLEnv
    from rddlrepository.core.manager import RDDLRepoManager

    info = RDDLRepoManager().get_problem(problem)
    return RDDLEnv(info.get_domain(), info.get_instance(instance))


def _attn_name(grounded: str) -> str:
    name, *rest = grounded.split("___")
    return f"{name}({rest[0].replace('__', ',')})" if rest else name


def _set_state(sampler, model, s: int) -> None:
    values = model.state_values(s)
    by_fluent: dict[str, list[bool]] = {}
    for var in model.variables:  # grounded in row-major object order, as pyRDDLGym flattens
        by_fluent.setdefault(var.split("(")[0], []).append(values[var] == "true")
    for f, vals in by_fluent.items():
        sampler.subs[f] = np.array(vals).reshape(np.shape(sampler.subs[f]))


def _action_dict(name: str) -> dict[str, bool]:
    if name == "noop":
        return {}
    out = {}
    for part in name.split("+"):
        f, objs = part[:-1].split("(")
        out[f"{f}___{objs.replace(',', '__')}"] = True
    return out


def _state_of_obs(model, obs) -> int:
    return model.state_index({_attn_name(k): "true" if bool(v) else "false" for k, v in obs.items()})


PROBLEMS = [("SysAdmin_MDP_ippc2011", "1"), ("GameOfLife_MDP_ippc2011", "1")]


@pytest.fixture(scope="module", params=PROBLEMS, ids=["sysadmin1", "gameoflife1"])
def imported(request):
    problem, inst = request.param
    model = compile_spec({"kind": "rddl", "domain": problem, "instance": inst, "gamma": 0.7})
    return problem, inst, model


# IPPC 2014 files written in Latin-1 (an accented name, a Windows dash in their comments): read as pyRDDLGym reads
# them (they used to end in a UnicodeDecodeError)
LATIN1 = [("TriangleTireworld_MDP_ippc2014", "1"), ("Tamarisk_MDP_ippc2014", "1")]


@pytest.fixture(scope="module", params=LATIN1, ids=["triangletireworld1", "tamarisk1"])
def latin1(request):
    problem, inst = request.param
    return problem, inst, compile_spec({"kind": "rddl", "domain": problem, "instance": inst, "gamma": 0.9})


def test_next_state_frequencies_match_pyrddlgym(imported):
    _check_frequencies(*imported)


def test_latin1_files_import_and_match_pyrddlgym(latin1):
    problem, inst, model = latin1
    assert model.n_states == 2 ** len(model.variables) and model.modes
    _check_frequencies(problem, inst, model)


def _check_frequencies(problem, inst, model):
    """Three random (state, action) pairs: pyRDDLGym's sampled successors against attnplan's row (chi-square)."""
    from scipy.stats import chisquare

    env = _env(problem, inst)
    sampler = env.sampler
    sampler.seed(20261216)
    sampler.reset()
    rng = np.random.default_rng(7)
    N = 2500
    for _ in range(3):
        s = int(rng.integers(model.n_states))
        a = int(rng.integers(model.n_actions))
        act = sampler.prepare_actions_for_sim(_action_dict(model.actions[a]))
        counts = np.zeros(model.n_states)
        for _ in range(N):
            _set_state(sampler, model, s)
            obs, _, _ = sampler.step(act)
            counts[_state_of_obs(model, obs)] += 1
        e = np.zeros(model.n_states)
        e[s] = 1.0
        # row s of P_a, as P_a^T e_s: the joint matrices of a large DBN (Tamarisk's: 50M entries) are not built
        p = np.asarray(model.chain(np.full(model.n_states, a, dtype=np.int64)).T @ e).ravel()
        p[np.abs(p) < 1e-15] = 0.0
        assert counts[p == 0].sum() == 0, "pyRDDLGym reached a successor attnplan gives probability 0"
        exp = N * p
        big = exp >= 5
        obs_b = np.append(counts[big], counts[~big].sum())
        exp_b = np.append(exp[big], exp[~big].sum())
        keep = exp_b > 0
        if keep.sum() == 1:  # one successor (a deterministic step, as most of TriangleTireworld's): all draws
            assert obs_b[keep][0] == N
            continue
        pval = chisquare(obs_b[keep], exp_b[keep]).pvalue
        assert pval > 1e-4, (model.state_values(s), model.actions[a], pval)


def _policy(model, problem: str) -> np.ndarray:
    """Reboot (SysAdmin) or set (Game of Life) the first variable that is false, else noop."""
    X = model.state_matrix()
    choice = np.zeros(model.n_states, dtype=np.int64)
    for s in range(model.n_states):
        down = np.flatnonzero(X[s] == 0)
        if down.size:
            choice[s] = model.actions.index(model.actions[1 + int(down[0])])
    return choice


@pytest.mark.slow
def test_policy_monte_carlo_return_matches_exact_evaluation(imported):
    problem, inst, model = imported
    choice = _policy(model, problem)
    P = model.joint()
    rows = sp.vstack([P[choice[s]][s] for s in range(model.n_states)]).tocsr()
    r = model.R[model.task, choice, np.arange(model.n_states)]
    V = spla.spsolve((sp.identity(model.n_states) - model.gamma * rows).tocsc(), r)
    s0 = int(np.argmax(model.mu0))
    exact = V[s0]

    env = _env(problem, inst)
    sampler = env.sampler
    sampler.seed(11)
    acts = [sampler.prepare_actions_for_sim(_action_dict(a)) for a in model.actions]
    H, E, g = 45, 400, model.gamma
    returns = np.empty(E)
    for e in range(E):
        obs, _ = sampler.reset()
        s = _state_of_obs(model, obs)
        assert s == s0
        ret = 0.0
        for t in range(H):
            obs, rew, _ = sampler.step(acts[choice[s]])
            ret += g ** t * rew
            s = _state_of_obs(model, obs)
        returns[e] = ret
    trunc = g ** H * np.abs(model.R).max() / (1 - g)
    half = 4 * returns.std(ddof=1) / np.sqrt(E)
    assert abs(returns.mean() - exact) <= half + trunc, (returns.mean(), exact, half)


# ============================================================================ ints, enums, switch, concurrency
COUNTER = """
domain counter {
	requirements = { reward-deterministic };
	types { machine : object; mood : {@calm, @busy}; };
	pvariables {
		count(machine) : { state-fluent, int, default = 0 };
		status : { state-fluent, mood, default = @calm };
		push(machine) : { action-fluent, bool, default = false };
	};
	cpfs {
		count'(?m) = if (push(?m)) then min[2, count(?m) + Bernoulli(0.5)] else count(?m);
		status' = switch (status) {
			case @calm : if (exists_{?m : machine} push(?m)) then @busy else @calm,
			default : @calm };
	};
	reward = sum_{?m : machine} count(?m);
}
non-fluents counter_nf { domain = counter; objects { machine : {a, b}; }; }
instance counter_inst {
	domain = counter; non-fluents = counter_nf;
	init-state { count(a) = 1; };
	max-nondef-actions = 2; horizon = 10; discount = 0.5;
}
"""


def test_int_enum_switch_and_concurrent_actions_by_hand():
    m = compile_spec({"kind": "rddl", "domain": COUNTER, "int_ranges": {"count": [0, 2]}})
    assert m.variables == ("count(a)", "count(b)", "status")
    assert m.domains == (("0", "1", "2"), ("0", "1", "2"), ("calm", "busy"))
    assert m.actions == ("noop", "push(a)", "push(b)", "push(a)+push(b)")  # max-nondef-actions = 2
    assert m.state_values(int(np.argmax(m.mu0))) == {"count(a)": "1", "count(b)": "0", "status": "calm"}
    row = _row(m, ["1", "0", "calm"], "push(a)+push(b)").reshape(3, 3, 2)
    expect = np.zeros((3, 3, 2))
    expect[1:3, 0:2, 1] = 0.25  # count(a)' = min(2, 1 + B), count(b)' = 0 + B, state' = busy
    np.testing.assert_allclose(row, expect, atol=1e-12)
    row = _row(m, ["2", "1", "busy"], "push(a)").reshape(3, 3, 2)
    expect = np.zeros((3, 3, 2))
    expect[2, 1, 0] = 1.0  # min(2, 2 + B) = 2; switch default: calm
    np.testing.assert_allclose(row, expect, atol=1e-12)
    s = m.state_index(["2", "1", "busy"])
    np.testing.assert_allclose(m.R[m.task, :, s], 3.0)


@pytest.mark.parametrize("extra, field, words", [
    ({}, "/int_ranges/count", "range"),
    ({"int_ranges": {"count": [0, 1]}}, "/domain", "outside the domain"),
])
def test_int_ranges_are_required_and_enforced(extra, field, words):
    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": COUNTER, **extra})
    assert ei.value.field == field
    assert words in ei.value.reason


def test_generated_spec_limits_are_addressed_to_the_source():
    from solver.model.spec import Limits

    with pytest.raises(InvalidModelError) as ei:
        compile_spec({"kind": "rddl", "domain": LAMPS}, limits=Limits(max_actions=2))
    assert ei.value.field == "/instance" and "/actions" in ei.value.reason


def test_lamps_interm_semantics_match_pyrddlgym(tmp_path):
    """The shared surge (an intermediate fluent) against pyRDDLGym's simulator, marginalised over ``surge``."""
    from pyRDDLGym.core.env import RDDLEnv
    from scipy.stats import chisquare

    (tmp_path / "d.rddl").write_text(LAMPS)
    env = RDDLEnv(str(tmp_path / "d.rddl"), None)
    model = compile_spec({"kind": "rddl", "domain": LAMPS})
    sampler = env.sampler
    sampler.seed(3)
    sampler.reset()
    P = model.joint()
    N = 3000
    for lit, charge, action in [((False, False), "high", "flip(r1)"), ((True, False), "low", "noop"),
                                ((True, True), "high", "flip(r2)")]:
        s = model.state_index([str(lit[0]).lower(), str(lit[1]).lower(), charge, "false"])
        a = model.actions.index(action)
        act = sampler.prepare_actions_for_sim(_action_dict(action))
        counts = np.zeros((2, 2, 2))
        for _ in range(N):
            sampler.subs["lit"] = np.array(lit)
            sampler.subs["charge"] = np.array(["low", "high"].index(charge))
            obs, _, _ = sampler.step(act)
            ch = obs["charge"]
            ch = ["low", "high"].index(str(ch).lstrip("@")) if isinstance(ch, str) else int(ch)
            counts[int(obs["lit___r1"]), int(obs["lit___r2"]), ch] += 1
        p = np.asarray(P[a][s].todense()).ravel().reshape(2, 2, 2, 2).sum(axis=3)  # marginal over surge'
        assert counts[p == 0].sum() == 0
        keep = p.ravel() > 0
        pval = chisquare(counts.ravel()[keep], N * p.ravel()[keep]).pvalue
        assert pval > 1e-4, (lit, charge, action, pval)


def test_cli_import_writes_the_spec_compile_spec_builds(tmp_path, lamps):
    import json

    from solver.cli import main

    out = tmp_path / "lamps.json"
    assert main(["import", "rddl", str(ROOT / "examples" / "lamps.rddl"), "--out", str(out)]) == 0
    m = compile_spec(json.loads(out.read_text()))
    assert m.variables == lamps.variables and m.actions == lamps.actions
    for a, b in zip(m.joint(), lamps.joint(), strict=True):
        assert abs(a - b).max() < 1e-15
    np.testing.assert_array_equal(m.R, lamps.R)


def test_the_domains_product_is_checked_before_any_cpt(monkeypatch):
    """The groundings' domains are sized before a CPT is evaluated (the same rule as compile_spec's)."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.importers import rddl
    from solver.model.spec import Limits

    def no_cpt(*args, **kwargs):
        raise AssertionError("no CPT may be evaluated for a model that is too large")

    monkeypatch.setattr(rddl, "_cpt", no_cpt)
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec({"kind": "rddl", "domain": LAMPS}, limits=Limits(max_states=2))
    assert ei.value.field == "/instance" and "> limit 2" in ei.value.reason


def test_a_cpt_is_sized_before_it_is_allocated():
    """PushYourLuck (IPPC 2018): one CPT of 8.4e7 entries (640 MiB of float64) used to be allocated unchecked;
    it is refused by its size, naming the fluent, before the array exists."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.spec import Limits

    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec({"kind": "rddl", "domain": "PushYourLuck_ippc2018", "instance": "1"},
                     limits=Limits(max_states=10**12, max_variables=64, max_transitions=50_000_000))
    assert ei.value.field == "/domain"
    assert "the CPT of die-value-seen(1)" in ei.value.reason and "8.39e+07 entries" in ei.value.reason


def test_push_your_luck_is_refused_before_its_tables_are_allocated():
    """PushYourLuck (IPPC 2018) used to end in a 640 MiB allocation traceback: its declared domains exceed the
    state limit, and with that limit raised, its largest CPT (8.4e7 entries) is refused before it is built."""
    from solver.common.errors import ModelTooLargeError
    from solver.model.spec import Limits

    src = {"kind": "rddl", "domain": "PushYourLuck_ippc2018", "instance": "1", "gamma": 0.9}
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec(src)
    assert ei.value.field == "/instance" and "2.1e+07 states > limit" in ei.value.reason
    with pytest.raises(ModelTooLargeError) as ei:
        compile_spec(src, limits=Limits(max_states=10**8))
    assert ei.value.field == "/domain" and "8.39e+07 entries" in ei.value.reason
