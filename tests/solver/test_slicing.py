"""Sliced execution of planned contractions (``solver.model.contraction.SlicedContraction``) and transposed plans
(``ContractionPlan.transposed``).

A contraction whose intermediates outgrow a core's cache runs one value of some result labels at a time; an
adjoint contraction runs a forward plan's order backwards.  Checked here against ``numpy.einsum`` on the same
network (an independent contraction), on rings, grids and random networks, with one and two engine threads; the
DBN operator's products under forced slicing are checked against the brute-force joint in
``test_dbn_contractions.py`` (the "sliced" factor form), as are all its transposed products.
"""

from __future__ import annotations

import contextlib
import string
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solver.model.contraction as C
from solver.common.threads import engine_threads, set_threads
from solver.model.dbn import DBNChain

FORCE = {"SLICE_MIN_ELEMENTS": 0, "SLICE_ELEMENTS": 1, "SLICE_MIN_PER_SLICE": 1}


def _einsum(var: list, consts: list[list], out: list, X: np.ndarray, tables: list[np.ndarray]) -> np.ndarray:
    sym = {}
    for lab in [*var, *out, *(lab for c in consts for lab in c)]:
        sym.setdefault(lab, string.ascii_letters[len(sym)])
    eq = ",".join("".join(sym[lab] for lab in t) for t in [var, *consts]) + "->" + "".join(sym[lab] for lab in out)
    return np.einsum(eq, X, *tables, optimize=False)


def _ring(n: int, d: int, rng: np.random.Generator) -> tuple[list, list[list], list, dict, np.ndarray, list]:
    """``out[c_0..] = sum_n X[n_0..] prod_i F_i[c_i, c_{i+1}, n_i]`` (the ring DBN's forward chain product)."""
    consts = [[("c", i), ("c", (i + 1) % n), ("n", i)] for i in range(n)]
    size = {("c", i): d for i in range(n)} | {("n", i): d for i in range(n)}
    var, out = [("n", i) for i in range(n)], [("c", i) for i in range(n)]
    return var, consts, out, size, rng.random((d,) * n), [rng.random((d, d, d)) for _ in range(n)]


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("direction", ["forward", "transposed"])
def test_ring_sliced_equals_einsum(threads: int, direction: str) -> None:
    rng = np.random.default_rng(5)
    var, consts, out, size, X, tables = _ring(5, 4, rng)
    if direction == "transposed":  # the adjoint: X over the current labels, the result over the next ones
        var, out = out, var
    before = engine_threads()
    set_threads(threads)
    try:
        # (unfused steps: a fused pair can cost more flops a slice, and the rule would then keep it whole)
        with mock.patch.multiple(C, FUSE_MAX_ENTRIES=0, **FORCE):
            plan = C.plan_contraction(var, consts, out, size)
            bound = plan.bind_sliced(tables)
            assert isinstance(bound, C.SlicedContraction), plan.slice_labels()
            assert bound.cut and all(lab in out for lab in bound.cut)
            got = bound(X)
        whole = plan.bind(tables)(X)
    finally:
        set_threads(before)
    want = _einsum(var, consts, out, X, tables)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    np.testing.assert_allclose(got, whole, rtol=1e-12, atol=0)


def test_default_thresholds_leave_small_contractions_whole() -> None:
    rng = np.random.default_rng(1)
    var, consts, out, size, X, tables = _ring(4, 4, rng)
    plan = C.plan_contraction(var, consts, out, size)
    assert plan.largest <= C.SLICE_MIN_ELEMENTS
    assert plan.slice_labels() == ()
    assert isinstance(plan.bind_sliced(tables), C.BoundContraction)


def test_only_labels_every_step_carries_are_cut() -> None:
    """A result label that appears only in the last step is not cut (fixing it would repeat the earlier steps)."""
    rng = np.random.default_rng(2)
    d = 6
    # a chain: X[n0, n1, n2] F0[c0, n0] F1[c0, c1, n1] F2[c1, c2, n2]; c2 meets X only at F2
    var = [("n", 0), ("n", 1), ("n", 2)]
    consts = [[("c", 0), ("n", 0)], [("c", 0), ("c", 1), ("n", 1)], [("c", 1), ("c", 2), ("n", 2)]]
    out = [("c", 0), ("c", 1), ("c", 2)]
    size = {lab: d for c in consts for lab in c}
    plan = C.plan_contraction(var, consts, out, size)
    tables = [rng.random(tuple(d for _ in c)) for c in consts]
    X = rng.random((d, d, d))
    with mock.patch.multiple(C, **FORCE):
        cut = plan.slice_labels()
        carried = set(out)
        before = plan.var_labels
        for rs in plan.run_steps:
            kept = {lab for k, lab in enumerate(before) if k not in rs.step.arr_i.pre_sum}
            carried &= kept | set(rs.step.out_labels)
            before = rs.step.out_labels
        assert set(cut) <= carried
        got = plan.bind_sliced(tables)(X)
    np.testing.assert_allclose(got, _einsum(var, consts, out, X, tables), rtol=1e-12, atol=0)


@st.composite
def networks(draw: st.DrawFn) -> tuple[list, list[list], list, dict]:
    """Random DBN-like networks: X over next labels, each factor over one next label and a few current ones."""
    n = draw(st.integers(2, 5))
    size = {}
    for i in range(n):
        d = draw(st.integers(2, 4))
        size[("n", i)] = size[("c", i)] = d
    consts = []
    for i in range(n):
        parents = set(draw(st.lists(st.integers(0, n - 1), min_size=0, max_size=2, unique=True))) | {i}
        consts.append([("c", p) for p in sorted(parents)] + [("n", i)])
    var = [("n", i) for i in range(n)]
    out = [("c", i) for i in range(n)]
    if draw(st.booleans()):
        var, out = out, var
    return var, consts, out, size


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(net=networks(), seed=st.integers(0, 2**32 - 1), threads=st.sampled_from([1, 2]))
def test_random_networks_sliced_equal_einsum(net: tuple, seed: int, threads: int) -> None:
    var, consts, out, size = net
    rng = np.random.default_rng(seed)
    tables = [rng.random(tuple(size[lab] for lab in c)) for c in consts]
    X = rng.random(tuple(size[lab] for lab in var))
    plan = C.plan_contraction(var, consts, out, size)
    before = engine_threads()
    set_threads(threads)
    try:
        with mock.patch.multiple(C, **FORCE):
            got = plan.bind_sliced(tables)(X)
    finally:
        set_threads(before)
    np.testing.assert_allclose(got, _einsum(var, consts, out, X, tables), rtol=1e-11, atol=1e-13)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(net=networks(), seed=st.integers(0, 2**32 - 1), sliced=st.booleans())
def test_transposed_plans_equal_einsum_with_the_forward_steps_reversed(net: tuple, seed: int, sliced: bool) -> None:
    """The adjoint of a forward plan: ``numpy.einsum`` of the network read the other way (the result's labels in,
    the operand's out), and step for step the forward plan's flops and sizes in reverse order."""
    var, consts, out, size = net
    rng = np.random.default_rng(seed)
    tables = [rng.random(tuple(size[lab] for lab in c)) for c in consts]
    fwd = C.plan_contraction(var, consts, out, size)
    plan = fwd.transposed
    assert (plan.var_labels, plan.out_labels, plan.result_labels) == (fwd.out_labels, fwd.var_labels, fwd.var_labels)
    assert [rs.const for rs in plan.run_steps] == [rs.const for rs in reversed(fwd.run_steps)]
    assert [rs.step.flops for rs in plan.run_steps] == [rs.step.flops for rs in reversed(fwd.run_steps)]
    assert plan.flops == pytest.approx(fwd.flops, rel=1e-12)
    # each intermediate holds the labels the forward one holds at the same place (any order)
    before = [fwd.var_labels] + [rs.step.out_labels for rs in fwd.run_steps]
    after = [plan.var_labels] + [rs.step.out_labels for rs in plan.run_steps]
    for k in range(1, len(after) - 1):
        assert set(after[k]) == set(before[len(before) - 1 - k]), k
    Y = rng.random(tuple(size[lab] for lab in out))
    with mock.patch.multiple(C, **FORCE) if sliced else contextlib.nullcontext():
        got = plan.bind_sliced(tables)(Y)
    np.testing.assert_allclose(got, _einsum(out, consts, var, Y, tables), rtol=1e-11, atol=1e-13)
    # the adjoint identity <P^T y, x> = <y, P x>
    X = rng.random(tuple(size[lab] for lab in var))
    assert float(np.vdot(got, X)) == pytest.approx(float(np.vdot(Y, fwd.bind(tables)(X))), rel=1e-11)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(net=networks(), seed=st.integers(0, 2**32 - 1), transposed=st.booleans())
def test_a_plan_at_other_sizes_keeps_its_decisions(net: tuple, seed: int, transposed: bool) -> None:
    """``at_sizes``: at the plan's own sizes the same plan; with a result label at size 1, the same constant nodes
    in the same order, and the slice of the whole contraction at that label's value (against ``numpy.einsum``)."""
    var, consts, out, size = net
    plan = C.plan_contraction(var, consts, out, size)
    if transposed:
        plan = plan.transposed
    var, out = list(plan.var_labels), list(plan.out_labels)
    assert plan.at_sizes(plan.size) == plan
    rng = np.random.default_rng(seed)
    lab = out[int(rng.integers(len(out)))]
    if lab in var:
        return
    v = int(rng.integers(size[lab]))
    one = plan.at_sizes({**plan.size, lab: 1})
    assert [rs.const for rs in one.run_steps] == [rs.const for rs in plan.run_steps]
    tables = [rng.random(tuple(size[x] for x in c)) for c in consts]
    X = rng.random(tuple(size[x] for x in var))
    sub = [t[tuple(slice(v, v + 1) if x == lab else slice(None) for x in c)] for t, c in zip(tables, consts)]
    got = one.bind(sub)(X)
    want = _einsum(var, consts, out, X, tables)[tuple(slice(v, v + 1) if x == lab else slice(None) for x in out)]
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-13)


def _mixed_dbn_spec() -> dict:
    """A DBN of 8 variables of 2..9 values (362,880 states), each on itself, its predecessor and the variable two
    ahead (a ring), next values +-1 (mod) with seeded Dirichlet probabilities per parents and action."""
    rng = np.random.default_rng(0)
    sizes = list(range(2, 10))
    names = [f"X{i}" for i in range(8)]
    trans = {}
    for i in range(8):
        ps = sorted({i, (i - 1) % 8, (i + 2) % 8})
        shp = tuple(sizes[p] for p in ps)
        cpt = {}
        for act in ("a", "b"):
            t = np.zeros(shp + (sizes[i],))
            pr = rng.dirichlet(np.ones(3), size=shp)
            own = np.indices(shp)[ps.index(i)]
            for k, step in enumerate((-1, 0, 1)):
                np.add.at(t, tuple(np.indices(shp)) + ((own + step) % sizes[i],), pr[..., k])
            cpt[act] = t
        trans[names[i]] = {"parents": [names[p] for p in ps], "cpt": cpt}
    return {"kind": "factored", "name": "mixed", "gamma": 0.85,
            "variables": [{"name": v, "values": list(range(d))} for v, d in zip(names, sizes)],
            "actions": ["a", "b"], "transitions": trans,
            "objectives": {"task": {"terms": [{"vars": ["X0"], "table": [0.0, 1.0]}]}},
            "x0": [0] * 8, "sensing_costs": [1.0] * 8,
            "modes": [{"name": "f1", "attended": ["X0", "X1"]}, {"name": "f2", "attended": ["X2", "X3"]}]}


def test_a_held_out_transposed_chain_runs_in_slices_of_its_own_order() -> None:
    """Found on a held-out DBN shape: its transposed sub-policy chain (``P_pi^T mu``, the occupancies' product) has one
    label in every step, but that label's slice planned afresh fell below the search threshold and got a greedy
    order of 4.1x the work, so the product ran whole (2.3x the forward product's time).  A slice now may keep the
    plan's own order (``at_sizes``): exactly its share of the work."""
    from solver.model.spec import compile_spec

    model = compile_spec(_mixed_dbn_spec())
    op = model.transitions
    rng = np.random.default_rng(4)
    policy = rng.integers(2, size=(2, 3))[:, :, None, None, None, None, None, None]  # on X0 and X1
    chain = model.chain(np.broadcast_to(policy, model.shape).reshape(-1).astype(np.int64)).T
    assert isinstance(chain, DBNChain)
    mu = rng.random(model.n_states)
    got = chain @ mu
    assert chain.method(False) == "fold"
    (sliced,) = [b for (key, _), b in chain.folded.bound.items() if key[0] == "fold-bwd"]
    assert isinstance(sliced, C.SlicedContraction)
    assert sliced.inner.flops * C._numel(sliced.cut, sliced.plan.size) == pytest.approx(sliced.plan.flops, rel=1e-12)
    whole = sliced.plan.bind([o.table for o in chain.folded.ops()])(mu.reshape(model.shape)).reshape(-1)
    np.testing.assert_allclose(got, whole, rtol=1e-12, atol=1e-15)
    # and against every action's transposed product with the policy's one-hot selection (the "select" way)
    np.testing.assert_allclose(got, op.apply_policy_transpose(chain.action_of_state, mu), rtol=1e-11, atol=1e-14)


def test_a_block_executes_the_order_its_search_chose() -> None:
    """A plan decided at other sizes (a block's column label at size 1) runs the path that decision found, not a
    second search: opt_einsum's ``RandomGreedy`` tries new seeds on every call, so a second search may return
    another order (simulated here by a search that answers the greedy order after its first call)."""
    class Forgetful(C.oe.RandomGreedy):
        calls = 0

        def __call__(self, inputs, output, size_dict, memory_limit=None):  # type: ignore[no-untyped-def]
            self.calls += 1
            if self.calls > 1:
                return C.oe.paths.greedy(inputs, output, size_dict, memory_limit)
            return super().__call__(inputs, output, size_dict, memory_limit)

    d = 9
    consts = [[("c", i), ("c", (i + 1) % 6), ("c", (i + 3) % 6), ("n", i)] for i in range(6)]
    size = {lab: d for c in consts for lab in c} | {"col": 3}
    var, out = [("n", i) for i in range(6)] + ["col"], [("c", i) for i in range(6)] + ["col"]
    with mock.patch.object(C.oe, "RandomGreedy", Forgetful), mock.patch.object(C, "BRANCH_MAX_OPERANDS", 0):
        C._plan_cached.cache_clear()
        decide = dict(size, col=1)
        alone = C.plan_contraction(var, consts, out, decide)
        block = C.plan_contraction(var, consts, out, size, decide_size=decide)
    C._plan_cached.cache_clear()
    assert [rs.const for rs in block.run_steps] == [rs.const for rs in alone.run_steps]

PLAN_SCRIPT = """
from solver.model.contraction import plan_contraction
# a ring DBN's product (6 variables of 10 values, parents itself and its ring neighbour) and a chain of binary
# variables with shared parents: networks with many equal-cost pairs
ring = [[("x", i), ("x", (i + 1) % 6), ("y", i)] for i in range(6)]
size = {("x", i): 10 for i in range(6)} | {("y", i): 10 for i in range(6)}
print(repr(plan_contraction([("y", i) for i in range(6)], ring, [("x", i) for i in range(6)], size).run_steps))
binary = [[("x", i), ("x", (i + 3) % 14), ("x", (i + 7) % 14), ("y", i)] for i in range(14)]
size = {("x", i): 2 for i in range(14)} | {("y", i): 2 for i in range(14)}
print(repr(plan_contraction([("y", i) for i in range(14)], binary, [("x", i) for i in range(14)], size).run_steps))
"""


def test_a_network_is_planned_the_same_in_every_process() -> None:
    """opt_einsum breaks ties by the iteration order of sets of index names, which for strings follows the
    process's hash seed: the planner names indices by integers, so one network gets one plan whatever the seed
    (before, half the ring DBN's plans changed from one process to the next)."""
    import os
    import subprocess
    import sys

    outs = set()
    for seed in ("1", "2", "3", "4"):
        env = dict(os.environ, PYTHONHASHSEED=seed)
        run = subprocess.run([sys.executable, "-c", PLAN_SCRIPT], env=env, capture_output=True, text=True, timeout=300,
                             check=True)
        outs.add(run.stdout)
    assert len(outs) == 1
