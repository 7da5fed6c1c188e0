"""The matrix-free DBN operator against a brute-force joint written independently here (loops over states)."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solver.common.errors import InvalidModelError, ModelTooLargeError
from solver.model.dbn import DBN, DBNTransitions, Factor, topological_order


# ---------------------------------------------------------------------------- random DBNs
def random_dbn(seed: int, max_vars: int = 4, max_dom: int = 3, n_actions: int = 2
               ) -> tuple[DBN, np.ndarray]:
    """A random DBN with intra-slice arcs (acyclic by a random permutation), sparse CPT rows, terminal states."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, max_vars + 1))
    shape = tuple(int(d) for d in rng.integers(1, max_dom + 1, size=n))
    perm = rng.permutation(n)  # next-slice arcs only from earlier to later in this permutation
    rank = {int(v): r for r, v in enumerate(perm)}
    factors = []
    for i in range(n):
        cur = tuple(int(p) for p in rng.permutation(n)[: rng.integers(0, min(n, 3) + 1)])
        earlier = [j for j in range(n) if rank[j] < rank[i]]
        k = int(rng.integers(0, min(len(earlier), 2) + 1))
        nxt = tuple(int(p) for p in rng.permutation(earlier)[:k]) if earlier else ()
        tshape = tuple(shape[p] for p in cur + nxt) + (shape[i],)
        shared = rng.random() < 0.4
        tabs = []
        for a in range(n_actions):
            if shared and a > 0:
                tabs.append(tabs[0])
                continue
            t = rng.random(tshape) * (rng.random(tshape) < 0.6)
            t[..., int(rng.integers(shape[i]))] += 0.1  # no empty row
            tabs.append(t / t.sum(axis=-1, keepdims=True))
        factors.append(Factor(cur, nxt, tuple(tabs)))
    S = int(np.prod(shape))
    terminal = rng.random(S) < 0.2
    return DBN(shape, n_actions, tuple(factors)), terminal


def brute_joint(dbn: DBN, terminal: np.ndarray) -> np.ndarray:
    """Dense ``P[a, x, x']`` by looping over every (x, a, x') and multiplying the CPT entries."""
    states = list(itertools.product(*[range(d) for d in dbn.shape]))
    S = len(states)
    P = np.zeros((dbn.n_actions, S, S))
    for a in range(dbn.n_actions):
        for s, x in enumerate(states):
            if terminal[s]:
                P[a, s, s] = 1.0
                continue
            for s2, x2 in enumerate(states):
                p = 1.0
                for i, f in enumerate(dbn.factors):
                    idx = tuple(x[q] for q in f.cur_parents) + tuple(x2[q] for q in f.next_parents) + (x2[i],)
                    p *= f.tables[a][idx]
                P[a, s, s2] = p
    return P


def brute_aggregate(P: np.ndarray, shape: tuple[int, ...], att: tuple[int, ...], D: np.ndarray) -> np.ndarray:
    """``Agg_k P_a Proj_k`` with ``Agg[y, x] = D[x]`` on the block of ``y``."""
    states = list(itertools.product(*[range(d) for d in shape]))
    ysh = tuple(shape[i] for i in att)
    ny = int(np.prod(ysh))
    y = [int(np.ravel_multi_index([x[i] for i in att], ysh)) for x in states]
    agg = np.zeros((ny, len(states)))
    proj = np.zeros((len(states), ny))
    for s in range(len(states)):
        agg[y[s], s] = D[s]
        proj[s, y[s]] = 1.0
    agg /= agg.sum(axis=1, keepdims=True)
    return np.stack([agg @ P[a] @ proj for a in range(P.shape[0])])


seeds = st.integers(0, 2**31 - 1)
relaxed = settings(max_examples=40, deadline=None,  # the fixture only patches module constants
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(params=["dense", "sparse"])
def factor_form(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with dense factors only, and with every factor applied as a sparse block matrix."""
    import solver.model.contraction as contraction

    if request.param == "sparse":
        monkeypatch.setattr(contraction, "SPARSE_MIN_ENTRIES", 0)
        monkeypatch.setattr(contraction, "SPARSE_DENSITY", 1.0)
    else:
        monkeypatch.setattr(contraction, "SPARSE_DENSITY", -1.0)
    return str(request.param)


@relaxed
@given(seed=seeds)
def test_operator_equals_brute_force_joint(factor_form: str, seed: int) -> None:
    dbn, term = random_dbn(seed)
    op = DBNTransitions(dbn, term)
    P = brute_joint(dbn, term)
    S = dbn.n_states
    rng = np.random.default_rng(seed + 1)
    V = rng.normal(size=S)
    B = rng.normal(size=(S, 3))
    np.testing.assert_allclose(op.apply_actions(V), P @ V, atol=1e-12)
    np.testing.assert_allclose(op.apply_actions(B), np.einsum("axy,yc->axc", P, B), atol=1e-12)
    pi = rng.integers(0, dbn.n_actions, size=S)
    Ppi = P[pi, np.arange(S)]
    chain = op.chain(pi)
    assert chain.shape == (S, S)
    np.testing.assert_allclose(chain @ V, Ppi @ V, atol=1e-12)
    np.testing.assert_allclose(chain.T @ V, Ppi.T @ V, atol=1e-12)
    np.testing.assert_allclose(chain.T @ B, Ppi.T @ B, atol=1e-12)
    np.testing.assert_allclose(chain.T.T @ B, Ppi @ B, atol=1e-12)
    J = op.joint()
    for a in range(dbn.n_actions):
        assert sp.isspmatrix_csr(J[a]) or isinstance(J[a], sp.csr_matrix)
        np.testing.assert_allclose(J[a].toarray(), P[a], atol=1e-12)
        resorted = sp.csr_matrix((J[a].data, J[a].indices, J[a].indptr), shape=J[a].shape)
        resorted.has_sorted_indices = False
        resorted.sort_indices()
        np.testing.assert_array_equal(resorted.indices, J[a].indices)  # flagged sorted, and truly sorted
    assert op.joint_entries_bound() >= sum(Ja.nnz for Ja in J)
    assert DBNTransitions(dbn, term).nnz == sum(Ja.nnz for Ja in J)  # counted without building
    assert op.work_per_sweep > 0


@relaxed
@given(seed=seeds, which=st.integers(0, 2))
def test_aggregate_equals_agg_P_proj(factor_form: str, seed: int, which: int) -> None:
    dbn, term = random_dbn(seed)
    op = DBNTransitions(dbn, term)
    P = brute_joint(dbn, term)
    rng = np.random.default_rng(seed + 2)
    n = dbn.n_vars
    att = tuple(sorted(int(i) for i in rng.permutation(n)[: rng.integers(1, n + 1)]))
    S = dbn.n_states
    states = list(itertools.product(*[range(d) for d in dbn.shape]))
    if which == 0:
        weights = None
        D = np.ones(S)
    elif which == 1:
        weights = rng.random(S) + 0.05
        D = weights
    else:
        per = tuple(rng.random(d) + 0.05 for d in dbn.shape)
        weights = per
        D = np.array([np.prod([per[i][x[i]] for i in range(n)]) for x in states])
    got = op.aggregate(att, weights)
    want = brute_aggregate(P, dbn.shape, att, D)
    for a in range(dbn.n_actions):
        np.testing.assert_allclose(got[a].toarray(), want[a], atol=1e-12)


@relaxed
@given(seed=seeds)
def test_chain_of_a_policy_reading_few_variables(factor_form: str, seed: int) -> None:
    """Sub-policies read only their attended variables; both chain forms (folded, select) equal the brute force."""
    from solver.model.dbn import DBNChain

    dbn, term = random_dbn(seed)
    op = DBNTransitions(dbn, term)
    P = brute_joint(dbn, term)
    rng = np.random.default_rng(seed + 3)
    S, n = dbn.n_states, dbn.n_vars
    reads = sorted(int(i) for i in rng.permutation(n)[: rng.integers(0, n + 1)])
    sub_shape = [dbn.shape[i] if i in reads else 1 for i in range(n)]
    pi = np.broadcast_to(rng.integers(0, dbn.n_actions, size=sub_shape), dbn.shape).ravel().copy()
    Ppi = P[pi, np.arange(S)]
    V = rng.normal(size=S)
    B = rng.normal(size=(S, 2))
    chain = op.chain(pi)
    assert set(chain.folded.reads) <= set(reads)
    methods = ["fold", "select"] + (["gather"] if op.chain(pi).gather is not None else [])
    for forced in methods:
        c = DBNChain(op, pi, False)
        for t in (False, True):
            for blk in (False, True):
                c.folded.use[(t, blk)] = forced
        np.testing.assert_allclose(c @ V, Ppi @ V, atol=1e-12)
        np.testing.assert_allclose(c @ B, Ppi @ B, atol=1e-12)
        np.testing.assert_allclose(c.T @ V, Ppi.T @ V, atol=1e-12)
        np.testing.assert_allclose(c.T @ B, Ppi.T @ B, atol=1e-12)


def test_parent_closed_and_dense_paths_agree() -> None:
    """A parent-closed mode goes through the marginal DBN; the dense contraction gives the same matrices."""
    for seed in range(30):
        dbn, term = random_dbn(seed, max_vars=4)
        op = DBNTransitions(dbn, term)
        closed = [tuple(c) for r in range(1, dbn.n_vars + 1) for c in itertools.combinations(range(dbn.n_vars), r)
                  if dbn.parent_closed(c)]
        P = brute_joint(dbn, term)
        for att in closed:
            got = op.aggregate(att)
            want = brute_aggregate(P, dbn.shape, att, np.ones(dbn.n_states))
            for a in range(dbn.n_actions):
                np.testing.assert_allclose(got[a].toarray(), want[a], atol=1e-12)


def test_sampling_frequencies() -> None:
    dbn, term = random_dbn(7, max_vars=3, max_dom=3)
    op = DBNTransitions(dbn, term)
    P = brute_joint(dbn, term)
    rng = np.random.default_rng(0)
    S = dbn.n_states
    N = 20_000
    for s in range(S):
        for a in range(dbn.n_actions):
            nxt = op.sample(np.full(N, s), np.full(N, a), rng)
            freq = np.bincount(nxt, minlength=S) / N
            # 5 standard deviations of a binomial frequency (plus a floor for p near 0 or 1)
            sd = np.sqrt(P[a, s] * (1 - P[a, s]) / N)
            assert np.all(np.abs(freq - P[a, s]) <= 5 * sd + 1e-3), (s, a, freq, P[a, s])
            assert np.all(freq[P[a, s] == 0] == 0)


def test_mixed_batch_sampling() -> None:
    dbn, term = random_dbn(11, max_vars=3, max_dom=3)
    op = DBNTransitions(dbn, term)
    rng = np.random.default_rng(1)
    S = dbn.n_states
    s = rng.integers(0, S, size=5000)
    a = rng.integers(0, dbn.n_actions, size=5000)
    nxt = op.sample(s, a, rng)
    P = brute_joint(dbn, term)
    assert np.all(P[a, s, nxt] > 0)
    assert np.all(nxt[term[s]] == s[term[s]])


# ---------------------------------------------------------------------------- structure errors
def test_cycle_names_the_variables() -> None:
    names = ("a", "b", "c", "d")
    with pytest.raises(InvalidModelError) as e:
        topological_order([(), (2,), (3,), (1,)], names)
    assert e.value.field == "/transitions/b/parents"
    assert "b' <- c' <- d' <- b'" in e.value.reason
    with pytest.raises(InvalidModelError, match="a' <- a'"):
        topological_order([(0,)], ("a",))
    assert topological_order([(1,), (), (0, 1)], ("a", "b", "c")) == (1, 0, 2)


def test_cycle_in_dbn() -> None:
    t = np.full((2, 2), 0.5)
    with pytest.raises(InvalidModelError, match="cycle"):
        DBN((2, 2), 1, (Factor((), (1,), (t,)), Factor((), (0,), (t,))))


def test_function_factor_is_one_hot() -> None:
    f = Factor.from_function((0,), (), [np.array([1, 0])], 2)
    np.testing.assert_array_equal(f.tables[0], [[0, 1], [1, 0]])


def test_joint_limit() -> None:
    t = np.full((2, 2), 0.5)
    dbn = DBN((2, 2), 1, (Factor((0,), (), (t,)), Factor((), (0,), (t,))))
    assert len(DBNTransitions(dbn).joint(max_entries=16)) == 1
    assert DBNTransitions(dbn).nnz == 16
    with pytest.raises(ModelTooLargeError) as e:
        DBNTransitions(dbn, max_joint_entries=15).joint()
    assert e.value.field == "/transitions"


def test_bad_disaggregation() -> None:
    dbn, term = random_dbn(5, max_vars=3)
    op = DBNTransitions(dbn, term)
    with pytest.raises(InvalidModelError) as e:
        op.aggregate((0,), np.ones(dbn.n_states + 1))
    assert e.value.field == "/disaggregation"
    bad = tuple(np.zeros(d) for d in dbn.shape)
    if dbn.n_vars > 1:
        with pytest.raises(InvalidModelError) as e:
            op.aggregate((0,), bad)
        assert e.value.field.startswith("/disaggregation/")


def test_hand_computed_intra_slice() -> None:
    """Two binary variables; b' copies a' with probability 0.9 (an intra-slice arc); a' flips with 0.3."""
    a_t = np.array([[0.7, 0.3], [0.3, 0.7]])
    b_t = np.array([[0.9, 0.1], [0.1, 0.9]])  # rows: a'
    dbn = DBN((2, 2), 1, (Factor((0,), (), (a_t,)), Factor((), (0,), (b_t,))), ("a", "b"))
    op = DBNTransitions(dbn)
    # From (0, *): a'=0 w.p. 0.7 -> b'=0 w.p. 0.9: P((0,0)) = 0.63, (0,1) = 0.07, (1,0) = 0.03, (1,1) = 0.27
    row = [0.63, 0.07, 0.03, 0.27]
    J = op.joint()[0].toarray()
    np.testing.assert_allclose(J[0], row, atol=1e-15)
    np.testing.assert_allclose(J[1], row, atol=1e-15)
    np.testing.assert_allclose(J[2], [0.27, 0.03, 0.07, 0.63], atol=1e-15)
    V = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(op.apply_actions(V)[0, 0], 0.63 + 0.14 + 0.09 + 1.08, atol=1e-15)
    # Mode {b} is not parent-closed (b' depends on a'): uniform over a gives
    # P(b'=0 | b) = 0.5 * (0.7*0.9 + 0.3*0.1) + 0.5 * (0.3*0.9 + 0.7*0.1) = 0.5
    Pb = op.aggregate((1,))[0].toarray()
    np.testing.assert_allclose(Pb, [[0.5, 0.5], [0.5, 0.5]], atol=1e-15)
    Pa = op.aggregate((0,))[0].toarray()  # {a} is parent-closed: its own CPT
    np.testing.assert_allclose(Pa, a_t, atol=1e-15)


# ---------------------------------------------------------------------------- the spec format and the pipeline
def test_bell_light_known_answers() -> None:
    """Hand-computed model with an intra-slice arc and a function table (tests/known_models.py)."""
    from solver.attention.abstraction import attentional_mdp
    from solver.model.spec import compile_spec
    from solver.planner import Planner
    from tests.known_models import bell_light_spec

    spec, ans = bell_light_spec()
    model = compile_spec(spec)
    m0 = Planner(model).m0()
    np.testing.assert_allclose(m0.V, ans["V"], atol=1e-9)
    np.testing.assert_array_equal(m0.policy.action, ans["policy"])
    assert abs(m0.objectives["task"] - 0.8) <= 1e-9
    bell = attentional_mdp(model, 0)
    for Pa in bell.P:
        np.testing.assert_allclose(Pa.toarray(), ans["P_bell"], atol=1e-12)
    light = attentional_mdp(model, 1)
    for a, name in enumerate(model.actions):
        np.testing.assert_allclose(light.P[a].toarray(), ans["P_light"][name], atol=1e-12)


# ---------------------------------------------------------------------------- the capture world as a plain DBN
CAPTURE_CASES = {
    "paper-4x4": "paper-4x4",
    "three-agents": dict(rows=2, cols=3, walls=((0, 1),), robot=(0, 0), agents=((0, 2), (1, 0), (1, 2)),
                         modes=((0, 1), (0, 2, 3), (1, 2))),
}


def _capture_spec(case: str) -> Any:
    from solver.model.gridworld import PRESETS, CaptureSpec

    c = CAPTURE_CASES[case]
    return PRESETS[c] if isinstance(c, str) else CaptureSpec(**c)


@pytest.mark.parametrize("case", list(CAPTURE_CASES))
def test_capture_to_factored_transitions(case: str) -> None:
    """The written-out spec and the capture kind compile to the SPEC §6 world (the brute-force joint of
    ``tests.oracles.capture``, a loop over states that uses none of the library's kernels)."""
    from solver.model.gridworld import build_capture
    from solver.model.spec import compile_spec
    from tests.oracles.capture import brute_capture

    cs = _capture_spec(case)
    ref = brute_capture(cs)
    fact = compile_spec(cs.to_factored())
    gen = build_capture(cs)
    assert fact.variables == gen.variables and fact.domains == gen.domains and fact.actions == gen.actions
    for m in (fact, gen):
        for Pm, Pr in zip(m.joint(), ref.P, strict=True):
            assert abs(Pm - Pr).max() <= 1e-12
        np.testing.assert_allclose(m.R[0], ref.R, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(m.terminal, ref.terminal)
    np.testing.assert_array_equal(fact.mu0, gen.mu0)
    np.testing.assert_array_equal(fact.sensing_costs, gen.sensing_costs)
    assert fact.modes == gen.modes and fact.gamma == gen.gamma


@pytest.mark.parametrize("case", list(CAPTURE_CASES))
def test_capture_to_factored_planner_numbers(case: str) -> None:
    """Every SPEC number of the written-out spec equals the same query on the brute-force joint (to 1e-9)."""
    from solver.attention.abstraction import attentional_mdp
    from solver.model.spec import compile_spec
    from solver.planner import Planner
    from tests.oracles.capture import brute_model

    cs = _capture_spec(case)
    pf = Planner(compile_spec(cs.to_factored()))
    pb = Planner(brute_model(cs))
    assert abs(pf.m0().objectives["G"] - pb.m0().objectives["G"]) <= 1e-9
    for T in (1, 2, 3, 4):
        rf, rb = pf.solve(T, (0.7, 0.3)), pb.solve(T, (0.7, 0.3))
        for key in ("G", "I", "K", "weighted"):
            assert abs(rf.objectives[key] - rb.objectives[key]) <= 1e-9 * max(1.0, abs(rb.objectives[key])), key
        np.testing.assert_array_equal(rf.policy.choice, rb.policy.choice)
    # every mode's attentional MDP (parent-closed from the marginal DBN, the others by contraction) equals
    # Agg_k P Proj_k on the brute-force joint
    mf, mb = pf.model, pb.model
    for k in range(len(mf.modes)):
        for Pa, Pb in zip(attentional_mdp(mf, k).P, attentional_mdp(mb, k).P, strict=True):
            assert abs(Pa - Pb).max() <= 1e-12


def test_summary_reports_parent_closed_modes() -> None:
    from dataclasses import replace

    from solver.model.gridworld import PRESETS
    from solver.model.spec import Limits, compile_spec
    from solver.model.transitions import JointTransitions
    from tests.known_models import bell_light_spec

    spec, _ = bell_light_spec()
    m = compile_spec(spec, limits=Limits(max_transitions=8))  # joint needs 16: the DBN operator is kept
    assert type(m.transitions) is DBNTransitions
    s = m.summary()
    assert [(x["name"], x["parent_closed"]) for x in s["modes"]] == [("bell-only", False), ("light-only", True)]
    assert s["n_transitions"] == 16 and s["work_per_sweep"] > 0
    cap = compile_spec(PRESETS["paper-4x4"].to_factored()).summary()
    assert [x["parent_closed"] for x in cap["modes"]] == [True, True]  # {robot, agent_i}: robot' is attended
    # the capture kind is compiled as the same DBN (``capture_dbn``), whichever operator the one rule
    # (``dbn_transitions``) keeps; joint matrices expanded from it still know the DBN they came from
    native = compile_spec(PRESETS["paper-4x4"].to_dict())
    assert [x["parent_closed"] for x in native.summary()["modes"]] == [True, True]
    dbn = native.transitions.dbn if type(native.transitions) is DBNTransitions else native.transitions.structure
    joint = replace(native, transitions=JointTransitions(native.shape, native.transitions.joint(), structure=dbn))
    assert [x["parent_closed"] for x in joint.summary()["modes"]] == [True, True]
    explicit = replace(native, transitions=JointTransitions(native.shape, native.transitions.joint()))
    assert [x["parent_closed"] for x in explicit.summary()["modes"]] == [None, None]  # no structure to read


# ---------------------------------------------------------------------------- the whole pipeline on DBN operators
def dbn_models(seed: int) -> tuple[Any, Any]:
    """The same random MDP twice: on the matrix-free DBN operator, and on the brute-force joint of this file."""
    from solver.model.compiled import AttentionMode, CompiledMDP
    from solver.model.transitions import JointTransitions

    dbn, term = random_dbn(seed, max_vars=3, max_dom=3)
    rng = np.random.default_rng(seed + 5)
    S, n, A = dbn.n_states, dbn.n_vars, dbn.n_actions
    if term.all() or S < 2:
        term = np.zeros(S, dtype=bool)
    R = rng.normal(0.0, 5.0, size=(2, A, S)) * (rng.random((2, A, S)) < 0.8)
    R[:, :, term] = 0.0
    mu0 = np.zeros(S)
    mu0[int(np.flatnonzero(~term)[0])] = 1.0
    modes = tuple(AttentionMode(f"m{k}", tuple(sorted(int(i) for i in rng.permutation(n)[: rng.integers(1, n + 1)])))
                  for k in range(2))
    P = brute_joint(dbn, term)
    common = dict(variables=tuple(f"X{i}" for i in range(n)),
                  domains=tuple(tuple(str(v) for v in range(d)) for d in dbn.shape),
                  actions=tuple(f"a{a}" for a in range(A)), R=R, objectives=("task", "other"), mu0=mu0,
                  terminal=term, gamma=0.9, sensing_costs=rng.uniform(0.5, 3.0, n), modes=modes)
    op = CompiledMDP(transitions=DBNTransitions(dbn, term), **common).validate()  # type: ignore[arg-type]
    joint = CompiledMDP(transitions=JointTransitions(dbn.shape, tuple(sp.csr_matrix(P[a]) for a in range(A))),
                        **common).validate()  # type: ignore[arg-type]
    return op, joint


@pytest.mark.parametrize("seed", [1, 2, 4, 6, 9, 12])
def test_pipeline_on_dbn_operator_matches_storm(seed: int) -> None:
    """M_0, M_k, weighted M_T (values, G/I/K) of a DBN-operator model against Storm on the brute-force joint."""
    pytest.importorskip("stormpy")
    from solver.attention.abstraction import attentional_mdp
    from solver.export import abstract_mdp, countdown_mdp, countdown_policy_rows, flat_mdp
    from solver.planner import Planner
    from tests.oracles.reference import evaluate_rows
    from tests.oracles.storm import discounted as storm_discounted

    op, joint = dbn_models(seed)
    tol = 1e-6
    p, pj = Planner(op), Planner(joint)
    V0 = storm_discounted(flat_mdp(joint), "task", joint.gamma)
    m0 = p.m0()
    assert m0.status.ok
    np.testing.assert_allclose(m0.V, V0, atol=tol * max(1.0, np.abs(V0).max()))
    for k, sub in enumerate(p.subpolicies()):
        Vk = storm_discounted(abstract_mdp(attentional_mdp(joint, k)), "G", joint.gamma)
        np.testing.assert_allclose(sub.value_of_y, Vk, atol=tol * max(1.0, np.abs(Vk).max()))
    for T in (1, 2, 3):
        cd = countdown_mdp(pj.option_model(T))
        cd["rewards"]["w"] = 0.7 * cd["rewards"]["G"] + 0.3 * cd["rewards"]["I"]
        V = storm_discounted(cd, "w", joint.gamma)
        res = p.solve(T, (0.7, 0.3), backend="dp")
        assert res.status.ok
        want = np.where(joint.terminal, 0.0, V[cd["decision_state"]])
        np.testing.assert_allclose(res.values[:, 3], want, atol=tol * max(1.0, np.abs(V).max()))
        X, _ = evaluate_rows(cd, countdown_policy_rows(cd, res.policy.choice), ["G", "I", "F"], joint.gamma)
        s0 = cd["s0"]
        got = [res.objectives[key] for key in "GIK"]
        np.testing.assert_allclose(got, [X[s0, 0], X[s0, 1], X[s0, 2] - X[s0, 1]],
                                   atol=tol * max(1.0, np.abs(X).max()))


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_constrained_on_dbn_operator(seed: int) -> None:
    """A budget query answers the same on the DBN operator as on the brute-force joint (LP on both)."""
    from solver.planner import Planner

    op, joint = dbn_models(seed)
    T = 2
    pj = Planner(joint)
    budget = 0.5 * (pj.solve(T, (1.0, 0.0)).objectives["K"] + pj.solve(T, (0.0, 1.0)).objectives["K"])
    a = Planner(op).constrained(T, "G", [("K", "<=", budget)])
    b = pj.constrained(T, "G", [("K", "<=", budget)])
    assert a.status.ok and b.status.ok, (a.status, b.status)
    assert abs(a.value - b.value) <= 1e-6 * max(1.0, abs(b.value))


@relaxed
@given(seed=seeds)
def test_chain_with_one_action_dependent_factor(factor_form: str, seed: int) -> None:
    """One factor depends on the action (as in the capture world): the gathered chain equals the brute force."""
    from solver.model.dbn import DBNChain

    dbn0, term = random_dbn(seed, max_vars=4)
    rng = np.random.default_rng(seed + 7)
    r = int(rng.integers(dbn0.n_vars))
    factors = tuple(f if i == r else Factor(f.cur_parents, f.next_parents, (f.tables[0],) * dbn0.n_actions)
                    for i, f in enumerate(dbn0.factors))
    dbn = DBN(dbn0.shape, dbn0.n_actions, factors)
    op = DBNTransitions(dbn, term)
    P = brute_joint(dbn, term)
    S = dbn.n_states
    pi = rng.integers(0, dbn.n_actions, size=S)  # reads every variable
    Ppi = P[pi, np.arange(S)]
    V, B = rng.normal(size=S), rng.normal(size=(S, 3))
    c = DBNChain(op, pi, False)
    if dbn.factors[r].action_dependent:
        assert c.gather is not None
        for t in (False, True):
            for blk in (False, True):
                c.folded.use[(t, blk)] = "gather"
    np.testing.assert_allclose(c @ V, Ppi @ V, atol=1e-12)
    np.testing.assert_allclose(c @ B, Ppi @ B, atol=1e-12)
    np.testing.assert_allclose(c.T @ V, Ppi.T @ V, atol=1e-12)
    np.testing.assert_allclose(c.T @ B, Ppi.T @ B, atol=1e-12)
