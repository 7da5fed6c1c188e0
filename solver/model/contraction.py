"""Planned tensor contractions of one variable operand with constant factors, executed at BLAS speed.

Every product of the matrix-free DBN operator (``solver.model.dbn``) is one contraction
``out[o...] = sum_{rest} X[l_X...] * F_1[l_1...] * ... * F_n[l_n...]`` of a state-sized operand ``X`` (a value
vector, a block of columns, a measure) with the model's small constant factors (CPTs, folded policies).  This
module does it in two stages:

* ``plan_contraction`` -- from labels and sizes alone: the pairwise order chosen by ``opt_einsum``'s optimiser on
  the actual sizes, and for every step a recipe (which axes to sum first, how to view both operands as a batched
  matrix product, which operand stays in place).  Steps between constants only are marked: they are done once,
  when the plan is bound to arrays.  ``flops`` counts the steps that touch ``X``, as they are executed.
* ``ContractionPlan.bind`` -- with the constant arrays: the constant-only steps done once, and each constant that
  meets ``X`` pre-arranged in the layout its step reads.  The bound contraction is then a short list of batched
  ``numpy.matmul`` calls on views of ``X``'s intermediates (a copy only where no view exists), with no label logic
  left at call time.

A constant factor that is very sparse may be applied as a block-diagonal sparse matrix instead (the capture world's
robot kernel: 3 non-zeros in rows of 111); the flop count then counts its non-zeros.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import opt_einsum as oe
import scipy.sparse as sp

from ..common.threads import cuts, engine_threads, ensure_blas, parallel_map
from .permute import permuted

__all__ = ["BoundContraction", "ContractionPlan", "SlicedContraction", "plan_contraction"]

Label = Hashable

# A constant this sparse (and this large) meets ``X`` as a block-diagonal sparse matrix: scipy's sparse products
# run several times fewer flops a second than BLAS here, so only very sparse factors gain.
SPARSE_DENSITY = 0.1
SPARSE_MIN_ENTRIES = 512
# The optimisers of opt_einsum tried on every network (its exact dynamic programme took 0.65 s on a SysAdmin
# policy chain of 11 operands, too slow to run for each chain): the greedy search always; when the greedy plan
# costs more than ``SEARCH_MIN_FLOPS`` an execution (a search of ~10-50 ms then pays for itself within a few
# products), also randomised greedy searches (seeded by their run number: deterministic) and the branch-and-bound
# search up to ``BRANCH_MAX_OPERANDS`` operands.  They minimise the flops of every step; the plan kept is the one
# cheapest in what is done per execution (``_cost``): the steps that touch ``X``, plus a fixed cost per step.
SEARCH_MIN_FLOPS = 1e7
RANDOM_GREEDY_TRIALS = 16
BRANCH_MAX_OPERANDS = 12
# The fixed cost of one executed step (numpy call overhead, ~5 us), in flops at the machine's rate here.
STEP_OVERHEAD_FLOPS = 5e4


def _numel(labels: Sequence[Label], size: dict[Label, int]) -> int:
    n = 1
    for lab in labels:
        n *= size[lab]
    return n


@dataclass(frozen=True)
class _Arrange:
    """How to view an operand with labels ``labels`` as a 3-D array ``(g0, g1, g2)``:
    ``A.sum(axis=pre_sum).reshape(pre).transpose(perm).reshape(post)`` (``copy`` if that cannot be a view)."""

    pre_sum: tuple[int, ...]
    pre: tuple[int, ...]
    perm: tuple[int, ...]
    post: tuple[int, ...]
    copy: bool

    def __call__(self, A: np.ndarray) -> np.ndarray:
        if self.pre_sum:
            A = A.sum(axis=self.pre_sum)
        if self.copy:  # (a transposing copy at memory speed, solver.model.permute)
            return permuted(A.reshape(self.pre), self.perm).reshape(self.post)
        return A.reshape(self.pre).transpose(self.perm).reshape(self.post)


def _arrange(labels: list[Label], drop: set[Label], groups: Sequence[list[Label]], size: dict[Label, int],
             allow_view: bool) -> _Arrange:
    """Sum the ``drop`` labels, then lay the others out as ``groups`` (each group flattened, in order).

    Where the operand's own order has each group as one contiguous run (any order of the runs), the result is a
    view: the runs are reshaped, then permuted; otherwise a full transpose (numpy copies on the last reshape)."""
    pre_sum = tuple(k for k, lab in enumerate(labels) if lab in drop)
    kept = [lab for lab in labels if lab not in drop]
    post = tuple(_numel(g, size) for g in groups)
    which = {lab: gi for gi, g in enumerate(groups) for lab in g}
    runs: list[int] = []
    for lab in kept:
        if not runs or runs[-1] != which[lab]:
            runs.append(which[lab])
    in_order = [lab for gi in runs for lab in groups[gi]]
    if allow_view and len(set(runs)) == len(runs) and in_order == kept:
        missing = [gi for gi in range(len(groups)) if gi not in runs]
        order = runs + missing  # empty groups are axes of length 1: put them anywhere
        pre = tuple(post[gi] for gi in order)
        perm = tuple(order.index(gi) for gi in range(len(groups)))
        return _Arrange(pre_sum, pre, perm, post, False)
    pre = tuple(size[lab] for lab in kept)
    full = [lab for g in groups for lab in g]
    perm = tuple(kept.index(lab) for lab in full)
    return _Arrange(pre_sum, pre, perm, post, perm != tuple(range(len(perm))))


@dataclass(frozen=True)
class _Step:
    """One pairwise contraction: ``C[batch, m, n] = sum_c A[batch, m, c] B[batch, c, n]`` on arranged views.

    Operand ``i`` (the first: ``X``'s intermediate in a step on ``X``) is viewed by ``arr_i``, operand ``j`` by
    ``arr_j``; ``i_is_left``: ``i`` is the left factor of the matmul (``False`` where its unit-stride axis is its
    kept one, so the product is taken the other way round).  ``runtime``: the step involves ``X``."""

    runtime: bool
    arr_i: _Arrange
    arr_j: _Arrange
    i_is_left: bool
    out_labels: tuple[Label, ...]
    out_shape: tuple[int, ...]
    flops: float          # 2 x multiply-adds as executed (dense), before any sparse substitution
    sparse_groups: tuple[tuple[Label, ...], ...] | None  # (batch, con, kb) of a sparse constant j, else None


def _pair_step(la: list[Label], lb: list[Label], keep: set[Label], size: dict[Label, int],
               runtime_i: bool, runtime_j: bool, sparse_j: bool, hint: dict[Label, int | None] | None = None
               ) -> _Step:
    """The recipe contracting operand ``i`` (labels ``la``) with ``j`` (``lb``); ``keep``: labels still needed;
    ``hint``: the labels' roles in the next step (``_layout_for_next``)."""
    drop_a = {lab for lab in la if lab not in lb and lab not in keep}
    drop_b = {lab for lab in lb if lab not in la and lab not in keep}
    batch = [lab for lab in la if lab in lb and lab in keep]
    con = [lab for lab in la if lab in lb and lab not in keep]
    ka = [lab for lab in la if lab not in lb and lab not in drop_a]
    kb = [lab for lab in lb if lab not in la and lab not in drop_b]
    nb, nc, nka, nkb = (_numel(g, size) for g in (batch, con, ka, kb))
    flops = 2.0 * nb * nc * nka * nkb
    runtime = runtime_i or runtime_j
    if runtime and sparse_j and not runtime_j and not drop_b:
        # A sparse constant: C[(b, kb), ka] = blockdiag_b(B[b, kb, c]) @ A[(b, c), ka]
        arr_i = _arrange(la, drop_a, [batch, con, ka], size, allow_view=True)
        arr_j = _Arrange((), (1,), (0,), (1,), False)  # unused: the block matrix is built at bind time
        out = tuple(batch + kb + ka)
        return _Step(runtime, arr_i, arr_j, True, out, tuple(size[lab] for lab in out), flops,
                     (tuple(batch), tuple(con), tuple(kb)))
    # The big operand (the runtime one) is kept in place where a view allows it: its unit-stride group decides
    # the orientation (``c`` last: A @ B; ``m`` last: B^T-side product).  Constants are arranged once at bind.
    big_is_i = runtime_i or not runtime_j
    lbig, lsmall = (la, lb) if big_is_i else (lb, la)
    dbig, dsmall = (drop_a, drop_b) if big_is_i else (drop_b, drop_a)
    kbig, ksmall = (ka, kb) if big_is_i else (kb, ka)
    kept_big = [lab for lab in lbig if lab not in dbig]
    last = kept_big[-1] if kept_big else None
    swapped = last is not None and last in kbig and last not in con
    if hint is not None:
        view = _arrange(lbig, dbig, [batch, con, kbig] if swapped else [batch, kbig, con], size, True)
        batch, kbig, con, ksmall, swapped = _layout_for_next(batch, kbig, con, ksmall, swapped, not view.copy, hint)
    if swapped:
        # small(b, ksmall, c) @ big(b, c, kbig): the output is (b, ksmall, kbig)
        arr_big = _arrange(lbig, dbig, [batch, con, kbig], size, allow_view=True)
        arr_small = _arrange(lsmall, dsmall, [batch, ksmall, con], size, allow_view=False)
        big_left = False
        out = tuple(batch + ksmall + kbig)
    else:
        arr_big = _arrange(lbig, dbig, [batch, kbig, con], size, allow_view=True)
        arr_small = _arrange(lsmall, dsmall, [batch, con, ksmall], size, allow_view=False)
        big_left = True
        out = tuple(batch + kbig + ksmall)
    arr_i, arr_j = (arr_big, arr_small) if big_is_i else (arr_small, arr_big)
    i_is_left = big_left if big_is_i else not big_left
    return _Step(runtime, arr_i, arr_j, i_is_left, out, tuple(size[lab] for lab in out), flops, None)


_RANKINGS = tuple(itertools.permutations(range(3)))


def _layout_for_next(batch: list[Label], kbig: list[Label], con: list[Label], ksmall: list[Label], swapped: bool,
                     view: bool, hint: dict[Label, int | None]
                     ) -> tuple[list[Label], list[Label], list[Label], list[Label], bool]:
    """Orders of the groups (and the orientation) that leave the result in a layout the next step can view.

    ``hint``: each label's role in the next step (0 batch, 1 contracted, 2 kept from this side, ``None`` summed
    before it).  The next step views its operand when each role is one run in memory and the last run is not
    the batch.  Where this step views its own operand, only ``ksmall`` (the constant's side) can be reordered;
    where it copies anyway, every group and the orientation are free.  Unchanged when no choice works."""
    def ranked(group: list[Label], rank: tuple[int, ...]) -> list[Label]:
        return sorted(group, key=lambda lab: -1 if hint.get(lab) is None else rank[hint[lab]])  # type: ignore[index]

    def ok(seq: list[Label], rank: tuple[int, ...]) -> bool:
        r = [rank[hint[lab]] for lab in seq if hint.get(lab) is not None]  # type: ignore[index]
        return r == sorted(r) and (not r or r[-1] != rank[0] or all(x == rank[0] for x in r))

    orients = [swapped] if view else [swapped, not swapped]
    for rank in _RANKINGS:
        for sw in orients:
            b, kb_, ks = (batch, kbig, ranked(ksmall, rank)) if view else (
                ranked(batch, rank), ranked(kbig, rank), ranked(ksmall, rank))
            seq = b + ks + kb_ if sw else b + kb_ + ks
            if ok(seq, rank):
                return b, kb_, con, ks, sw
    return batch, kbig, con, ksmall, swapped


@dataclass(frozen=True)
class _ConstStep:
    """A product of two constants (done once, at bind time): node ``a`` times node ``b`` gives node ``new``."""

    a: int
    b: int
    new: int
    step: _Step


@dataclass(frozen=True)
class _RunStep:
    """A step on ``X``'s intermediate with the constant node ``const``."""

    const: int
    step: _Step
    sparse_source: int  # the original constant applied as a sparse block matrix, or -1


@dataclass(frozen=True)
class ContractionPlan:
    """The planned contraction (labels and sizes only): see the module docstring.

    Attributes
    ----------
    flops
        Floating-point operations of one execution (2 per multiply-add of the steps that touch ``X``; a sparse
        step counts 2 per stored entry it multiplies), the work actually done.
    writes
        Elements written per execution (each step's result, and the copies made where a view is impossible).
    largest
        Elements of the largest intermediate that depends on ``X``.
    n_steps
        Steps done per execution (each one or two numpy calls).
    result_labels
        The labels of the result in its memory order: ``out_labels``, or the order the last step leaves (plans
        made with ``any_order``, for intermediates whose layout the caller does not fix).
    """

    var_labels: tuple[Label, ...]
    const_labels: tuple[tuple[Label, ...], ...]
    out_labels: tuple[Label, ...]
    result_labels: tuple[Label, ...]
    size: dict[Label, int]
    const_steps: tuple[_ConstStep, ...]
    run_steps: tuple[_RunStep, ...]
    final_sum: tuple[int, ...]
    final_perm: tuple[int, ...] | None
    broadcast: tuple[int, ...] | None  # out shape with 1 for labels no operand carried, when there are any
    flops: float
    writes: float
    largest: int
    n_steps: int
    const_density: tuple[float, ...]
    const_sparse: tuple[bool, ...]

    @property
    def cost(self) -> float:
        """The time model the planner minimises, in flops: flops, writes and a fixed cost per step."""
        return self.flops + WRITE_FLOPS * self.writes + STEP_OVERHEAD_FLOPS * self.n_steps

    def first_steps(self, k: int) -> tuple[float, float]:
        """Flops and time-model cost of the first ``k`` steps on ``X`` alone (a caller that stops there)."""
        steps = self.run_steps[:k]
        return (sum(rs.step.flops for rs in steps),  # (a sparse step's count: its dense one, an upper bound)
                sum(_step_cost(rs.step) for rs in steps))

    @functools.cached_property
    def transposed(self) -> ContractionPlan:
        """The transposed contraction -- an operand with the labels of this plan's result contracted with the same
        constants to this plan's operand labels -- meeting the same constant nodes in the reverse order.

        After the nodes ``C_n .. C_k`` it holds exactly the labels this plan holds before ``C_k`` (a label is kept
        when some node met and some node not yet met, or the operand and the result, carry it: the same test read
        from either end), so each step has the flops and sizes of its forward step: the order the optimiser chose
        for one direction serves both (planned on its own, the transposed network got orders of equal flops whose
        steps were batches of 1,000 tiny products, 1.8x slower on the ring DBN of 1e6 states).  Its layouts are
        chosen for its own direction; its result comes in the operand's label order."""
        labels, holds, const_steps = self._const_nodes(self.out_labels)
        chain = [rs.const for rs in reversed(self.run_steps)]
        return _assemble(self.out_labels, self.const_labels, self.var_labels, self.size, self.const_density,
                         self.const_sparse, False, labels, holds, const_steps, chain)

    def _const_nodes(self, first: Sequence[Label], size: dict[Label, int] | None = None
                     ) -> tuple[dict[int, list[Label]], dict[int, frozenset[int]], list[_ConstStep]]:
        """The nodes of this plan's constant tree: each node's labels (node 0, the operand, labelled ``first``), the
        original terms each holds, and the products that build them -- as planned, or worked out again at other
        label sizes (``size``)."""
        terms = [list(first), *self.const_labels]
        labels: dict[int, list[Label]] = {k: list(t) for k, t in enumerate(terms)}
        holds: dict[int, frozenset[int]] = {k: frozenset([k]) for k in range(len(terms))}
        carried = set(self.var_labels).union(*(set(c) for c in self.const_labels))
        keep_outside = _keep_outside(terms, {lab for lab in self.out_labels if lab in carried})
        const_steps: list[_ConstStep] = []
        for cs in self.const_steps:
            holds[cs.new] = holds[cs.a] | holds[cs.b]
            if size is not None:
                st = _pair_step(labels[cs.a], labels[cs.b], keep_outside(holds[cs.new]), size, False, False, False)
                cs = _ConstStep(cs.a, cs.b, cs.new, st)
            labels[cs.new] = list(cs.step.out_labels)
            const_steps.append(cs)
        return labels, holds, const_steps

    def at_sizes(self, size: dict[Label, int]) -> ContractionPlan:
        """This plan's decisions (the order it meets the constant nodes, their products and fusions) executed at
        other label sizes (``size``: every label of the plan): its steps' layouts and counts at those sizes."""
        labels, holds, const_steps = self._const_nodes(self.var_labels, size)
        return _assemble(self.var_labels, self.const_labels, self.out_labels, dict(size), self.const_density,
                         self.const_sparse, self.result_labels != self.out_labels, labels, holds, const_steps,
                         [rs.const for rs in self.run_steps])

    def bind(self, consts: Sequence[np.ndarray]) -> BoundContraction:
        """The plan with its constant arrays (``consts`` in the order of ``const_labels``)."""
        return BoundContraction(self, consts)

    def bind_sliced(self, consts: Sequence[np.ndarray]) -> BoundContraction | SlicedContraction:
        """``bind``, run in slices where ``slice_labels`` finds labels to fix (``SlicedContraction``); callers that
        execute a plan step by step bind it whole."""
        # (a plan whose result comes in another order than ``out_labels``, ``any_order``, is kept whole)
        labels = self.slice_labels() if self.result_labels == self.out_labels else ()
        # the longest run of the labels (in their order) whose sliced plan does no more work than the whole one
        for k in range(len(labels), 0, -1):
            cut = labels[:k]
            if _numel(cut, self.size) < 2:
                break
            inner = self._inner(cut)
            if inner is not None:
                return SlicedContraction(self, inner, cut, consts)
        return BoundContraction(self, consts)

    def _inner(self, cut: Sequence[Label]) -> ContractionPlan | None:
        """The plan of one slice with the labels ``cut`` fixed, if all the slices together do no more work than the
        whole plan (``SLICE_FLOPS_SLACK``) and it has no sparse step: the cheaper (time model) of the network
        without them planned afresh and of this plan's own order and fusions with them at size 1 (``at_sizes``:
        a slice then does exactly its share of every step that carries them; planned afresh, a slice's smaller
        network may fall below ``SEARCH_MIN_FLOPS`` and get only the greedy order: 4.1x the work on one DBN)."""
        n = _numel(cut, self.size)
        fresh = plan_contraction([lab for lab in self.var_labels if lab not in cut],
                                 [[lab for lab in c if lab not in cut] for c in self.const_labels],
                                 [lab for lab in self.out_labels if lab not in cut], self.size)
        same = self.at_sizes({**self.size, **{lab: 1 for lab in cut}})
        ok = [p for p in (fresh, same) if p.flops * n <= SLICE_FLOPS_SLACK * self.flops and p.run_steps
              and not p.run_steps_sparse and p.result_labels == p.out_labels]
        return min(ok, key=lambda p: p.cost) if ok else None

    @property
    def run_steps_sparse(self) -> bool:
        """Whether a step on ``X`` applies a sparse constant."""
        return any(rs.sparse_source >= 0 for rs in self.run_steps)

    def slice_labels(self) -> tuple[Label, ...]:
        """The labels a sliced execution fixes (``SLICE_MIN_ELEMENTS``): labels of the result, not of ``X``, that
        every step on ``X`` carries (fixing one then divides every step's work: the flops stay the same, and the
        slices write disjoint parts of the result), the largest first, until a slice's largest intermediate is at most
        ``SLICE_ELEMENTS``; none for a plan with a sparse step or a broadcast result.  (Labels summed over were
        tried too: each slice then adds a whole result, and the SysAdmin 3 chains ran slower, 1.36x.)"""
        if self.largest <= SLICE_MIN_ELEMENTS or self.run_steps_sparse or self.broadcast is not None:
            return ()
        present = set(self.out_labels) - set(self.var_labels)  # (X then is the same in every slice)
        before: tuple[Label, ...] = self.var_labels
        for rs in self.run_steps:
            st = rs.step
            kept = {lab for k, lab in enumerate(before) if k not in st.arr_i.pre_sum}
            present &= kept | set(st.out_labels)
            before = st.out_labels
        cut: list[Label] = []
        per = self.largest
        for lab in sorted(present, key=lambda lab: (-self.size[lab], repr(lab))):
            d = self.size[lab]
            if per <= SLICE_ELEMENTS or d < 2 or per // d < SLICE_MIN_PER_SLICE:
                continue
            cut.append(lab)
            per //= d
        return tuple(cut)


# One element written (a step's result or a copy: memory traffic), in flops at the machine's BLAS rate here
# (a 2e6-element transposing copy took 5.7 ms, a (1e5, 10) x (10, 10) tensordot ran 13.5 Gflop/s).
WRITE_FLOPS = 24.0
# Two consecutive steps on ``X`` are fused (their constants multiplied once, at bind time) when that lowers the
# time model and the fused constant has at most this many entries: binary variables otherwise cost one pass
# over the whole intermediate each for a 2 x 2 product.
FUSE_MAX_ENTRIES = 1 << 18
# A step whose result has this many elements is split into one piece per engine thread (``_matmul``): numpy's
# batched ``matmul`` runs its batch on one thread, and BLAS itself is held to one (``solver.common.threads``).
# Below it the hand-over costs more than it saves (the capture world 7x6's sparse steps of 62k-250k elements ran
# 0.86-1.11 ms a sweep split in two against 0.68-0.70 ms whole).
SPLIT_MIN_ELEMENTS = 1 << 18


# A contraction whose largest intermediate has more than ``SLICE_MIN_ELEMENTS`` elements (2 MB: twice a core's L2
# here, which has 1 MB of L2 a core and 32 MB of L3) is run in slices (``bind_sliced``): result labels every step
# carries are fixed one value at a time, so that each slice's intermediates have at most about ``SLICE_ELEMENTS``
# (1 MB): the steps are bound by memory, and a slice's pass stays in the core's cache.  Same flops.  Measured A/B
# (paired, alternated; load 2.5-7): a sub-policy chain of the ring DBN of 1e6 states (five steps over 1e7-element
# intermediates) 0.67x, of the ring of 1e5 (1e6-element intermediates, which fit L3) 0.42x forward and 0.54x
# transposed, of Game of Life 4 (2^18-element ones) 0.52x / 0.56x; slower again in 1,000 slices of 1e4 (the
# per-step cost): hence at least ``SLICE_MIN_PER_SLICE`` elements a slice.
SLICE_MIN_ELEMENTS = 1 << 18
SLICE_ELEMENTS = 1 << 17
SLICE_MIN_PER_SLICE = 1 << 16
SLICE_FLOPS_SLACK = 1.02  # a sliced plan may do this much more work than the whole one (else it is not sliced)


def plan_contraction(var_labels: Sequence[Label], const_labels: Sequence[Sequence[Label]],
                     out_labels: Sequence[Label], size: dict[Label, int],
                     const_density: Sequence[float] | None = None,
                     memory_limit: int | None = None, any_order: bool = False,
                     decide_size: dict[Label, int] | None = None) -> ContractionPlan:
    """Plan ``out = contract(X, consts...)`` (labels: hashable names; ``size`` of every label).

    ``const_density``: the fraction of non-zeros of each constant (a sparse constant meeting ``X`` is applied as a
    sparse matrix when that is cheaper).  ``memory_limit``: largest intermediate in elements, passed to the
    optimiser.  ``any_order``: the result may come in any order of the output labels (``result_labels``), which
    saves the final transposing copy.  ``decide_size``: sizes the order and the fusions are chosen on (default
    ``size``): a block of columns planned with its column label at size 1 is executed in the same order as one
    column alone, so that every column's sums are those of the column alone.  Plans are remembered (the same
    network is planned once per process).
    """
    var_labels = tuple(var_labels)
    const_labels = tuple(tuple(c) for c in const_labels)
    out_labels = tuple(out_labels)
    used = set(var_labels).union(out_labels, *const_labels)
    sizes = tuple(sorted(((lab, int(size[lab])) for lab in used), key=repr))
    dsize = size if decide_size is None else decide_size
    dsizes = tuple(sorted(((lab, int(dsize[lab])) for lab in used), key=repr))
    density = tuple(float(d) for d in const_density) if const_density is not None else (1.0,) * len(const_labels)
    # the sparse rule's thresholds are read here, so a changed threshold is a different plan
    sparse = tuple(_numel(c, size) >= SPARSE_MIN_ENTRIES and d <= SPARSE_DENSITY for c, d in zip(const_labels, density))
    return _plan_cached(var_labels, const_labels, out_labels, sizes, dsizes, density, sparse, memory_limit,
                        any_order)


@functools.lru_cache(maxsize=4096)
def _plan_cached(var_labels: tuple[Label, ...], const_labels: tuple[tuple[Label, ...], ...],
                 out_labels: tuple[Label, ...], sizes: tuple[tuple[Label, int], ...],
                 dsizes: tuple[tuple[Label, int], ...], density: tuple[float, ...], sparse: tuple[bool, ...],
                 memory_limit: int | None, any_order: bool) -> ContractionPlan:
    size, dsize = dict(sizes), dict(dsizes)
    args = (var_labels, const_labels, out_labels, density, sparse, memory_limit, any_order)
    best = _plan_path(*args, dsize, dsize, "greedy")
    chosen: object = "greedy"
    if best.cost > SEARCH_MIN_FLOPS:
        more: list[object] = [oe.RandomGreedy(max_repeats=RANDOM_GREEDY_TRIALS)]
        if 1 + len(const_labels) <= BRANCH_MAX_OPERANDS:
            more.append("branch-2")
        for optimize in more:
            plan = _plan_path(*args, dsize, dsize, optimize)
            if plan.cost < best.cost:
                best, chosen = plan, optimize
    if dsize == size:
        return best
    if isinstance(chosen, oe.paths.PathOptimizer):  # its best path (searched again, it would try new seeds)
        chosen = tuple(tuple(pair) for pair in chosen.path)
    return _plan_path(*args, size, dsize, chosen)  # the same decisions, executed at the real sizes


def _search_path(terms: Sequence[Sequence[Label]], out: Sequence[Label], size: dict[Label, int], optimize: object,
                 memory_limit: int | None) -> list[tuple[int, ...]]:
    """opt_einsum's pairwise order (its linear path format) for the network ``terms -> out``, by the optimiser
    ``optimize`` (a name or a ``PathOptimizer``), on integer index names numbered in order of appearance.

    Its searches break ties between equal-cost pairs by the iteration order of sets of indices; for its usual
    one-character string names that order follows the process's hash seed, so the same network was planned
    differently from one process to the next (8 of the 16 distinct plans of the ring DBN of 1e6 states, some
    SysAdmin 3 plans 18% apart in flops).  Small integers hash to themselves: the same plan in every process."""
    if isinstance(optimize, tuple):  # a path found before (``_plan_cached``)
        return list(optimize)
    if len(terms) <= 2:
        return [tuple(range(len(terms)))]
    index: dict[Label, int] = {}
    for t in terms:
        for lab in t:
            index.setdefault(lab, len(index))
    inputs = [frozenset(index[lab] for lab in t) for t in terms]
    output = frozenset(index[lab] for lab in out)
    sizes = {i: int(size[lab]) for lab, i in index.items()}
    search = optimize if isinstance(optimize, oe.paths.PathOptimizer) else oe.paths.get_path_fn(str(optimize))
    return list(search(inputs, output, sizes, memory_limit))


def _ssa(path: Sequence[tuple[int, ...]], n: int) -> list[tuple[int, int]]:
    """opt_einsum's path (positions in a list that loses the pair and gains the result at its end) as pairs of
    node ids (``0..n-1`` the terms, ``n, n+1, ...`` the results in order); a lone operand keeps its id."""
    ids = list(range(n))
    out: list[tuple[int, int]] = []
    nxt = n
    for pair in path:
        if len(pair) == 1:
            (k,) = pair
            ids = [x for q, x in enumerate(ids) if q != k] + [ids[k]]
            continue
        i, j = sorted(pair)
        a, b = ids[i], ids[j]
        ids = [x for q, x in enumerate(ids) if q not in (i, j)] + [nxt]
        out.append((a, b))
        nxt += 1
    return out


def _plan_path(var_labels: tuple[Label, ...], const_labels: tuple[tuple[Label, ...], ...],
               out_labels: tuple[Label, ...], density: tuple[float, ...], sparse_const: tuple[bool, ...],
               memory_limit: int | None, any_order: bool, size: dict[Label, int], dsize: dict[Label, int],
               optimize: object) -> ContractionPlan:
    """One plan: the order by ``optimize`` and the fusions, both decided on ``dsize``; the steps at ``size``."""
    carried = set(var_labels).union(*(set(c) for c in const_labels))
    out_present = tuple(lab for lab in out_labels if lab in carried)
    terms = [var_labels] + list(const_labels)
    n = len(terms)
    pairs = _ssa(_search_path(terms, out_present, dsize, optimize, memory_limit), n) if n > 1 else []
    # Which original terms each node holds; the constant tree (every pair not involving X's side) and the chain
    # of constants X meets, in order.
    holds: dict[int, frozenset[int]] = {k: frozenset([k]) for k in range(n)}
    runtime = {0}
    const_pairs: list[tuple[int, int, int]] = []
    chain: list[int] = []
    for k, (a, b) in enumerate(pairs):
        new = n + k
        holds[new] = holds[a] | holds[b]
        if a in runtime or b in runtime:
            runtime.add(new)
            chain.append(b if a in runtime else a)
        else:
            const_pairs.append((a, b, new))
    out_set = set(out_present)

    keep_outside = _keep_outside(terms, out_set)
    labels: dict[int, list[Label]] = {k: list(t) for k, t in enumerate(terms)}
    const_steps: list[_ConstStep] = []
    for a, b, new in const_pairs:
        st = _pair_step(labels[a], labels[b], keep_outside(holds[new]), size, False, False, False)
        labels[new] = list(st.out_labels)
        const_steps.append(_ConstStep(a, b, new, st))
    # Fuse consecutive steps on X while the time model says so (their constants multiplied at bind time).
    nxt_id = n + len(pairs)
    # every round replays the chain and tries each fusion: most of those steps are the last round's
    memo: dict[tuple[Any, ...], _Step] = {}
    while len(chain) >= 2:
        steps, _ = _replay(chain, labels, holds, var_labels, keep_outside, dsize, sparse_const, density, n, memo)
        best_gain, best_k = 0.0, -1
        for k in range(len(chain) - 1):
            c1, c2 = chain[k], chain[k + 1]
            if any(_sparse_node(c, sparse_const, n) for c in (c1, c2)):
                continue
            merged_holds = holds[c1] | holds[c2]
            keep_m = keep_outside(merged_holds)
            mlabels = [lab for lab in dict.fromkeys(labels[c1] + labels[c2]) if lab in keep_m]
            if _numel(mlabels, dsize) > FUSE_MAX_ENTRIES:
                continue
            la = list(var_labels) if k == 0 else list(steps[k - 1].step.out_labels)
            inside = holds[0].union(*(holds[c] for c in chain[: k + 2]))
            fused = _step_on_x(memo, la, mlabels, keep_outside(inside), dsize, False, None)
            gain = _step_cost(steps[k].step) + _step_cost(steps[k + 1].step) - _step_cost(fused)
            if gain > best_gain:
                best_gain, best_k = gain, k
        if best_k < 0:
            break
        c1, c2 = chain[best_k], chain[best_k + 1]
        new = nxt_id
        nxt_id += 1
        holds[new] = holds[c1] | holds[c2]
        st = _pair_step(labels[c1], labels[c2], keep_outside(holds[new]), size, False, False, False)
        labels[new] = list(st.out_labels)
        const_steps.append(_ConstStep(c1, c2, new, st))
        chain[best_k: best_k + 2] = [new]
    return _assemble(var_labels, const_labels, out_labels, size, density, sparse_const, any_order, labels, holds,
                     const_steps, chain)


def _assemble(var_labels: tuple[Label, ...], const_labels: tuple[tuple[Label, ...], ...],
              out_labels: tuple[Label, ...], size: dict[Label, int], density: tuple[float, ...],
              sparse_const: tuple[bool, ...], any_order: bool, labels: dict[int, list[Label]],
              holds: dict[int, frozenset[int]], const_steps: list[_ConstStep], chain: list[int]) -> ContractionPlan:
    """The plan that meets the constant nodes of ``chain`` in that order (the nodes built by ``const_steps``: their
    ``labels`` and the original terms each ``holds``, term 0 being ``X``): its steps on ``X``, its counts, its final
    sums and order."""
    terms = [var_labels] + list(const_labels)
    n = len(terms)
    carried = set(var_labels).union(*(set(c) for c in const_labels))
    out_present = tuple(lab for lab in out_labels if lab in carried)
    out_set = set(out_present)

    keep_outside = _keep_outside(terms, out_set)
    run_steps, result = _replay(chain, labels, holds, var_labels, keep_outside, size, sparse_const, density, n)
    flops = writes = 0.0
    largest = _numel(var_labels, size)
    for rs in run_steps:
        st = rs.step
        if rs.sparse_source >= 0:
            nka = _numel([lab for lab in st.out_labels if lab not in terms[rs.sparse_source]], size)
            flops += 2.0 * density[rs.sparse_source - 1] * _numel(terms[rs.sparse_source], size) * nka
        else:
            flops += st.flops
        out_n = float(np.prod(st.out_shape, dtype=np.float64))
        writes += out_n + (float(np.prod(st.arr_i.pre, dtype=np.float64)) if st.arr_i.copy else 0.0)
        largest = max(largest, int(out_n))
    final = list(result)
    final_sum = tuple(k for k, lab in enumerate(final) if lab not in out_set)
    final = [lab for lab in final if lab in out_set]
    broadcast = None
    if any_order and len(out_present) == len(out_labels):
        result_labels, final_perm = tuple(final), None
    else:
        perm = tuple(final.index(lab) for lab in out_present)
        final_perm = None if perm == tuple(range(len(perm))) else perm
        result_labels = out_labels
        if final_perm is not None:
            writes += float(_numel(out_present, size))
        if len(out_present) != len(out_labels):
            broadcast = tuple(size[lab] if lab in carried else 1 for lab in out_labels)
    return ContractionPlan(var_labels, const_labels, out_labels, result_labels, dict(size), tuple(const_steps),
                           tuple(run_steps), final_sum, final_perm, broadcast, flops, writes, largest,
                           len(run_steps), density, sparse_const)


def _sparse_node(c: int, sparse_const: tuple[bool, ...], n: int) -> bool:
    return 1 <= c < n and sparse_const[c - 1]


def _step_cost(st: _Step) -> float:
    out_n = float(np.prod(st.out_shape, dtype=np.float64))
    copy = float(np.prod(st.arr_i.pre, dtype=np.float64)) if st.arr_i.copy else 0.0
    return st.flops + WRITE_FLOPS * (out_n + copy) + STEP_OVERHEAD_FLOPS


def _keep_outside(terms: Sequence[Sequence[Label]], out_set: set[Label]) -> Callable[[frozenset[int]], set[Label]]:
    """``keep_outside(inside)``: the labels that must survive a product of the terms ``inside`` (in the output or in
    any other term), remembered per ``inside`` (a plan's search asks again for the same sets)."""
    kept_by: dict[frozenset[int], set[Label]] = {}

    def keep_outside(inside: frozenset[int]) -> set[Label]:
        if inside not in kept_by:
            kept_by[inside] = out_set.union(*(set(t) for k, t in enumerate(terms) if k not in inside))
        return kept_by[inside]
    return keep_outside


def _step_on_x(memo: dict[tuple[Any, ...], _Step] | None, la: list[Label], lb: list[Label], keep: set[Label],
               size: dict[Label, int], sparse: bool, hint: dict[Label, int | None] | None) -> _Step:
    """``_pair_step`` of ``X``'s intermediate (labels ``la``) with a constant node (``lb``), through ``memo`` (one per
    ``size``; ``None``: not remembered): a step is a function of these arguments alone."""
    key = (tuple(la), tuple(lb), frozenset(keep), sparse, None if hint is None else tuple(hint.items()))
    st = None if memo is None else memo.get(key)
    if st is None:
        st = _pair_step(la, lb, keep, size, True, False, sparse, hint)
        if memo is not None:
            memo[key] = st
    return st


def _replay(chain: list[int], labels: dict[int, list[Label]], holds: dict[int, frozenset[int]],
            var_labels: tuple[Label, ...], keep_outside: Callable[[frozenset[int]], set[Label]],
            size: dict[Label, int],
            sparse_const: tuple[bool, ...], density: tuple[float, ...], n: int,
            memo: dict[tuple[Any, ...], _Step] | None = None) -> tuple[list[_RunStep], list[Label]]:
    """The steps on X's intermediate for a chain of constant nodes, and the labels of the result; ``memo`` (one
    per ``size``) keeps the steps worked out before (``_step_on_x``)."""
    la = list(var_labels)
    inside = holds[0]
    out: list[_RunStep] = []
    for k, c in enumerate(chain):
        inside = inside | holds[c]
        keep = keep_outside(inside)
        sparse = _sparse_node(c, sparse_const, n)
        hint = None
        if k + 1 < len(chain):  # the roles of this step's result labels in the next one
            nxt = set(labels[chain[k + 1]])
            keep_next = keep_outside(inside | holds[chain[k + 1]])
            result = [lab for lab in dict.fromkeys(la + labels[c]) if lab in keep]
            hint = {lab: (0 if lab in keep_next else 1) if lab in nxt else (2 if lab in keep_next else None)
                    for lab in result}
        st = _step_on_x(memo, la, labels[c], keep, size, sparse, hint)
        out.append(_RunStep(c, st, c if st.sparse_groups is not None else -1))
        la = list(st.out_labels)
    return out, la


class BoundContraction:
    """A ``ContractionPlan`` with its constants: ``bound(X)`` computes the contraction."""

    def __init__(self, plan: ContractionPlan, consts: Sequence[np.ndarray]) -> None:
        if len(consts) != len(plan.const_labels):
            raise ValueError(f"{len(plan.const_labels)} constants expected, got {len(consts)}")
        self.plan = plan
        node: dict[int, np.ndarray] = {k + 1: np.asarray(c, dtype=np.float64) for k, c in enumerate(consts)}
        for cs in plan.const_steps:  # the constant-only products, once
            node[cs.new] = _run_dense(cs.step, node[cs.a], node[cs.b])
        self._ops: list[tuple[_Step, Any]] = []  # the constant side: an arranged array or a sparse matrix
        for rs in plan.run_steps:  # each constant X meets, arranged once in the layout its step reads
            B = node[rs.const]
            if rs.sparse_source >= 0:
                prepared: Any = _row_blocks(_block_matrix(B, list(plan.const_labels[rs.sparse_source - 1]),
                                                          rs.step.sparse_groups, plan.size),  # type: ignore[arg-type]
                                            float(np.prod(rs.step.out_shape, dtype=np.float64)))
            else:
                prepared = np.ascontiguousarray(rs.step.arr_j(B))
            self._ops.append((rs.step, prepared))

    def __call__(self, X: np.ndarray) -> np.ndarray:
        ensure_blas()
        return self._run(X)

    def step(self, k: int, A: np.ndarray) -> np.ndarray:
        """Step ``k`` alone, on the intermediate the steps before it leave (``X`` itself for ``k = 0``): the
        result, laid out as ``plan.run_steps[k].step.out_labels``."""
        ensure_blas()
        st, prepared = self._ops[k]
        Ai = st.arr_i(A)
        if st.sparse_groups is not None:
            nb, nc, nka = Ai.shape
            return _sparse_product(prepared, Ai.reshape(nb * nc, nka)).reshape(st.out_shape)
        C = _matmul(Ai, prepared) if st.i_is_left else _matmul(prepared, Ai)
        return C.reshape(st.out_shape)

    def _run(self, X: np.ndarray) -> np.ndarray:
        A = X if self._ops else np.array(X)  # (never hand back the caller's array itself)
        for k in range(len(self._ops)):
            A = self.step(k, A)
        return self.finish(A)

    def run_arranged(self, A0: np.ndarray) -> np.ndarray:
        """The contraction from ``X`` already arranged as its first step reads it (``run_steps[0].step.arr_i(X)``:
        a sliced execution arranges a shared ``X`` once for every slice)."""
        st, prepared = self._ops[0]
        if st.sparse_groups is not None:
            nb, nc, nka = A0.shape
            A = _sparse_product(prepared, A0.reshape(nb * nc, nka)).reshape(st.out_shape)
        else:
            A = (_matmul(A0, prepared) if st.i_is_left else _matmul(prepared, A0)).reshape(st.out_shape)
        for k in range(1, len(self._ops)):
            A = self.step(k, A)
        return self.finish(A)

    def finish(self, A: np.ndarray) -> np.ndarray:
        """The result from the intermediate every step leaves (its final sums, order and broadcast)."""
        plan = self.plan
        if plan.final_sum:
            A = A.sum(axis=plan.final_sum)
        if plan.final_perm is not None:
            A = permuted(A, plan.final_perm) if plan.broadcast is None else A.transpose(plan.final_perm)
        if plan.broadcast is None:
            return A if A.flags.c_contiguous else A.copy()  # (ascontiguousarray would make a 0-d result 1-d)
        A = A.reshape(plan.broadcast)
        return np.array(np.broadcast_to(A, tuple(plan.size[lab] for lab in plan.out_labels)))


class SlicedContraction:
    """A contraction run one slice at a time (``ContractionPlan.bind(sliced=True)``): for each value of the ``cut``
    labels (labels of the result), the plan of a slice (``inner``: the network without them, or the whole plan with
    them at size 1, ``ContractionPlan._inner``) on ``X`` and the constants' slices, its result written to the
    result's slice.  ``X`` is arranged for the first step once a call (it is the same in every slice); the slices
    run on the engine's threads (they write disjoint parts of the result), each one's sums in the same order
    whatever the thread count."""

    def __init__(self, plan: ContractionPlan, inner: ContractionPlan, cut: tuple[Label, ...],
                 consts: Sequence[np.ndarray]) -> None:
        if any(lab not in plan.out_labels or lab in plan.var_labels for lab in cut):
            raise ValueError("a sliced contraction fixes labels of the result that X does not carry")
        self.plan, self.inner, self.cut = plan, inner, cut
        size = plan.size
        self._shape = tuple(size[lab] for lab in plan.out_labels)
        self._slices: list[tuple[tuple[Any, ...], BoundContraction]] = []
        kept = set(cut) <= set(inner.out_labels)  # the cut labels kept at size 1 (``ContractionPlan._inner``)
        for values in itertools.product(*(range(size[lab]) for lab in cut)):
            at: dict[Label, Any] = {lab: slice(v, v + 1) if kept else v for lab, v in zip(cut, values, strict=True)}
            sub = [np.ascontiguousarray(np.asarray(c, dtype=np.float64)[tuple(at.get(lab, slice(None))
                                                                              for lab in labels)])
                   for c, labels in zip(consts, plan.const_labels, strict=True)]
            self._slices.append((tuple(at.get(lab, slice(None)) for lab in plan.out_labels),
                                 BoundContraction(inner, sub)))

    def __call__(self, X: np.ndarray) -> np.ndarray:
        ensure_blas()
        out = np.empty(self._shape)
        A0 = self.inner.run_steps[0].step.arr_i(X)
        n = engine_threads()

        def run(cut: tuple[int, int]) -> None:
            for oi, b in self._slices[cut[0]:cut[1]]:
                out[oi] = b.run_arranged(A0)
        if n > 1:
            parallel_map(run, cuts(len(self._slices), n))
        else:
            run((0, len(self._slices)))
        return out


def _matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``np.matmul(A, B)`` of two 3-D arrays (batch axes of length 1 broadcast), split over the engine's threads
    when the result is large: by batch where there are enough, else by the rows (or columns) of the result.  The
    split depends only on the shapes and the thread count, and each piece sums over the same inner axis."""
    shape = (max(A.shape[0], B.shape[0]), A.shape[1], B.shape[2])
    n = engine_threads()
    if n == 1 or shape[0] * shape[1] * shape[2] < SPLIT_MIN_ELEMENTS:
        return np.matmul(A, B)
    out = np.empty(shape)
    if shape[0] >= n:
        def one(cut: tuple[int, int]) -> None:
            lo, hi = cut
            np.matmul(A[lo:hi] if A.shape[0] > 1 else A, B[lo:hi] if B.shape[0] > 1 else B, out=out[lo:hi])
        parallel_map(one, cuts(shape[0], n))
    elif shape[1] >= n:
        def one(cut: tuple[int, int]) -> None:
            lo, hi = cut
            np.matmul(A[:, lo:hi], B, out=out[:, lo:hi])
        parallel_map(one, cuts(shape[1], n))
    else:
        def one(cut: tuple[int, int]) -> None:
            lo, hi = cut
            out[:, :, lo:hi] = np.matmul(A, B[:, :, lo:hi])
        parallel_map(one, cuts(shape[2], n))
    return out


def _row_blocks(M: sp.csr_matrix, out_elements: float) -> sp.csr_matrix | list[tuple[int, int, sp.csr_matrix]]:
    """A sparse constant as it is applied: whole, or (for a large result) in one block of rows per engine thread."""
    n = engine_threads()
    if n == 1 or out_elements < SPLIT_MIN_ELEMENTS or M.shape[0] < n:
        return M
    return [(lo, hi, M[lo:hi]) for lo, hi in cuts(M.shape[0], n)]


def _sparse_product(M: sp.csr_matrix | list[tuple[int, int, sp.csr_matrix]], X: np.ndarray) -> np.ndarray:
    """``M @ X`` (``M`` from ``_row_blocks``: its row blocks multiplied at once on the engine's threads)."""
    if not isinstance(M, list):
        return np.asarray(M @ X)
    out = np.empty((M[-1][1], X.shape[1]))

    def one(block: tuple[int, int, sp.csr_matrix]) -> None:
        lo, hi, Mb = block
        out[lo:hi] = Mb @ X
    parallel_map(one, M)
    return out


def _run_dense(st: _Step, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    Ai, Bj = st.arr_i(A), st.arr_j(B)
    C = np.matmul(Ai, Bj) if st.i_is_left else np.matmul(Bj, Ai)
    return C.reshape(st.out_shape)


def _block_matrix(B: np.ndarray, labels: list[Label], groups: tuple[tuple[Label, ...], ...],
                  size: dict[Label, int]) -> sp.csr_matrix:
    """``M[(b, k), (b, c)] = B[b, c, k]``: shape ``(|batch| |kb|, |batch| |con|)``."""
    batch, con, kb = (list(g) for g in groups)
    T = B.transpose([labels.index(lab) for lab in batch + kb + con])
    nb, nk, nc = _numel(batch, size), _numel(kb, size), _numel(con, size)
    T = T.reshape(nb, nk, nc)
    b, k, c = np.nonzero(T)
    return sp.csr_matrix((T[b, k, c], (b * nk + k, b * nc + c)), shape=(nb * nk, nb * nc))
