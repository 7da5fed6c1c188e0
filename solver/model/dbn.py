"""General two-slice dynamic Bayesian networks (DBNs) and their matrix-free transition operator.

A DBN gives, per variable ``X_i``, a conditional probability table (CPT) of its next value given *parents* in
the current slice (``x``) and in the next slice (``x'``, intra-slice arcs), per action:

    P(x' | x, a) = prod_i P_i(x'_i | x_{cur_parents(i)}, x'_{next_parents(i)}, a)

as long as the next-slice graph (``j -> i`` when ``X_j'`` is a parent of ``X_i'``) is acyclic.

``DBNTransitions`` serves the ``TransitionOperator`` protocol of ``solver.model.transitions`` from the CPT factors
alone: ``P_a V``, ``P_pi V``, ``P_pi^T mu`` and the attentional MDPs ``Agg_k P_a Proj_k`` are contractions of one
state-sized operand with the factors, never the joint matrix.  Each is planned once per network by
``solver.model.contraction`` (the order by ``opt_einsum``'s optimisers on the actual sizes, consecutive steps fused
where a time model of flops, memory writes and per-step cost says so) and executed as batched matrix products on
views.

Work common to the actions is shared (``_SharedActions``): when each action changes one or a few CPTs (the IPPC
domains' ``reboot(c)``, ``set(cell)``), ``P_a V`` for all actions costs about ``log2(units)`` passes over the
factors instead of one per action, and the transposed products run the same tree backwards.  A policy's chain
``P_pi`` picks, per direction and by planned cost, between every action's product then selection, the policy
folded into the factors (sub-policies read few variables: the chain is itself a DBN, planned once per mode and
reused for every ``t`` and sweep), and -- when one factor alone depends on the action -- that factor applied last
as a policy-selected sparse matrix.  A block of columns is multiplied column by column through the vector plan
(each column's sums are then those of the column alone).  ``work_per_sweep`` is the flop count of the plan
``apply_actions`` executes; ``dbn_transitions`` is the one rule that keeps the joint CSR matrices instead when
they are cheaper in the same time model.

Terminal states (absorbing, zero reward; SPEC §1) are part of the operator: their rows are self-loops.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from ..common.errors import InvalidModelError, ModelTooLargeError
from .contraction import (
    STEP_OVERHEAD_FLOPS,
    BoundContraction,
    ContractionPlan,
    SlicedContraction,
    plan_contraction,
)
from .transitions import PROB_TOL, DescribeState, Disaggregation, JointTransitions, TransitionOperator

__all__ = ["DBN", "DBNChain", "DBNTransitions", "Factor", "dbn_transitions", "topological_order"]

# Entries expanded per chunk when the joint matrices are built (bounds the temporary memory).
_CHUNK_ENTRIES = 1 << 22
# ``joint()`` refuses to build more entries than this (~16 bytes each with the CSR copies) unless told otherwise.
JOINT_MAX_ENTRIES = 100_000_000
# Time of one stored joint entry in a sparse product, in flops at the machine's BLAS rate (a sparse product is
# bound by memory: value, column index and a gathered operand per entry; measured 4 ns an entry on the 1e5-state
# ring DBN's 9.7e7 entries against 13.5 Gflop/s for a tensordot): what ``dbn_transitions`` weighs against the
# operator's time model (``DBNTransitions.cost_per_sweep``, in the same flops).
JOINT_FLOPS_PER_ENTRY = 40.0
# Largest dense ``(A, |Y_k|, |Y_k|)`` output of a non-parent-closed aggregation (8 bytes each).
MAX_DENSE_AGGREGATE = 50_000_000

Label = Hashable
Contraction = BoundContraction | SlicedContraction  # a plan bound to its tables and executed whole (``_bind``)
_ACTION: Label = "a"
_COLUMN: Label = "c"


def _cur(i: int) -> Label:
    return ("x", i)


def _next(i: int) -> Label:
    return ("y", i)


# ============================================================================ structure
@dataclass(frozen=True, eq=False)
class Factor:
    """The CPT of one variable.

    Attributes
    ----------
    cur_parents, next_parents
        Parents in the current slice and in the next slice (variable indices, distinct).
    tables
        One table per action, axes ``(cur_parents..., next_parents..., own next value)``; every row (last axis)
        sums to 1.  Actions sharing a table (``default``) may share the array object.
    """

    cur_parents: tuple[int, ...]
    next_parents: tuple[int, ...]
    tables: tuple[np.ndarray, ...]

    @cached_property
    def action_dependent(self) -> bool:
        t0 = self.tables[0]
        return any(t is not t0 and not np.array_equal(t, t0) for t in self.tables[1:])

    @cached_property
    def stacked(self) -> np.ndarray:
        """Tables of all actions, shape ``(A, ...)``."""
        return np.stack(self.tables)

    @staticmethod
    def from_function(cur_parents: Sequence[int], next_parents: Sequence[int], functions: Sequence[np.ndarray],
                      size: int) -> Factor:
        """A deterministic variable: per action an integer table over the parents giving the next value index."""
        tabs = []
        cache: dict[int, np.ndarray] = {}
        for f in functions:
            if id(f) not in cache:
                f = np.asarray(f, dtype=np.int64)
                cache[id(f)] = np.eye(size)[f]
            tabs.append(cache[id(f)])
        return Factor(tuple(cur_parents), tuple(next_parents), tuple(tabs))


def topological_order(next_parents: Sequence[Sequence[int]], names: Sequence[str]) -> tuple[int, ...]:
    """Order of the next slice in which every next-slice parent comes before its child (ties: model order).

    Raises ``InvalidModelError`` at ``/transitions/<var>/parents`` naming the variables of one cycle.
    """
    n = len(next_parents)
    indeg = [len(set(p)) for p in next_parents]
    children: list[list[int]] = [[] for _ in range(n)]
    for i, ps in enumerate(next_parents):
        for p in set(ps):
            children[p].append(i)
    ready = [i for i in range(n) if indeg[i] == 0]
    order: list[int] = []
    while ready:
        ready.sort()
        i = ready.pop(0)
        order.append(i)
        for c in children[i]:
            indeg[c] -= 1
            if indeg[c] == 0:
                ready.append(c)
    if len(order) == n:
        return tuple(order)
    # Every variable left has a next-slice parent left: walk parents until one repeats, that is a cycle.
    left = set(range(n)) - set(order)
    v = min(left)
    path: list[int] = []
    while v not in path:
        path.append(v)
        v = min(p for p in next_parents[v] if p in left)
    cycle = path[path.index(v):]
    shown = " <- ".join(f"{names[c]}'" for c in cycle + [cycle[0]])
    raise InvalidModelError(f"/transitions/{_esc(names[cycle[0]])}/parents",
                            f"the next-slice parents form a cycle ({shown}); intra-slice arcs must be acyclic")


def _esc(part: str) -> str:
    return part.replace("~", "~0").replace("/", "~1")


@dataclass(frozen=True, eq=False)
class DBN:
    """A two-slice DBN: domain sizes, the number of actions and one ``Factor`` per variable (model order)."""

    shape: tuple[int, ...]
    n_actions: int
    factors: tuple[Factor, ...]
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.shape)
        names = self.names or tuple(f"X{i}" for i in range(n))
        object.__setattr__(self, "names", names)
        if len(self.factors) != n:
            raise InvalidModelError("/transitions", f"one factor per variable ({n}), got {len(self.factors)}")
        for i, f in enumerate(self.factors):
            w = f"/transitions/{_esc(names[i])}"
            for ps in (f.cur_parents, f.next_parents):
                if len(set(ps)) != len(ps) or any(not 0 <= p < n for p in ps):
                    raise InvalidModelError(w + "/parents", "parents must be distinct known variables")
            if len(f.tables) != self.n_actions:
                raise InvalidModelError(w + "/cpt", f"one table per action ({self.n_actions}), got {len(f.tables)}")
            want = tuple(self.shape[p] for p in f.cur_parents + f.next_parents) + (self.shape[i],)
            for t in f.tables:
                if t.shape != want:
                    raise InvalidModelError(w + "/cpt", f"table shape {t.shape}, expected {want}")
        self.order  # noqa: B018  (validates acyclicity up front)

    @property
    def n_vars(self) -> int:
        return len(self.shape)

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @cached_property
    def order(self) -> tuple[int, ...]:
        """Topological order of the next slice."""
        return topological_order([f.next_parents for f in self.factors], self.names)

    def parent_closed(self, attended: Sequence[int]) -> bool:
        """Whether every parent (either slice) of every attended variable is attended."""
        att = set(attended)
        return all(set(self.factors[i].cur_parents) <= att and set(self.factors[i].next_parents) <= att
                   for i in att)

    def marginal(self, attended: Sequence[int]) -> DBN:
        """The DBN over the attended variables of a parent-closed set (indices renumbered in model order)."""
        att = sorted(attended)
        if not self.parent_closed(att):
            raise InvalidModelError("/modes", "the marginal DBN needs a parent-closed set of variables")
        new = {v: j for j, v in enumerate(att)}
        fs = tuple(Factor(tuple(new[p] for p in self.factors[i].cur_parents),
                          tuple(new[p] for p in self.factors[i].next_parents), self.factors[i].tables)
                   for i in att)
        return DBN(tuple(self.shape[i] for i in att), self.n_actions, fs, tuple(self.names[i] for i in att))

    def max_row_support(self, a: int) -> int:
        """Upper bound on the successors of one state under action ``a`` (product of the CPT row supports)."""
        out = 1
        for f in self.factors:
            out *= max(1, int((f.tables[a] > 0).sum(axis=-1).max()))
        return out


# ============================================================================ contraction machinery
class _Operand:
    """A labelled factor (a CPT, with the action axis when its tables differ between actions, or a folded one)."""

    def __init__(self, table: np.ndarray, labels: Sequence[Label]) -> None:
        self.table = table
        self.labels = list(labels)
        self.density = float(np.count_nonzero(table)) / max(1, table.size)


def _plan(acc: Sequence[Label], ops: Sequence[_Operand], out: Sequence[Label], size: dict[Label, int],
          any_order: bool = False, transposed: bool = False) -> ContractionPlan:
    """The contraction of ``acc`` with every operand, planned by ``solver.model.contraction`` on the actual sizes; a
    block's column label is planned at size 1, so that a block is computed column by column exactly as a vector
    block of one column (the bit-for-bit column independence the Pareto pricing relies on).

    ``transposed``: the contraction is the adjoint of a forward one (``out`` to ``acc``: ``P^T mu`` of a ``P V``),
    and runs the forward plan's order backwards (``ContractionPlan.transposed``): every transposed product of the
    operator is planned this one way."""
    if transposed:
        return _plan(out, ops, acc, size).transposed
    decide = size
    if size.get(_COLUMN, 1) != 1:
        decide = dict(size)
        decide[_COLUMN] = 1
    return plan_contraction(acc, [o.labels for o in ops], out, size, [o.density for o in ops], any_order=any_order,
                            decide_size=decide)


def _bind(plan: ContractionPlan, tables: Sequence[np.ndarray], width: int) -> Contraction:
    """A plan executed whole (``_contract``, the tree's, prefixes' and shared chains' own contractions) bound to its
    tables: in slices for vectors (``ContractionPlan.bind_sliced``), whole for a block (``width`` > 0), whose
    column label is planned at size 1 (``_plan``)."""
    return plan.bind(tables) if width else plan.bind_sliced(tables)


# ============================================================================ the operator
class DBNTransitions:
    """``TransitionOperator`` of a DBN, matrix-free (see the module docstring).

    Parameters
    ----------
    dbn
        The network.
    terminal
        Boolean mask over flat states (``X_0`` most significant); terminal rows are self-loops.
    max_joint_entries
        ``joint()`` raises ``ModelTooLargeError`` rather than build more entries (the compiler passes
        ``Limits.max_transitions``).
    """

    def __init__(self, dbn: DBN, terminal: np.ndarray | None = None,
                 max_joint_entries: int = JOINT_MAX_ENTRIES) -> None:
        self.dbn = dbn
        self.max_joint_entries = int(max_joint_entries)
        self.shape: tuple[int, ...] = tuple(dbn.shape)
        self.n_states: int = dbn.n_states
        self.n_actions: int = dbn.n_actions
        term = np.zeros(self.n_states, dtype=bool) if terminal is None else np.asarray(terminal, dtype=bool)
        if term.shape != (self.n_states,):
            raise InvalidModelError("/terminal", f"a mask over the {self.n_states} states")
        self.terminal = term
        self._has_terminal = bool(term.any())
        self._joint: tuple[sp.csr_matrix, ...] | None = None
        self._plans: dict[Hashable, ContractionPlan] = {}
        self._bound: dict[Hashable, Contraction] = {}
        self._use_tree: dict[int, bool] = {}  # the action-sharing tree for sum_a P_a^T (and as a forward candidate)
        self._use_forward: dict[int, str] = {}  # how every action's product is computed ("plain", "tree", "prefix")
        n = dbn.n_vars
        self._size: dict[Label, int] = {_ACTION: dbn.n_actions}
        for i, d in enumerate(dbn.shape):
            self._size[_cur(i)] = d
            self._size[_next(i)] = d
        # Operands: one per factor, with the action axis only when its tables differ between actions.
        self._ops: list[_Operand] = []
        for i, f in enumerate(dbn.factors):
            labels = [_cur(p) for p in f.cur_parents] + [_next(p) for p in f.next_parents] + [_next(i)]
            if f.action_dependent:
                self._ops.append(_Operand(f.stacked, [_ACTION] + labels))
            else:
                self._ops.append(_Operand(f.tables[0], labels))
        self._cur_labels = [_cur(i) for i in range(n)]
        self._next_labels = [_next(i) for i in range(n)]

    # ------------------------------------------------------------------ planning
    def _sizes(self, acc: np.ndarray, acc_labels: Sequence[Label]) -> dict[Label, int]:
        size = dict(self._size)
        size[_COLUMN] = acc.shape[-1] if _COLUMN in acc_labels else 1
        return size

    def _contract(self, key: Hashable, acc: np.ndarray, acc_labels: list[Label], out: list[Label],
                  ops: Sequence[_Operand] | None = None, bound: dict[Hashable, Contraction] | None = None,
                  transposed: bool = False) -> np.ndarray:
        """``acc`` contracted with ``ops`` (default: the model's factors): planned once per ``key`` and block
        width, bound to the operands' arrays once (``bound``: the cache of the operands' owner).  ``transposed``:
        an adjoint, planned as ``_plan`` says."""
        if ops is None:
            ops, bound = self._ops, self._bound
        assert bound is not None
        width = acc.shape[-1] if _COLUMN in acc_labels else 0
        b = bound.get((key, width))
        if b is None:
            plan = self._plans.get((key, width))
            if plan is None:
                size = self._sizes(acc, acc_labels)
                plan = _plan(acc_labels, ops, out, size, transposed=transposed)
                self._plans[(key, width)] = plan
            b = bound[(key, width)] = _bind(plan, [o.table for o in ops], width)
        return b(acc)

    @cached_property
    def _sweep_plan(self) -> ContractionPlan:
        return _plan(self._next_labels, self._ops, [_ACTION] + self._cur_labels, self._size)

    @cached_property
    def _sharing(self) -> _SharedActions:
        return _SharedActions(self)

    def _shared_tree(self, width: int) -> _Tree | None:
        """The action-sharing tree for this block width when it is cheaper than one contraction over the action
        axis (in the planner's time model, ``ContractionPlan.cost``), else ``None`` (decided once for vectors and
        once for blocks)."""
        kind = min(width, 1)  # decided for vectors, and once for blocks (every width the same way)
        use = self._use_tree.get(kind)
        if use is None:
            sh = self._sharing
            use = False
            if sh.useful:
                size = dict(self._size)
                size[_COLUMN] = 1
                col = [_COLUMN] if width else []
                plain = _plan(self._next_labels + col, self._ops, [_ACTION] + self._cur_labels + col, size)
                tree = sh.tree(kind)
                use = tree.cost < plain.cost
            self._use_tree[kind] = use
        return self._sharing.tree(width) if use else None

    def _forward(self, width: int) -> _Tree | _Prefix | None:
        """What computes every action's product for this block width (``apply_actions``): the cheapest in the
        planner's time model of one contraction over the action axis (``None``), the action-sharing tree and prefix
        sharing (``_Prefix``); decided once for vectors and once for blocks."""
        kind = min(width, 1)
        how = self._use_forward.get(kind)
        if how is None:
            sh = self._sharing
            how = "tree" if self._shared_tree(width) is not None else "plain"
            if sh.units:
                tree_or_plain = self.cost_of(how, kind)
                if sh.prefix(kind).cost < tree_or_plain:
                    how = "prefix"
            self._use_forward[kind] = how
        if how == "prefix":
            return self._sharing.prefix(width)
        return self._sharing.tree(width) if how == "tree" else None

    def cost_of(self, how: str, kind: int) -> float:
        """The planned cost of computing every action's product one way (``"plain"``, ``"tree"``, ``"prefix"``)."""
        if how == "tree":
            return self._sharing.tree(kind).cost
        if how == "prefix":
            return self._sharing.prefix(kind).cost
        size = dict(self._size)
        size[_COLUMN] = 1
        col = [_COLUMN] if kind else []
        return _plan(self._next_labels + col, self._ops, [_ACTION] + self._cur_labels + col, size).cost

    @property
    def work_per_sweep(self) -> float:
        """Flops of ``apply_actions`` on one vector: those of the contractions it executes."""
        fwd = self._forward(0)
        return fwd.flops if fwd is not None else self._sweep_plan.flops

    @property
    def cost_per_sweep(self) -> float:
        """``apply_actions`` on one vector in the planner's time model (flops, writes, steps: all in flops)."""
        fwd = self._forward(0)
        return fwd.cost if fwd is not None else self._sweep_plan.cost

    @property
    def largest_intermediate(self) -> int:
        """Elements of the largest intermediate of the single contraction of ``apply_actions`` on one vector."""
        return self._sweep_plan.largest

    # ------------------------------------------------------------------ products
    def _block(self, V: np.ndarray) -> tuple[np.ndarray, list[Label], bool]:
        V = np.asarray(V, dtype=np.float64)
        if V.shape[0] != self.n_states or V.ndim not in (1, 2):
            raise ValueError(f"expected shape ({self.n_states},) or ({self.n_states}, c), got {V.shape}")
        block = V.ndim == 2
        X = V.reshape(self.shape + ((V.shape[1],) if block else ()))
        return X, [_COLUMN] if block else [], block

    def apply_actions(self, V: np.ndarray) -> np.ndarray:
        """``P_a @ V`` for every action, shape ``(A,) + V.shape``."""
        if np.ndim(V) == 2:
            return _by_column(self.apply_actions, V, axis=-1)
        X, col, block = self._block(V)
        fwd = self._forward(V.shape[1] if block else 0)
        if fwd is not None:
            out = np.empty((self.n_actions,) + X.shape)
            fwd.forward(X, out)
        else:
            out = self._contract("fwd", X, self._next_labels + col, [_ACTION] + self._cur_labels + col)
        out = out.reshape((self.n_actions,) + np.shape(V))
        if self._has_terminal:
            out[:, self.terminal] = np.asarray(V, dtype=np.float64)[self.terminal][None]
        return out

    def apply_policy_transpose(self, action_of_state: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """``P_pi^T mu`` (``mu`` shaped ``(S,)`` or ``(S, c)``)."""
        if np.ndim(mu) == 2:
            return _by_column(lambda m: self.apply_policy_transpose(action_of_state, m), mu, axis=-1)
        mu = np.asarray(mu, dtype=np.float64)
        X, col, block = self._block(mu)
        live = mu if not self._has_terminal else np.where(
            (self.terminal[:, None] if block else self.terminal), 0.0, mu)
        onehot = np.zeros((self.n_actions, self.n_states) + mu.shape[1:])
        onehot[np.asarray(action_of_state, dtype=np.int64), np.arange(self.n_states)] = live
        acc = onehot.reshape((self.n_actions,) + X.shape)
        tree = self._shared_tree(mu.shape[1] if block else 0)
        if tree is not None:
            out = tree.adjoint(acc).reshape(mu.shape)
        else:
            out = self._contract("bwd", acc, [_ACTION] + self._cur_labels + col,
                                 self._next_labels + col, transposed=True).reshape(mu.shape)
        if self._has_terminal:
            out[self.terminal] += mu[self.terminal]
        return out

    def shared_chains(self, chains: Sequence[DBNChain]) -> _SharedChains | None:
        """``P_pi V`` of several of this operator's policy chains and one ``V`` at once (``_SharedChains``, reusing
        each chain's folded factors), or ``None`` where that is not planned cheaper (in flops) than the chains' own
        products, each by its own method."""
        if len(chains) < 2 or not self._sharing.units:
            return None
        if any(c.op is not self or c.transpose for c in chains):
            raise ValueError("forward chains of this operator expected")
        if not all(c.folded.fits for c in chains):
            return None  # a policy reading most variables: its folded factors would outgrow the state space
        shared = _SharedChains(self, [c.action_of_state for c in chains], [c.folded for c in chains], 0)
        # flops plus the fixed cost of each executed step (own chains: about the default's steps each)
        own = sum(c.planned_flops(False) for c in chains) + STEP_OVERHEAD_FLOPS * len(chains) * shared.default_steps
        return shared if shared.flops + STEP_OVERHEAD_FLOPS * shared.calls < own else None

    def chain(self, action_of_state: np.ndarray) -> DBNChain:
        """``P_pi`` of a deterministic policy (one action index per flat state)."""
        act = np.asarray(action_of_state, dtype=np.int64)
        if act.shape != (self.n_states,) or (act.size and (act.min() < 0 or act.max() >= self.n_actions)):
            raise ValueError("one action index per state")
        return DBNChain(self, act, False)

    # ------------------------------------------------------------------ sampling
    def sample(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One next flat state per ``(state, action)`` pair, by ancestral sampling in topological order."""
        s = np.asarray(states, dtype=np.int64)
        a = np.asarray(actions, dtype=np.int64)
        digits = np.unravel_index(s, self.shape)
        nxt: dict[int, np.ndarray] = {}
        for i in self.dbn.order:
            f = self.dbn.factors[i]
            idx = (a,) + tuple(digits[p] for p in f.cur_parents) + tuple(nxt[p] for p in f.next_parents)
            probs = f.stacked[idx]  # (m, d_i)
            cdf = np.cumsum(probs, axis=1)
            u = rng.random(s.size) * cdf[:, -1]
            nxt[i] = np.minimum((u[:, None] >= cdf).sum(axis=1), self.shape[i] - 1)
        out = np.ravel_multi_index([nxt[i] for i in range(self.dbn.n_vars)], self.shape).astype(np.int64)
        if self._has_terminal:
            t = self.terminal[s]
            out[t] = s[t]
        return out

    # ------------------------------------------------------------------ joint matrices
    def joint_entries_bound(self) -> int:
        """Upper bound on the stored entries of ``joint()`` (all actions)."""
        return int(sum(self.n_states * self.dbn.max_row_support(a) for a in range(self.n_actions)))

    @cached_property
    def nnz(self) -> int:
        """Exact number of joint entries, counted without building them: the same contraction over the factors'
        support indicators (``1[P_i > 0]``) applied to a vector of ones counts each state's successors."""
        support = DBN(self.shape, self.n_actions, tuple(
            Factor(f.cur_parents, f.next_parents, tuple((t > 0).astype(np.float64) for t in f.tables))
            for f in self.dbn.factors), self.dbn.names)
        counts = DBNTransitions(support, self.terminal).apply_actions(np.ones(self.n_states))
        return int(round(float(counts.sum())))

    def row_blocks(self, max_entries: int = _CHUNK_ENTRIES
                   ) -> Iterator[tuple[int, int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]]:
        """The joint matrices' entries a block of states at a time, none kept (``row_blocks``): what an exporter
        streams when the model is too large for ``joint()``."""
        return row_blocks(self.dbn, self.terminal, max_entries)

    def joint(self, max_entries: int | None = None) -> tuple[sp.csr_matrix, ...]:
        """The joint CSR matrices, expanded chunk by chunk in topological order (no loop over states; kept).

        Raises ``ModelTooLargeError`` at ``/transitions`` when more than ``max_entries`` (default
        ``max_joint_entries``) entries would be needed.
        """
        if self._joint is not None:
            return self._joint
        limit = self.max_joint_entries if max_entries is None else max_entries
        out: list[sp.csr_matrix] = []
        used = 0
        for a in range(self.n_actions):
            out.append(_joint(self.dbn, self.terminal, a, limit - used, used))
            used += out[-1].nnz
        self._joint = tuple(out)
        return self._joint

    def validate(self, describe: DescribeState, actions: tuple[str, ...], terminal: np.ndarray) -> None:
        """Every CPT row finite, non-negative, summing to 1 within ``PROB_TOL``; the terminal mask is the model's."""
        for i, f in enumerate(self.dbn.factors):
            for a, t in enumerate(f.tables):
                where = f"/transitions/{_esc(self.dbn.names[i])}/cpt/{_esc(actions[a])}"
                if not np.all(np.isfinite(t)) or (t < 0).any():
                    raise InvalidModelError(where, "probabilities must be finite and >= 0")
                sums = t.sum(axis=-1)
                if np.any(np.abs(sums - 1.0) > PROB_TOL):
                    raise InvalidModelError(where, f"a row sums to {sums.flat[np.argmax(np.abs(sums - 1))]:.12g}, "
                                                   f"not 1 (tolerance {PROB_TOL})")
        if terminal.shape != self.terminal.shape or np.any(terminal != self.terminal):
            raise InvalidModelError("/terminal", "the operator's terminal states are not the model's")

    def parent_closed(self, attended: Sequence[int]) -> bool:
        """Whether mode ``attended`` is parent-closed (``M_k`` is then the marginal DBN of its variables)."""
        return self.dbn.parent_closed(attended)

    # ------------------------------------------------------------------ attention
    def aggregate(self, attended: tuple[int, ...], weights: Disaggregation | None = None
                  ) -> tuple[sp.csr_matrix, ...]:
        """``P_k[a] = Agg_k P_a Proj_k`` over ``Y_k`` (attended domains in model order), one CSR per action.

        Parent-closed modes: the marginal DBN over the attended variables (CPTs only), mixed with a self-loop by
        the disaggregated weight of terminal states in each block.  Other modes: the unattended current
        variables are contracted out with the disaggregation weights.  ``weights``: ``None`` (uniform, SPEC §3),
        per-state weights ``(S,)``, or a tuple of one distribution per variable (a product disaggregation).
        """
        att = tuple(int(i) for i in attended)
        if not att or list(att) != sorted(set(att)) or not 0 <= att[0] <= att[-1] < self.dbn.n_vars:
            raise InvalidModelError("/modes", "attended variables must be distinct known indices in model order")
        ysh = tuple(self.shape[i] for i in att)
        ny = int(np.prod(ysh, dtype=np.int64))
        D = self._disaggregation(att, weights)  # D(x | f(x)), shape (S,)
        full = np.unravel_index(np.arange(self.n_states), self.shape)
        y_of_x = np.ravel_multi_index([full[i] for i in att], ysh)
        tau = np.bincount(y_of_x, weights=D * self.terminal, minlength=ny) if self._has_terminal else np.zeros(ny)
        keep = sp.diags(1.0 - tau)
        if self.dbn.parent_closed(att):
            # Non-terminal rows of a block all move by the marginal DBN; its terminal share stays put.
            M = tuple(keep @ Ma for Ma in DBNTransitions(self.dbn.marginal(att)).joint())
        else:
            if self.n_actions * ny * ny > MAX_DENSE_AGGREGATE:
                raise ModelTooLargeError("/modes", f"the attended variables {list(att)} are not parent-closed and "
                                                   f"|Y_k| = {ny} is too large for the dense contraction")
            W = np.where(self.terminal, 0.0, D).reshape(self.shape)
            out = [_ACTION] + [_cur(i) for i in att] + [_next(i) for i in att]
            dense = self._contract(("agg", att), W, list(self._cur_labels), out).reshape(
                self.n_actions, ny, ny)
            M = tuple(sp.csr_matrix(dense[a]) for a in range(self.n_actions))  # W excludes terminal states
        loop = sp.diags(tau)
        res = []
        for Ma in M:
            Pk = (Ma + loop).tocsr()
            Pk.eliminate_zeros()
            Pk.sort_indices()
            res.append(Pk)
        return tuple(res)

    def _disaggregation(self, att: tuple[int, ...], weights: Disaggregation | None) -> np.ndarray:
        """``D(x | f_k(x))`` for every flat state (normalised within each block ``f_k^{-1}(y)``)."""
        n = self.n_states
        if weights is None:
            return np.full(n, 1.0 / (n // int(np.prod([self.shape[i] for i in att], dtype=np.int64))))
        full = np.unravel_index(np.arange(n), self.shape)
        if isinstance(weights, tuple):
            if len(weights) != self.dbn.n_vars:
                raise InvalidModelError("/disaggregation", f"one distribution per variable ({self.dbn.n_vars})")
            w = np.ones(n)
            for i, wi in enumerate(weights):
                wi = np.asarray(wi, dtype=float)
                if wi.shape != (self.shape[i],) or not np.all(np.isfinite(wi)) or (wi < 0).any():
                    raise InvalidModelError(f"/disaggregation/{i}", f"{self.shape[i]} finite weights >= 0")
                if i in att:
                    continue  # constant within a block (a zero block is refused below)
                if wi.sum() <= 0:
                    raise InvalidModelError(f"/disaggregation/{i}", "the weights of an unattended variable are all 0")
                w = w * (wi / wi.sum())[full[i]]
            block = np.ones(1)  # the weight of each block f_k^{-1}(y): zero where an attended value weighs 0
            for i in att:
                block = np.multiply.outer(block, np.asarray(weights[i], dtype=float)).ravel()
            if (block <= 0).any():
                y = int(np.flatnonzero(block <= 0)[0])
                raise InvalidModelError("/disaggregation", f"all weights are zero in the block of abstract state {y}")
            return w
        w = np.asarray(weights, dtype=float)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or (w < 0).any():
            raise InvalidModelError("/disaggregation", f"weights must be {n} finite numbers >= 0")
        ysh = tuple(self.shape[i] for i in att)
        y_of_x = np.ravel_multi_index([full[i] for i in att], ysh)
        blocks = np.bincount(y_of_x, weights=w, minlength=int(np.prod(ysh, dtype=np.int64)))
        if (blocks <= 0).any():
            y = int(np.flatnonzero(blocks <= 0)[0])
            raise InvalidModelError("/disaggregation", f"all weights are zero in the block of abstract state {y}")
        return w / blocks[y_of_x]


def _by_column(fn: Callable[[np.ndarray], np.ndarray], V: np.ndarray, axis: int) -> np.ndarray:
    """``fn`` on each column of a block ``(S, c)``, stacked on ``axis``.

    A block's columns are products of their own, executed exactly as a vector: every column's sums are then
    those of the column alone, bit for bit (what the Pareto pricing's column independence needs, and what a
    plan shared by the columns cannot promise: BLAS picks kernels, and so summation orders, by matrix shape).
    The contractions are bound by memory, so the columns lose little by not sharing a pass."""
    V = np.asarray(V, dtype=np.float64)
    if V.shape[1] == 0:
        return np.zeros(np.shape(fn(np.zeros(V.shape[0]))) + (0,))
    return np.stack([fn(np.ascontiguousarray(V[:, j])) for j in range(V.shape[1])], axis=axis)


class _SharedActions:
    """``P_a V`` for every action, and ``sum_a P_a^T G_a``, with the work common to the actions done once.

    In the IPPC domains most actions change one or two CPTs (``reboot(c)``, ``set(cell)``).  Per factor the
    table most actions use is its *default*; an action *changes* the factors whose table differs.  Factors changed
    together by one action form a *unit* (connected components); a unit's actions are those changing it, the
    actions changing nothing go with the first unit.  Then ``P_a V`` for the actions of unit ``u`` is the
    contraction of ``L_u`` -- ``V`` contracted with every other factor at its default -- with ``u``'s factors
    (action axis over its actions).  The ``L_u`` of all units are computed by halving (each half's factors
    applied to the other half's intermediate): ``log2(units)`` passes over the factors instead of one per action.
    The transposed products run the same tree backwards (its adjoint), at the same cost.  Every contraction of the
    tree is planned by ``solver.model.contraction``; ``flops`` is their sum, compared with the single contraction over
    an action axis by ``DBNTransitions`` (the cheaper one runs).
    """

    def __init__(self, op: DBNTransitions) -> None:
        self.op = op
        dbn, A = op.dbn, op.n_actions
        changed: list[set[int]] = [set() for _ in range(A)]
        self.default: list[_Operand] = []
        for j, f in enumerate(dbn.factors):
            labels = [lab for lab in op._ops[j].labels if lab != _ACTION]
            if not f.action_dependent:
                self.default.append(_Operand(f.tables[0], labels))
                continue
            reps: list[tuple[np.ndarray, list[int]]] = []
            for a, t in enumerate(f.tables):
                for r in reps:
                    if r[0] is t or np.array_equal(r[0], t):
                        r[1].append(a)
                        break
                else:
                    reps.append((t, [a]))
            table, users = max(reps, key=lambda r: len(r[1]))
            self.default.append(_Operand(table, labels))
            for a in sorted(set(range(A)) - set(users)):
                changed[a].add(j)
        self.changed = [frozenset(ch) for ch in changed]  # per action: the factors whose table is not the default
        # units: factors changed together by one action (union-find), in model order
        parent = list(range(dbn.n_vars))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for ch in changed:
            members = sorted(ch)
            for j in members[1:]:
                parent[find(j)] = find(members[0])
        roots = sorted({find(j) for ch in changed for j in ch}, key=lambda r: min(
            j for j in range(dbn.n_vars) if find(j) == r))
        self.units: list[tuple[int, ...]] = [tuple(j for j in range(dbn.n_vars) if find(j) == r) for r in roots]
        unit_of = {r: u for u, r in enumerate(roots)}
        acts: list[list[int]] = [[] for _ in self.units]
        for a, ch in enumerate(changed):
            if self.units:
                acts[unit_of[find(min(ch))] if ch else 0].append(a)
        self.actions = [tuple(sorted(x)) for x in acts]
        in_unit = {j for u in self.units for j in u}
        self.common = [j for j in range(dbn.n_vars) if j not in in_unit]
        self.useful = len(self.units) >= 2
        self._trees: dict[int, _Tree] = {}
        self._prefixes: dict[int, _Prefix] = {}

    @cached_property
    def leaf_ops(self) -> list[list[_Operand]]:
        """Per unit, its factors with an action axis over the unit's actions (label ``(_ACTION, u)``)."""
        dbn = self.op.dbn
        return [[_Operand(np.stack([dbn.factors[j].tables[a] for a in self.actions[u]]),
                          [(_ACTION, u)] + self.default[j].labels) for j in unit]
                for u, unit in enumerate(self.units)]

    def tree(self, width: int) -> _Tree:
        """The planned and bound tree for blocks of ``width`` columns (0: vectors)."""
        t = self._trees.get(width)
        if t is None:
            t = self._trees[width] = _Tree(self, width)
        return t

    def prefix(self, width: int) -> _Prefix:
        """The planned and bound prefix sharing for blocks of ``width`` columns (0: vectors)."""
        t = self._prefixes.get(width)
        if t is None:
            t = self._prefixes[width] = _Prefix(self, width)
        return t


class _Tree:
    """The halving tree of ``_SharedActions`` for one block width: forward and adjoint, planned and bound."""

    def __init__(self, sh: _SharedActions, width: int) -> None:
        op = sh.op
        self.sh = sh
        col = [_COLUMN] if width else []
        size = dict(op._size)
        size[_COLUMN] = max(1, width)
        self.size = size
        self.col = col
        self.width = width
        self.flops = 0.0
        self.cost = 0.0
        self.steps = 0
        final = set(op._cur_labels + col)
        ylabels = op._next_labels + col
        # each leaf's own action axis, over the actions of its unit
        for u, acts in enumerate(sh.actions):
            size[(_ACTION, u)] = len(acts)
        self.leaf_out = [[(_ACTION, u)] + op._cur_labels + col for u in range(len(sh.units))]
        self.leaf_ops = sh.leaf_ops
        # root: the common factors first
        pending = [j for u in sh.units for j in u]
        self.common_fwd: Contraction | None = None
        self.common_adj: Contraction | None = None
        zlabels = ylabels
        if sh.common:
            self.common_fwd, zlabels = self._apply(ylabels, sh.common, pending, final)
            self.common_adj = self._adjoint(zlabels, sh.common, ylabels)
        self.root = self._node(list(range(len(sh.units))), zlabels, final)

    def _bind(self, var: Sequence[Label], ops: Sequence[_Operand], out: Sequence[Label], adjoint: bool = False,
              any_order: bool = False) -> Contraction:
        plan = _plan(var, ops, out, self.size, any_order, transposed=adjoint)
        if not adjoint:  # ``flops``/``cost``/``steps``: the forward products (the adjoint's are about the same)
            self.flops += plan.flops
            self.cost += plan.cost
            self.steps += plan.n_steps
        return _bind(plan, [o.table for o in ops], self.width)

    def _apply(self, zlabels: list[Label], factors: Sequence[int], pending: Sequence[int], final: set[Label]
               ) -> tuple[Contraction, list[Label]]:
        """``Z`` contracted with ``factors`` at their defaults, keeping what ``pending`` factors or the output need."""
        ops = [self.sh.default[j] for j in factors]
        need = set(final).union(*(set(self.sh.default[j].labels) for j in pending))
        seen = list(dict.fromkeys(list(zlabels) + [lab for o in ops for lab in o.labels]))
        out = [lab for lab in seen if lab in need]
        bound = self._bind(zlabels, ops, out, any_order=True)  # an intermediate: its layout is the plan's
        return bound, list(bound.plan.result_labels)

    def _adjoint(self, out_labels: list[Label], factors: Sequence[int], in_labels: list[Label]) -> Contraction:
        return self._bind(out_labels, [self.sh.default[j] for j in factors], in_labels, adjoint=True)

    def _node(self, units: list[int], zlabels: list[Label], final: set[Label]) -> tuple:
        sh = self.sh
        if len(units) == 1:
            u = units[0]
            fwd = self._bind(zlabels, self.leaf_ops[u], self.leaf_out[u])
            adj = self._bind(self.leaf_out[u], self.leaf_ops[u], zlabels, adjoint=True)
            return ("leaf", u, fwd, adj)
        half = len(units) // 2
        left, right = units[:half], units[half:]
        fl = [j for u in left for j in sh.units[u]]
        fr = [j for u in right for j in sh.units[u]]
        apply_r, zr = self._apply(zlabels, fr, fl, final)   # then the left units' leaves
        apply_l, zl = self._apply(zlabels, fl, fr, final)
        return ("split", apply_r, self._adjoint(zr, fr, zlabels), self._node(left, zr, final),
                apply_l, self._adjoint(zl, fl, zlabels), self._node(right, zl, final))

    def forward(self, X: np.ndarray, out: np.ndarray) -> None:
        """``out[a] = P_a X`` for every action (``out`` shaped ``(A,) + X.shape``, terminal rows not fixed)."""
        Z = self.common_fwd(X) if self.common_fwd is not None else X
        stack = [(self.root, Z)]
        while stack:
            node, Z = stack.pop()
            if node[0] == "leaf":
                _, u, fwd, _ = node
                out[list(self.sh.actions[u])] = fwd(Z).reshape((-1,) + out.shape[1:])
                continue
            _, apply_r, _, left, apply_l, _, right = node
            stack.append((right, apply_l(Z)))
            stack.append((left, apply_r(Z)))

    def adjoint(self, G: np.ndarray) -> np.ndarray:
        """``sum_a P_a^T G[a]`` (``G`` shaped ``(A,) + X.shape``)."""
        def run(node: tuple) -> np.ndarray:
            if node[0] == "leaf":
                _, u, _, adj = node
                return adj(G[list(self.sh.actions[u])])
            _, _, adj_r, left, _, adj_l, right = node
            out = adj_r(run(left))
            out += adj_l(run(right))
            return out
        Z = run(self.root)
        return self.common_adj(Z) if self.common_adj is not None else Z


def _default_order(sh: _SharedActions, width: int
                   ) -> tuple[ContractionPlan, list[set[int]], list[list[Label]], dict[Label, int], list[Label]]:
    """The contraction of ``V`` with every factor at its default, planned once for prefix sharing (``_Prefix``,
    ``_SharedChains``): the plan, the factors each of its steps meets, the intermediate's labels before each step
    (the last entry: after every step), the sizes (each unit's action axis included) and the result's labels."""
    op = sh.op
    col = [_COLUMN] if width else []
    size = dict(op._size)
    size[_COLUMN] = max(1, width)
    for u, acts in enumerate(sh.actions):
        size[(_ACTION, u)] = len(acts)
    ylabels = op._next_labels + col
    out = op._cur_labels + col
    plan = _plan(ylabels, sh.default, out, size)
    holds: dict[int, frozenset[int]] = {k: frozenset([k]) for k in range(1 + len(sh.default))}
    for cs in plan.const_steps:
        holds[cs.new] = holds[cs.a] | holds[cs.b]
    met = [{t - 1 for t in holds[rs.const]} for rs in plan.run_steps]
    labels_before = [list(ylabels)] + [list(rs.step.out_labels) for rs in plan.run_steps]
    return plan, met, labels_before, size, out


class _Prefix:
    """``P_a V`` for every action by sharing the prefixes of one contraction order (``_SharedActions``' units).

    The contraction of ``V`` with every factor at its default is planned once (``solver.model.contraction``: its
    steps meet the factors in the order the optimiser chose).  A unit's actions differ from the default only in the
    unit's factors, so up to the step that first meets one of them their product *is* the default's: from the
    intermediate after the steps before it, each unit finishes by its own contraction (its factors with the action
    axis over its actions, and the factors the default had not met yet).  On a model whose interaction graph has no
    good halving (SysAdmin's random network), this costs about half of the contraction over the action axis, where
    the halving tree (``_Tree``) costs more than it.  Forward products only: the transposed ones run the tree or the
    single contraction (``DBNTransitions._shared_tree``).
    """

    def __init__(self, sh: _SharedActions, width: int) -> None:
        self.sh = sh
        plan, met, labels_before, size, out = _default_order(sh, width)
        unit_of = {j: u for u, unit in enumerate(sh.units) for j in unit}
        first: dict[int, int] = {}
        for k, factors in enumerate(met):
            for j in factors:
                if j in unit_of:
                    first.setdefault(unit_of[j], k)
        self.steps = max(first.values())  # default steps run: those before the last unit's first one
        self.default = plan.bind([o.table for o in sh.default])
        self.finish: dict[int, list[tuple[int, Contraction]]] = {}
        self.flops, self.cost = plan.first_steps(self.steps)
        for u in sorted(first, key=lambda u: (first[u], u)):
            k = first[u]
            done = {j for factors in met[:k] for j in factors}
            rest = [sh.default[j] for j in range(len(sh.default)) if j not in done and j not in sh.units[u]]
            ops = sh.leaf_ops[u] + rest
            fin = _plan(labels_before[k], ops, [(_ACTION, u)] + out, size)
            self.flops += fin.flops
            self.cost += fin.cost
            self.finish.setdefault(k, []).append((u, _bind(fin, [o.table for o in ops], width)))

    def forward(self, X: np.ndarray, out: np.ndarray) -> None:
        """``out[a] = P_a X`` for every action (``out`` shaped ``(A,) + X.shape``, terminal rows not fixed)."""
        Z = X
        for k in range(self.steps + 1):
            for u, fin in self.finish.get(k, ()):
                out[list(self.sh.actions[u])] = fin(Z).reshape((-1,) + out.shape[1:])
            if k < self.steps:
                Z = self.default.step(k, Z)


class _SharedChains:
    """``P_pi X`` of several deterministic policies for one ``X`` at once, sharing prefixes as ``_Prefix`` does.

    Every sweep of ``M_T`` starts each mode's chain from the same vector.  Policy ``k``'s chain differs from the
    default one (every factor at its default table, ``_SharedActions``) only in the factors the actions it uses
    change; so up to the step of the default contraction that first meets one of those, its product is the
    default's, and from the intermediate before that step it finishes with its own (policy-folded) factors and the
    default ones not met yet.  ``DBNTransitions.shared_chains`` builds it only where it is planned cheaper than the
    chains' own products.
    """

    def __init__(self, op: DBNTransitions, policies: Sequence[np.ndarray], folds: Sequence[_PolicyFactors],
                 width: int) -> None:
        sh = op._sharing
        self.op = op
        self.width = width
        plan, met, labels_before, size, out = _default_order(sh, width)
        first: list[int] = []
        self.finish: list[Contraction | None] = []
        finish_flops = finish_cost = 0.0
        finish_steps = 0
        finish_ops: list[list[_Operand]] = []
        for pi, folded in zip(policies, folds, strict=True):
            ch = frozenset().union(*(sh.changed[a] for a in np.unique(pi)))
            k = next((s for s, m in enumerate(met) if m & ch), len(met))
            first.append(k)
            if not ch:
                self.finish.append(None)  # the default chain's own product
                finish_ops.append([])
                continue
            done = set().union(*met[:k])
            ops = [folded.ops()[j] for j in sorted(ch)] + [sh.default[j] for j in range(len(sh.default))
                                                      if j not in done and j not in ch]
            finish_ops.append(ops)
            fin = _plan(labels_before[k], ops, out, size)
            finish_flops += fin.flops
            finish_cost += fin.cost
            finish_steps += fin.n_steps
            self.finish.append(_bind(fin, [o.table for o in ops], width))
        self.first = first
        self._adjoint_parts = (plan, met, labels_before, size, out, [list(o) for o in finish_ops])
        self._adjoint: tuple[list[Contraction | None], list[Contraction], Contraction | None] | None \
            = None
        full = any(f is None for f in self.finish)
        self.steps = len(met) if full else max(first)
        prefix_flops, prefix_cost = plan.first_steps(self.steps)
        self.default = plan.bind([o.table for o in sh.default])
        self.full_result = full
        self.final = plan  # a default-only chain ends as the default plan does (its final sum / order)
        self.flops = prefix_flops + finish_flops
        self.cost = prefix_cost + finish_cost
        self.calls = self.steps + finish_steps  # contraction steps executed (each a numpy call or two)
        self.default_steps = len(met)

    def __call__(self, V: np.ndarray) -> list[np.ndarray]:
        """``[P_pi V for pi in policies]`` (``V`` a vector; terminal rows are self-loops)."""
        op = self.op
        X, _, _ = op._block(V)
        outs: list[np.ndarray | None] = [None] * len(self.finish)
        Z = X
        by_step: dict[int, list[int]] = {}
        for i, k in enumerate(self.first):
            if self.finish[i] is not None:
                by_step.setdefault(k, []).append(i)
        for k in range(self.steps + 1):
            for i in by_step.get(k, ()):
                outs[i] = self.finish[i](Z).reshape(V.shape)  # type: ignore[misc]
            if k < self.steps:
                Z = self.default.step(k, Z)
        if self.full_result:
            D = self.default.finish(Z).reshape(V.shape)
            outs = [D.copy() if o is None else o for o in outs]
        result = [o for o in outs if o is not None]
        if op._has_terminal:
            for o in result:
                o[op.terminal] = V[op.terminal]
        return result

    def _adjoint_plans(self) -> tuple[list[Contraction | None], list[Contraction], Contraction | None]:
        """The transposed contractions (planned on first use): each finish backwards, each default step
        backwards, and the whole default chain backwards for the policies that change no factor."""
        if self._adjoint is None:
            plan, met, labels_before, size, out, finish_ops = self._adjoint_parts
            sh = self.op._sharing
            width = self.width
            fins: list[Contraction | None] = []
            for k, ops in zip(self.first, finish_ops, strict=True):
                fins.append(_bind(_plan(out, ops, labels_before[k], size, transposed=True), [o.table for o in ops],
                                  width)
                            if ops else None)
            steps = []
            for s in range(self.steps if not self.full_result else len(met)):
                ops = [sh.default[j] for j in sorted(met[s])]
                steps.append(_bind(_plan(labels_before[s + 1], ops, labels_before[s], size, transposed=True),
                                   [o.table for o in ops],
                                   width))
            whole = None
            if self.full_result:  # from the result back to the last intermediate: the default plan's final step
                whole = _bind(_plan(out, [], labels_before[len(met)], size), [], width)
            self._adjoint = (fins, steps, whole)
        return self._adjoint

    def transpose_sum(self, Ys: Sequence[np.ndarray]) -> np.ndarray:
        """``sum_i P_{pi_i}^T Y_i`` (vectors; terminal states are self-loops, as ``DBNChain.T`` has them)."""
        op = self.op
        fins, steps, whole = self._adjoint_plans()
        n_levels = len(steps) + 1
        acc: list[np.ndarray | None] = [None] * n_levels

        def add(level: int, Z: np.ndarray) -> None:
            prev = acc[level]
            acc[level] = Z if prev is None else prev + Z

        live = [np.where(op.terminal, 0.0, Y) if op._has_terminal else Y for Y in Ys]
        shape = op.shape
        for i, (Y, fin) in enumerate(zip(live, fins, strict=True)):
            if fin is None:
                assert whole is not None
                add(n_levels - 1, whole(Y.reshape(shape)))
            else:
                add(self.first[i], fin(Y.reshape(shape)))
        for s in range(n_levels - 2, -1, -1):
            above = acc[s + 1]
            if above is not None:
                add(s, steps[s](above))
        X = acc[0]
        res = np.zeros(op.n_states) if X is None else np.asarray(X).reshape(op.n_states).copy()
        if op._has_terminal:
            for Y in Ys:
                res[op.terminal] += Y[op.terminal]
        return res


class _PolicyFactors:
    """A deterministic policy folded into the factors: ``G_i = F_i[pi(x_D), ...]`` for the variables ``D`` pi reads.

    A sub-policy ``pi_k`` reads only the attended variables, so each action-dependent factor gains at most those
    labels and the products need no action axis: ``P_pi`` is itself a DBN.  Built only when its planned cost is
    below that of computing every action and selecting (``DBNChain`` decides), and when the folded factors stay
    smaller than the state space.
    """

    def __init__(self, op: DBNTransitions, action_of_state: np.ndarray) -> None:
        shape = op.shape
        P = action_of_state.reshape(shape)
        self.reads = tuple(j for j in range(len(shape))
                           if shape[j] > 1 and not np.array_equal(P, np.broadcast_to(P.take([0], axis=j), shape)))
        self.policy = P[tuple(slice(None) if j in self.reads else 0 for j in range(len(shape)))]
        self.labels: list[list[Label]] = []
        self.sizes: list[int] = []
        for i, f in enumerate(op.dbn.factors):
            if not f.action_dependent:
                self.labels.append(op._ops[i].labels)
                self.sizes.append(0)
                continue
            L = sorted(set(self.reads) | set(f.cur_parents))
            self.labels.append([_cur(j) for j in L] + [_next(p) for p in f.next_parents] + [_next(i)])
            self.sizes.append(int(np.prod([shape[j] for j in L], dtype=np.int64)) * int(f.tables[0].size)
                              // max(1, int(np.prod([shape[p] for p in f.cur_parents], dtype=np.int64))))
        self.fits = sum(self.sizes) <= 2 * op.n_states + 1_000_000
        self._ops: list[_Operand] | None = None
        self._op = op
        self.use: dict[tuple[bool, bool], str] = {}  # (transpose, block) -> chain method (DBNChain decides once)
        self.flops: dict[tuple[bool, bool], float] = {}  # ... and its planned flops
        self.bound: dict[Hashable, Contraction] = {}  # the contractions bound to these folded factors

    def ops(self) -> list[_Operand]:
        if self._ops is None:
            op, shape = self._op, self._op.shape
            out: list[_Operand] = []
            for i, f in enumerate(op.dbn.factors):
                if not f.action_dependent:
                    out.append(op._ops[i])
                    continue
                L = sorted(set(self.reads) | set(f.cur_parents))
                grid = dict(zip(L, np.ix_(*[np.arange(shape[j]) for j in L]), strict=True))
                act = self.policy[tuple(grid[j] for j in self.reads)]
                G = f.stacked[(act,) + tuple(grid[p] for p in f.cur_parents)]
                out.append(_Operand(np.ascontiguousarray(np.broadcast_to(
                    G, tuple(shape[j] for j in L) + G.shape[len(L) if L else 0:])), self.labels[i]))
            self._ops = out
        return self._ops

    def estimate(self) -> list[_Operand]:
        """Label-only stand-ins with the original factors' densities, for planning before anything is built."""
        est = []
        for i, labels in enumerate(self.labels):
            o = object.__new__(_Operand)
            o.labels, o.density = labels, self._op._ops[i].density
            est.append(o)
        return est


class _PolicyGather:
    """A DBN with exactly one action-dependent factor ``F_r``: ``P_pi = M_pi C``.

    ``C`` contracts every other factor with ``V`` and keeps the next-slice labels ``F_r`` reads (``W`` over the
    current variables the others carry and those next labels); ``M_pi`` is a sparse ``(S, |W|)`` matrix whose row
    ``x`` holds ``F_r[pi(x), x, .]`` — the policy picked per state, at the cost of one row support of ``F_r`` a
    state (the capture world's ``R_pi``, written for any DBN).  ``P_pi^T = C^T M_pi^T``.
    """

    MAX_ENTRIES = 50_000_000

    def __init__(self, op: DBNTransitions, r: int) -> None:
        self.op, self.r = op, r
        f = op.dbn.factors[r]
        self.others = [o for j, o in enumerate(op._ops) if j != r]
        self._bound: dict[Hashable, Contraction] = {}
        carried = {lab for o in self.others for lab in o.labels}
        self.w_labels = ([lab for lab in op._cur_labels if lab in carried]
                         + [_next(p) for p in f.next_parents] + [_next(r)])
        T = f.stacked.reshape(op.n_actions, int(np.prod([op.shape[p] for p in f.cur_parents], dtype=np.int64)), -1)
        nz = T > 0
        self.width = max(1, int(nz.sum(axis=-1).max()))
        self.entries = op.n_states * self.width
        order = np.argsort(~nz, axis=-1, kind="stable")[..., : self.width]
        self._nxt = order
        self._prob = np.take_along_axis(T, order, axis=-1)
        self._M: dict[bool, sp.csr_matrix] = {}

    def cost(self, transpose: bool, block: bool) -> float:
        op = self.op
        size = dict(op._size)
        size[_COLUMN] = 1
        col = [_COLUMN] if block else []
        if transpose:
            plan = _plan(self.w_labels + col, self.others, op._next_labels + col, size, transposed=True)
        else:
            plan = _plan(op._next_labels + col, self.others, self.w_labels + col, size)
        return plan.flops + 2.0 * float(self.entries)

    def matrix(self, action_of_state: np.ndarray, transpose: bool) -> sp.csr_matrix:
        if transpose not in self._M:
            if False not in self._M:
                op, f = self.op, self.op.dbn.factors[self.r]
                S = op.n_states
                digits = np.unravel_index(np.arange(S, dtype=np.int64), op.shape)
                row = np.ravel_multi_index([digits[p] for p in f.cur_parents], [op.shape[p] for p in f.cur_parents]) \
                    if f.cur_parents else np.zeros(S, dtype=np.int64)
                nxt = self._nxt[action_of_state, row]  # (S, width): flat (next parents..., own) outcome
                prob = self._prob[action_of_state, row]
                ndims = [op.shape[p] for p in f.next_parents] + [op.shape[self.r]]
                coords = np.unravel_index(nxt, ndims)
                by_label = {_next(p): coords[k] for k, p in enumerate(f.next_parents)}
                by_label[_next(self.r)] = coords[-1]
                wdims = [op._size[lab] for lab in self.w_labels]
                parts = [by_label[lab] if lab in by_label else digits[lab[1]][:, None] for lab in self.w_labels]  # type: ignore[index]
                cols = np.ravel_multi_index(np.broadcast_arrays(*parts), wdims)
                if op._has_terminal:
                    prob = np.where(op.terminal[:, None], 0.0, prob)
                M = sp.csr_matrix((prob.ravel(), cols.ravel(), np.arange(0, S * self.width + 1, self.width)),
                                  shape=(S, int(np.prod(wdims, dtype=np.int64))))
                M.eliminate_zeros()
                self._M[False] = M
            if transpose:
                self._M[True] = self._M[False].T.tocsr()
        return self._M[transpose]

    def apply(self, action_of_state: np.ndarray, V: np.ndarray, transpose: bool) -> np.ndarray:
        op = self.op
        X, col, block = op._block(V)
        c = V.shape[1] if block else 1
        if not transpose:
            W = op._contract(("gather-fwd", self.r), X, op._next_labels + col, self.w_labels + col,
                             self.others, self._bound)
            out = (self.matrix(action_of_state, False) @ W.reshape(-1, c)).reshape(V.shape)
            if op._has_terminal:
                out[op.terminal] = V[op.terminal]
            return out
        Z = self.matrix(action_of_state, True) @ V.reshape(op.n_states, c)  # terminal rows of M are empty
        wshape = [op._size[lab] for lab in self.w_labels] + ([c] if block else [])
        out = op._contract(("gather-bwd", self.r), Z.reshape(wshape), self.w_labels + col,
                           op._next_labels + col, self.others, self._bound, transposed=True).reshape(V.shape)
        if op._has_terminal:
            out[op.terminal] += V[op.terminal]
        return out


class DBNChain:
    """``P_pi`` of a deterministic policy on a DBN (``@`` and ``.T``), never formed.

    Three ways, chosen per direction by the planned cost: every action's product then the policy's selection
    (forward) or a one-hot action axis on the measure (transpose); the policy folded into the factors
    (``_PolicyFactors``), which a sub-policy reading a few variables makes much cheaper; or, when a single
    factor depends on the action, that factor applied last as a policy-selected sparse matrix (``_PolicyGather``).
    """

    # A block is multiplied column by column, each exactly as a vector (``_by_column``): bit for bit the lone
    # product of every column (``OptionModel.exact_block_columns`` reads this).
    columns_exact = True

    def __init__(self, op: DBNTransitions, action_of_state: np.ndarray, transpose: bool,
                 folded: _PolicyFactors | None = None, gather: _PolicyGather | None = None) -> None:
        self.op = op
        self.action_of_state = action_of_state
        self.transpose = transpose
        self.shape: tuple[int, int] = (op.n_states, op.n_states)
        self._folded = folded
        self._gather = gather

    @property
    def T(self) -> DBNChain:
        return DBNChain(self.op, self.action_of_state, not self.transpose, self.folded, self._gather)

    @property
    def folded(self) -> _PolicyFactors:
        if self._folded is None:
            self._folded = _PolicyFactors(self.op, self.action_of_state)
        return self._folded

    @property
    def gather(self) -> _PolicyGather | None:
        if self._gather is None:
            dep = [i for i, f in enumerate(self.op.dbn.factors) if f.action_dependent]
            if len(dep) == 1:
                g = _PolicyGather(self.op, dep[0])
                if g.entries <= _PolicyGather.MAX_ENTRIES:
                    self._gather = g
        return self._gather

    def method(self, block: bool) -> str:
        """``"select"``, ``"fold"`` or ``"gather"`` for this direction (decided once, by planned cost)."""
        key = (self.transpose, block)
        f = self.folded
        if key not in f.use:
            op = self.op
            size = dict(op._size)
            size[_COLUMN] = 1
            col = [_COLUMN] if block else []
            if self.transpose:
                costs = {"select": _plan([_ACTION] + op._cur_labels + col, op._ops, op._next_labels + col,
                                         size, transposed=True).flops}
                if f.fits:
                    costs["fold"] = _plan(op._cur_labels + col, f.estimate(), op._next_labels + col, size,
                                          transposed=True).flops
            else:  # every action's product as apply_actions computes it, then the policy's rows
                fwd = op._forward(1 if block else 0)
                costs = {"select": fwd.flops if fwd is not None else _plan(
                    op._next_labels + col, op._ops, [_ACTION] + op._cur_labels + col, size).flops}
                if f.fits:
                    costs["fold"] = _plan(op._next_labels + col, f.estimate(), op._cur_labels + col, size).flops
            g = self.gather
            if g is not None:
                costs["gather"] = g.cost(self.transpose, block)
            f.use[key] = min(costs, key=lambda k: costs[k])
            f.flops[key] = costs[f.use[key]]
        return f.use[key]

    def planned_flops(self, block: bool) -> float:
        """Flops of one product in this direction by the method ``method`` picks (per column for a block)."""
        self.method(block)
        return self.folded.flops[(self.transpose, block)]

    def __matmul__(self, V: np.ndarray) -> np.ndarray:
        op = self.op
        V = np.asarray(V, dtype=np.float64)
        if V.ndim == 2:
            return _by_column(self.__matmul__, V, axis=-1)
        X, col, block = op._block(V)
        how = self.method(block)
        if how == "select":
            if self.transpose:
                return op.apply_policy_transpose(self.action_of_state, V)
            return op.apply_actions(V)[self.action_of_state, np.arange(op.n_states)]
        if how == "gather":
            g = self.gather
            assert g is not None
            return g.apply(self.action_of_state, V, self.transpose)
        f = self.folded
        term = op.terminal[:, None] if block else op.terminal
        if self.transpose:
            acc = np.where(term, 0.0, V).reshape(X.shape) if op._has_terminal else X
            out = op._contract(("fold-bwd", f.reads), acc, op._cur_labels + col, op._next_labels + col,
                               f.ops(), f.bound, transposed=True).reshape(V.shape)
            if op._has_terminal:
                out[op.terminal] += V[op.terminal]
            return out
        out = op._contract(("fold-fwd", f.reads), X, op._next_labels + col, op._cur_labels + col,
                           f.ops(), f.bound).reshape(V.shape)
        if op._has_terminal:
            out[op.terminal] = V[op.terminal]
        return out


def _expand(dbn: DBN, terminal: np.ndarray, a: int, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The entries ``(state, successor, probability)`` of action ``a`` from the non-terminal states ``lo..hi-1``,
    expanded variable by variable in topological order: states ascending, each state's successors in expansion
    order (ascending when the topological order is the model's)."""
    shape = dbn.shape
    strides = [int(np.prod(shape[i + 1:], dtype=np.int64)) for i in range(dbn.n_vars)]
    states = np.arange(lo, hi, dtype=np.int64)
    states = states[~terminal[lo:hi]]
    digits = np.unravel_index(states, shape)
    row = np.arange(states.size)
    col = np.zeros(states.size, dtype=np.int64)
    prob = np.ones(states.size)
    nxt: dict[int, np.ndarray] = {}
    for i in dbn.order:
        f = dbn.factors[i]
        idx = tuple(digits[p][row] for p in f.cur_parents) + tuple(nxt[p] for p in f.next_parents)
        probs = f.tables[a][idx] if idx else np.broadcast_to(f.tables[a], (row.size, shape[i]))
        r, v = np.nonzero(probs)
        prob = prob[r] * probs[r, v]
        col = col[r] + v * strides[i]
        row = row[r]
        nxt = {p: arr[r] for p, arr in nxt.items()}
        nxt[i] = v
    keep = prob > 0  # a product of tiny probabilities can underflow
    return states[row[keep]], col[keep], prob[keep]


def row_blocks(dbn: DBN, terminal: np.ndarray, max_entries: int = _CHUNK_ENTRIES
               ) -> Iterator[tuple[int, int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]]:
    """The joint matrices' rows, a block of states at a time, without keeping them: ``(lo, hi, per_action)``
    where ``per_action[a] = (state, successor, probability)`` are action ``a``'s entries from the states
    ``lo..hi-1`` (a terminal state's self-loop included), sorted by state then successor.  A block holds about
    ``max_entries`` entries per action; an exporter streams a model too large for ``joint()`` through it."""
    n = dbn.n_states
    width = max(dbn.max_row_support(a) for a in range(dbn.n_actions))
    chunk = max(1, min(n, max_entries // max(1, width)))
    unsorted = list(dbn.order) != sorted(dbn.order)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        t = lo + np.flatnonzero(terminal[lo:hi])
        out = []
        for a in range(dbn.n_actions):
            rows, cols, vals = _expand(dbn, terminal, a, lo, hi)
            if t.size or unsorted:
                rows, cols, vals = (np.concatenate([rows, t]), np.concatenate([cols, t]),
                                    np.concatenate([vals, np.ones(t.size)]))
                order = np.lexsort((cols, rows))
                rows, cols, vals = rows[order], cols[order], vals[order]
            out.append((rows, cols, vals))
        yield lo, hi, out


def _joint(dbn: DBN, terminal: np.ndarray, a: int, max_entries: int | None, before: int = 0) -> sp.csr_matrix:
    """Joint CSR matrix of action ``a``: each chunk's rows expanded variable by variable in topological order."""
    n = dbn.n_states
    width = dbn.max_row_support(a)
    chunk = max(1, min(n, _CHUNK_ENTRIES // width))
    rows_p: list[np.ndarray] = []
    cols_p: list[np.ndarray] = []
    vals_p: list[np.ndarray] = []
    total = 0
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        rows, cols, vals = _expand(dbn, terminal, a, lo, hi)
        rows_p.append(rows)
        cols_p.append(cols)
        vals_p.append(vals)
        total += int(rows.size)
        if max_entries is not None and total + int(terminal.sum()) > max_entries:
            raise ModelTooLargeError("/transitions", f"the DBN gives more than {before + max_entries} "
                                                     f"transitions ({before + total} after {hi} of {n} states "
                                                     f"of action {a})")
    # Rows come out in ascending order (chunks in order, each expansion keeps its rows' order); terminal rows get
    # their self-loop.  Written as CSR directly: no COO duplicate merging.
    t = np.flatnonzero(terminal)
    rows = np.concatenate(rows_p + [t])
    cols = np.concatenate(cols_p + [t])
    vals = np.concatenate(vals_p + [np.ones(t.size)])
    if t.size:
        order = np.argsort(rows, kind="stable")
        rows, cols, vals = rows[order], cols[order], vals[order]
    itype = np.int32 if max(n, cols.size) < 2**31 - 1 else np.int64
    indptr = np.zeros(n + 1, dtype=itype)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    P = sp.csr_matrix((vals, cols.astype(itype), indptr), shape=(n, n))
    if list(dbn.order) != sorted(dbn.order):  # expansion order is not model order: columns need sorting
        P.sort_indices()
    else:
        P.has_sorted_indices = True
    return P


def dbn_transitions(dbn: DBN, terminal: np.ndarray, max_entries: int, op: DBNTransitions | None = None
                    ) -> TransitionOperator:
    """The operator a compiled DBN model keeps: the one rule choosing joint matrices or the matrix-free operator.

    The pipeline's products are mostly policy chains (option chains, evaluations, occupancies), so the rule
    compares a chain product: with the joint CSR matrices it reads one action's rows, ``nnz / A`` entries at
    about ``JOINT_FLOPS_PER_ENTRY`` flops of time each (a sparse product is bound by memory, a contraction by
    BLAS); with the operator it costs ``cost_per_sweep`` (its plan's flops, writes and steps, in flops).  The
    joint matrices are kept when they fit within ``max_entries`` and are cheaper.  Calibrated as the constants
    say.
    """
    if op is None:  # ``op``: the operator of these arguments, when the caller has built it already
        op = DBNTransitions(dbn, terminal, max_joint_entries=max_entries)
    if op.joint_entries_bound() > max_entries:
        return op
    nnz = op.nnz  # exact, counted by one contraction (the bound can be several times too large)
    joint_cost = JOINT_FLOPS_PER_ENTRY * nnz / max(1, dbn.n_actions)
    if nnz <= max_entries and joint_cost <= op.cost_per_sweep:
        return JointTransitions(dbn.shape, op.joint(max_entries=max_entries), structure=dbn)
    return op
