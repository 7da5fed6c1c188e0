"""Attentional MDPs ``M_k`` built from the DBN alone (SPEC §3), for models whose joint space cannot be listed.

``solver.attention.abstraction.attentional_mdp`` forms ``Agg_k P_a Proj_k`` through the compiled model's operator
and state-sized ``f_k``/``Agg_k``; here the same ``M_k`` comes from the CPTs, the reward terms and the terminal
table of a ``solver.model.factored.FactoredMDP``, with a *product* disaggregation ``D_k(x | y) = prod_{i not in
I_k} u_i(x_i)`` (``u_i`` uniform by default -- SPEC §3's uniform disaggregation is this product -- or one given
distribution per variable; per-state weights are a state-sized array and are refused):

- ``P_k(y' | y, a) = sum_{x_U} D(x_U) (1 - term(x)) sum_{x'_U} prod_i P_i(x'_i | ..) + tau(y) 1[y' = y]``, with
  ``tau(y) = sum_{x_U} D(x_U) term(x)`` the disaggregated weight of terminal states in the block (their rows are
  self-loops, SPEC §1).  For a *parent-closed* mode the sum over ``x'_U`` leaves the attended CPTs alone
  (the marginal DBN, ``DBN.marginal``) and the sum over ``x_U`` only ``1 - tau(y)``: its joint over ``Y_k`` is
  expanded from the marginal DBN (sparse).  Otherwise one contraction (``opt_einsum``) of the attended
  variables' CPTs, the CPTs of their next-slice ancestors, the ``u_i`` of the unattended current variables read
  and the non-terminal table, with output ``(action, y, y')``: its size is ``A |Y_k|^2``, its work that of the
  factors it reads -- never the joint space.
- ``r_k(y, a) = sum_terms sum_{x_U} D(x_U) table[a, x_vars]``, term by term (exact for any mode).

Both equal today's ``attentional_mdp`` on models small enough to compile (tested to 1e-12).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import opt_einsum as oe
import scipy.sparse as sp

from ..common.errors import InvalidModelError, ModelTooLargeError
from ..model.dbn import DBNTransitions
from ..model.factored import FactoredMDP

__all__ = ["FactoredAbstraction", "FactoredSubPolicy", "MAX_DENSE_ABSTRACTION", "factored_attentional_mdp",
           "product_weights"]

# Largest dense ``(A, |Y_k|, |Y_k|)`` output of a mode that is not parent-closed (8 bytes each).
MAX_DENSE_ABSTRACTION = 50_000_000

ProductWeights = tuple[np.ndarray, ...]


@dataclass(frozen=True, eq=False)
class FactoredAbstraction:
    """``M_k`` over ``Y_k`` (the attended variables' values, mixed radix in model order, SPEC §2).

    ``P[a]``: CSR ``(|Y_k|, |Y_k|)``; ``r``: ``(n_actions, |Y_k|)`` task reward; ``parent_closed``: how it was built.
    """

    mode: int
    name: str
    attended: tuple[int, ...]
    shape: tuple[int, ...]
    P: tuple[sp.csr_matrix, ...]
    r: np.ndarray
    gamma: float
    parent_closed: bool

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def abstract_states(self, X: np.ndarray) -> np.ndarray:
        """``f_k(x)`` as flat indices into ``Y_k`` for a batch of full states ``(E, n)``."""
        return np.ravel_multi_index(tuple(X[:, i] for i in self.attended), self.shape)


@dataclass(frozen=True, eq=False)
class FactoredSubPolicy:
    """``pi_k`` of a ``FactoredAbstraction``: one action per abstract state, its value and the value's bound."""

    abstraction: FactoredAbstraction
    action_of_y: np.ndarray
    value_of_y: np.ndarray
    bound: float

    def act(self, X: np.ndarray) -> np.ndarray:
        """``pi_k(f_k(x))`` for a batch of full states ``(E, n)``: reads the attended variables only."""
        return self.action_of_y[self.abstraction.abstract_states(X)]

    def value(self, X: np.ndarray) -> np.ndarray:
        """``V_k(f_k(x))`` for a batch of full states."""
        return self.value_of_y[self.abstraction.abstract_states(X)]


def product_weights(fm: FactoredMDP, attended: Sequence[int], weights: ProductWeights | None) -> list[np.ndarray]:
    """``u_i`` for every variable (normalised; only the unattended ones are used), checked as SPEC §3 says."""
    if weights is None:
        return [np.full(d, 1.0 / d) for d in fm.shape]
    if not isinstance(weights, tuple):
        raise InvalidModelError("/disaggregation", "the joint-free M_k takes one distribution per variable (a "
                                                   "product disaggregation); per-state weights list every state")
    if len(weights) != fm.n_vars:
        raise InvalidModelError("/disaggregation", f"one distribution per variable ({fm.n_vars}), got {len(weights)}")
    out = []
    att = set(attended)
    for i, wi in enumerate(weights):
        wi = np.asarray(wi, dtype=float)
        if wi.shape != (fm.shape[i],) or not np.all(np.isfinite(wi)) or (wi < 0).any():
            raise InvalidModelError(f"/disaggregation/{i}", f"{fm.shape[i]} finite weights >= 0")
        if i in att:
            if (wi <= 0).any():
                raise InvalidModelError("/disaggregation", "all weights are zero in the block of an abstract state "
                                                           f"(variable {fm.variables[i]} has a zero weight)")
            out.append(wi / wi.sum())
            continue
        if wi.sum() <= 0:
            raise InvalidModelError(f"/disaggregation/{i}", "the weights of an unattended variable are all 0")
        out.append(wi / wi.sum())
    return out


def _sym(labels: dict[tuple[str, int], str], key: tuple[str, int]) -> str:
    if key not in labels:
        labels[key] = oe.get_symbol(len(labels))
    return labels[key]


def factored_attentional_mdp(fm: FactoredMDP, mode: int, weights: ProductWeights | None = None
                             ) -> FactoredAbstraction:
    """``M_k`` of mode ``mode`` (an index into ``fm.modes``) from the factors alone (see the module docstring).

    Raises ``ModelTooLargeError`` at ``/modes`` when a mode that is not parent-closed has a dense output over
    ``MAX_DENSE_ABSTRACTION`` entries.
    """
    m = fm.modes[mode]
    att = tuple(m.attended)
    dbn = fm.dbn
    A = fm.n_actions
    ysh = tuple(fm.shape[i] for i in att)
    ny = int(np.prod(ysh, dtype=np.int64))
    u = product_weights(fm, att, weights)
    tau = _terminal_share(fm, att, u, ysh)
    closed = dbn.parent_closed(att)
    if closed:
        marg = DBNTransitions(dbn.marginal(att)).joint()
        keep = sp.diags(1.0 - tau.ravel())
        M = [keep @ Ma for Ma in marg]
    else:
        if A * ny * ny > MAX_DENSE_ABSTRACTION:
            raise ModelTooLargeError("/modes", f"mode {m.name!r} is not parent-closed and its dense M_k would hold "
                                               f"{A * ny * ny} entries > {MAX_DENSE_ABSTRACTION}")
        M = [sp.csr_matrix(dense) for dense in _contract_transitions(fm, att, u)]
    loop = sp.diags(tau.ravel())
    P = []
    for Ma in M:
        Pk = (Ma + loop).tocsr()
        Pk.eliminate_zeros()
        Pk.sort_indices()
        P.append(Pk)
    return FactoredAbstraction(mode=mode, name=m.name, attended=att, shape=ysh, P=tuple(P),
                               r=_abstract_reward(fm, att, u, ysh), gamma=fm.gamma, parent_closed=closed)


def _terminal_share(fm: FactoredMDP, att: tuple[int, ...], u: list[np.ndarray], ysh: tuple[int, ...]) -> np.ndarray:
    """``tau(y)`` shaped like ``Y_k``: the disaggregated weight of terminal states in each block."""
    if not fm.terminal_vars:
        return np.full(ysh, float(bool(fm.terminal_table)))
    return _average(fm.terminal_table.astype(float), fm.terminal_vars, att, u, ysh)


def _average(table: np.ndarray, tvars: tuple[int, ...], att: tuple[int, ...], u: list[np.ndarray],
             ysh: tuple[int, ...]) -> np.ndarray:
    """``sum_{x_U} D(x_U) table[x_tvars]`` broadcast over ``Y_k`` (``table``'s leading axes may carry extra
    axes before ``tvars``' axes: they are kept in front)."""
    lead = table.ndim - len(tvars)
    out = table
    for ax in range(len(tvars) - 1, -1, -1):  # contract the unattended axes, last first (indices stay valid)
        i = tvars[ax]
        if i not in att:
            out = np.tensordot(out, u[i], axes=([lead + ax], [0]))
    full = [ysh[j] if i in tvars else 1 for j, i in enumerate(att)]  # the kept axes are in model order too
    return np.broadcast_to(out.reshape(out.shape[:lead] + tuple(full)), out.shape[:lead] + ysh)


def _abstract_reward(fm: FactoredMDP, att: tuple[int, ...], u: list[np.ndarray], ysh: tuple[int, ...]) -> np.ndarray:
    """``r_k[a, y]`` term by term."""
    r = np.zeros((fm.n_actions,) + ysh)
    for t in fm.task_terms:
        r += _average(t.table, t.vars, att, u, ysh)
    return r.reshape(fm.n_actions, -1)


def _contract_transitions(fm: FactoredMDP, att: tuple[int, ...], u: list[np.ndarray]) -> np.ndarray:
    """``sum_{x_U} D (1 - term) sum_{x'_U} prod P_i``, shape ``(A, |Y_k|, |Y_k|)``, one ``opt_einsum`` contraction."""
    dbn = fm.dbn
    need: list[int] = []
    stack = list(att)
    while stack:  # the attended variables and their next-slice ancestors
        i = stack.pop()
        if i in need:
            continue
        need.append(i)
        stack.extend(dbn.factors[i].next_parents)
    labels: dict[tuple[str, int], str] = {}
    act = _sym(labels, ("a", 0))
    arrays: list[np.ndarray] = []
    subs: list[str] = []
    cur_read: set[int] = set()
    for i in sorted(need):
        f = dbn.factors[i]
        arrays.append(f.stacked)
        subs.append(act + "".join(_sym(labels, ("x", p)) for p in f.cur_parents)
                    + "".join(_sym(labels, ("y", p)) for p in f.next_parents) + _sym(labels, ("y", i)))
        cur_read |= set(f.cur_parents)
    if fm.terminal_vars:
        arrays.append(1.0 - fm.terminal_table.astype(float))
        subs.append("".join(_sym(labels, ("x", i)) for i in fm.terminal_vars))
        cur_read |= set(fm.terminal_vars)
    elif bool(fm.terminal_table):  # every state terminal: nothing moves but by the self-loop
        arrays.append(np.zeros(()))
        subs.append("")
    for i in sorted(cur_read | set(att)):  # D over the unattended current variables read; ones on the attended
        arrays.append(u[i] if i not in att else np.ones(fm.shape[i]))
        subs.append(_sym(labels, ("x", i)))
    out = act + "".join(labels[("x", i)] for i in att) + "".join(labels[("y", i)] for i in att)
    dense = oe.contract(",".join(subs) + "->" + out, *arrays, optimize="auto")
    ny = int(np.prod([fm.shape[i] for i in att], dtype=np.int64))
    return np.ascontiguousarray(dense.reshape(fm.n_actions, ny, ny))
