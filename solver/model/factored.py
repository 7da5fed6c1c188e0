"""A factored MDP kept factored: the DBN, reward terms and a terminal table, never a state-sized array.

What the online planner (``solver.queries.online``) and the joint-free attentional MDPs
(``solver.attention.factored``) read.  ``CompiledMDP`` lists every state (its rewards are ``(objectives, actions,
states)``, its terminal mask and ``mu0`` state-sized); this form holds only what the spec wrote:

- ``dbn``: the two-slice DBN (``solver.model.dbn.DBN``: one CPT per variable);
- per objective, reward *terms* ``r_j(x, a) = sum_terms table[a, x_vars]`` (the spec's ``{"terms": [...]}``);
- the terminal set as a boolean table over the variables it mentions (``{"any_of": [...]}``);
- the initial distribution as a short list of full states (``x0`` or ``mu0``);
- sensing costs and attention modes, as in ``CompiledMDP``.

A state is a row of value indices ``x = (x_0, .., x_{n-1})`` (SPEC §1); a batch of states is an ``(E, n)``
integer array.  ``sample`` draws next states by ancestral sampling through the CPTs in the DBN's topological
order (intra-slice parents first): ``P(x' | x, a) = prod_i P_i(x'_i | parents)``, exactly, at the cost of one
CPT row per variable and particle; terminal states stay where they are (SPEC §1).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from ..common.errors import InvalidModelError
from .compiled import AttentionMode, value_indices
from .dbn import DBN

__all__ = ["FactoredMDP", "RewardTerm"]


@dataclass(frozen=True, eq=False)
class RewardTerm:
    """One addend of an objective: ``table[a, x_{vars[0]}, x_{vars[1]}, ...]`` (``vars`` in model order)."""

    vars: tuple[int, ...]
    table: np.ndarray  # shape (n_actions, d_vars...)


@dataclass(frozen=True, eq=False)
class FactoredMDP:
    """A factored MDP without any state-sized array (see the module docstring).

    Attributes
    ----------
    variables, domains, actions
        As in ``CompiledMDP`` (model order; action order breaks ties, SPEC §7).
    dbn
        The transition DBN.
    rewards
        Per objective, its terms; ``objectives[task]`` is the task objective.
    terminal_vars, terminal_table
        ``x`` is terminal iff ``terminal_table[x_{terminal_vars}]`` (a 0-d ``False`` when nothing is terminal).
    initial_states, initial_probs
        ``mu0`` as full states ``(m, n)`` and their probabilities ``(m,)``.
    """

    variables: tuple[str, ...]
    domains: tuple[tuple[str, ...], ...]
    actions: tuple[str, ...]
    dbn: DBN
    rewards: tuple[tuple[RewardTerm, ...], ...]
    objectives: tuple[str, ...]
    terminal_vars: tuple[int, ...]
    terminal_table: np.ndarray
    initial_states: np.ndarray
    initial_probs: np.ndarray
    gamma: float
    sensing_costs: np.ndarray
    modes: tuple[AttentionMode, ...]
    task: int = 0
    name: str = ""

    # ------------------------------------------------------------------ shape
    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(d) for d in self.domains)

    @property
    def n_vars(self) -> int:
        return len(self.variables)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_states(self) -> int:
        """The product of the domains (a Python int: exact, never allocated)."""
        out = 1
        for d in self.shape:
            out *= d
        return out

    @property
    def full_cost(self) -> float:
        return float(self.sensing_costs.sum())

    def mode_saving(self, k: int) -> float:
        """``C_k``: the summed cost of the variables mode ``k`` does not attend (SPEC §2)."""
        mask = np.ones(self.n_vars, dtype=bool)
        mask[list(self.modes[k].attended)] = False
        return float(self.sensing_costs[mask].sum())

    @cached_property
    def task_terms(self) -> tuple[RewardTerm, ...]:
        return self.rewards[self.task]

    @cached_property
    def reward_bound(self) -> float:
        """An upper bound on ``max |r_task(x, a)|`` (the sum of each term's largest magnitude)."""
        return float(sum(np.abs(t.table).max(initial=0.0) for t in self.task_terms))

    def summary(self) -> dict[str, Any]:
        """What the model is, JSON-friendly (``CompiledMDP.summary``'s keys where they exist without the joint:
        ``n_states`` is the product of the domains, never listed)."""
        return {"name": self.name, "n_states": self.n_states, "n_actions": self.n_actions,
                "variables": list(self.variables), "domain_sizes": list(self.shape),
                "objectives": list(self.objectives),
                "modes": [{"name": m.name, "attended": [self.variables[i] for i in m.attended]} for m in self.modes],
                "gamma": self.gamma, "kind": "factored", "transitions": "DBN"}

    # ------------------------------------------------------------------ states
    def state_of(self, values: Mapping[str, Any] | Sequence[Any]) -> np.ndarray:
        """Value indices of a state given by value names (a mapping, or a sequence in model order)."""
        return np.array(value_indices(self.variables, self.domains, values), dtype=np.int64)

    def state_values(self, x: np.ndarray) -> dict[str, str]:
        return {v: self.domains[i][int(x[i])] for i, v in enumerate(self.variables)}

    def is_terminal(self, X: np.ndarray) -> np.ndarray:
        """Terminal flags of a batch ``(E, n)``."""
        X = np.asarray(X)
        if not self.terminal_vars:
            return np.full(X.shape[0], bool(self.terminal_table))
        return self.terminal_table[tuple(X[:, i] for i in self.terminal_vars)]

    @cached_property
    def _reward_groups(self) -> tuple[tuple[tuple[np.ndarray, np.ndarray], ...], ...]:
        """Per objective, its terms stacked by table shape: ``(tables (G, A, dims...), vars (G, k))``, so that
        the many one-variable terms of an IPPC reward are one gather."""
        out = []
        for terms in self.rewards:
            groups: dict[tuple[int, ...], list[RewardTerm]] = {}
            for t in terms:
                groups.setdefault(t.table.shape, []).append(t)
            out.append(tuple((np.stack([t.table for t in g]), np.array([t.vars for g_t in [g] for t in g_t],
                                                                       dtype=np.int64).reshape(len(g), -1))
                             for g in groups.values()))
        return tuple(out)

    def reward(self, X: np.ndarray, a: np.ndarray, objective: int | None = None) -> np.ndarray:
        """``r_j(x, a)`` for a batch of states ``(E, n)`` and actions ``(E,)`` (task objective by default)."""
        out = np.zeros(X.shape[0])
        for tables, tvars in self._reward_groups[self.task if objective is None else objective]:
            g = np.arange(tables.shape[0])[None, :]
            idx = (g, a[:, None]) + tuple(X[:, tvars[:, j]] for j in range(tvars.shape[1]))
            out += tables[idx].sum(axis=1)
        return out

    def initial(self, E: int, rng: np.random.Generator) -> np.ndarray:
        """``E`` initial states drawn from ``mu0``, shape ``(E, n)``."""
        if len(self.initial_probs) == 1:
            return np.repeat(self.initial_states, E, axis=0)
        j = rng.choice(len(self.initial_probs), size=E, p=self.initial_probs)
        return self.initial_states[j]

    # ------------------------------------------------------------------ the ancestral sampler
    @cached_property
    def _sampling_tables(self) -> tuple[tuple[np.ndarray, tuple[int, ...], tuple[int, ...], np.ndarray], ...]:
        """Per variable, in topological order: the CPTs' cumulative rows flattened to ``(A * parent rows, d_i)``
        (1 from the last value of positive probability on, so a uniform draw below 1 lands on a possible value;
        a binary variable keeps only its first column), its current and next-slice parents and their strides
        in the flat row index ``a * rows + sum_p x_p stride_p``."""
        out = []
        for i in self.dbn.order:
            f = self.dbn.factors[i]
            p = f.stacked
            cdf = np.cumsum(p, axis=-1)
            d = p.shape[-1]
            last = d - 1 - np.argmax((p > 0)[..., ::-1], axis=-1)  # the last value of positive probability
            cdf[np.arange(d) >= last[..., None]] = 1.0  # rounding can never select a value of probability 0
            dims = p.shape[:-1]  # (A, parents...)
            strides = np.array([int(np.prod(dims[j + 1:], dtype=np.int64)) for j in range(len(dims))], dtype=np.int64)
            flat = cdf.reshape(-1, d)
            out.append((flat[:, 0].copy() if d == 2 else flat, f.cur_parents, f.next_parents, strides))
        return tuple(out)

    def sample(self, X: np.ndarray, a: np.ndarray, rng: np.random.Generator | None = None,
               U: np.ndarray | None = None) -> np.ndarray:
        """One next state per row of ``X`` (``(E, n)``) under actions ``a`` (``(E,)``): ancestral sampling through
        the CPTs in topological order, one uniform draw per variable and row -- ``U[j, e]`` for the ``j``-th
        variable of ``dbn.order`` (``(n, E)``; given by a caller that shares draws between batches, else drawn from
        ``rng``).  Terminal rows stay."""
        X = np.asarray(X, dtype=np.int64)
        a = np.asarray(a, dtype=np.int64)
        E = X.shape[0]
        if U is None:
            if rng is None:
                raise ValueError("give rng or U")
            U = rng.random((self.n_vars, E))
        out = np.empty_like(X)
        for j, (i, (cdf, cur, nxt, strides)) in enumerate(zip(self.dbn.order, self._sampling_tables, strict=True)):
            row = a * strides[0]
            for p, st in zip(cur, strides[1:], strict=False):
                row = row + X[:, p] * st
            for p, st in zip(nxt, strides[1 + len(cur):], strict=True):
                row = row + out[:, p] * st
            if cdf.ndim == 1:  # binary: the value is 1 exactly when the draw passes P(value 0)
                out[:, i] = U[j] >= cdf[row]
            else:
                out[:, i] = (U[j][:, None] >= cdf[row]).sum(axis=1)
        term = self.is_terminal(X)
        if term.any():
            out[term] = X[term]
        return out

    def validate(self) -> FactoredMDP:
        """The invariants the planner relies on (the parser checks each field; this checks they agree)."""
        n, A = self.n_vars, self.n_actions
        if self.dbn.shape != self.shape or self.dbn.n_actions != A:
            raise InvalidModelError("/transitions", "the DBN's shape or actions are not the model's")
        if not 0 <= self.task < len(self.objectives) or len(self.rewards) != len(self.objectives):
            raise InvalidModelError("/task", "one term list per objective, and a known task objective")
        if not 0.0 < self.gamma < 1.0:
            raise InvalidModelError("/gamma", f"must be in (0, 1), got {self.gamma}")
        if self.initial_states.ndim != 2 or self.initial_states.shape[1] != n:
            raise InvalidModelError("/mu0", "initial states must be full states")
        if self.sensing_costs.shape != (n,) or (self.sensing_costs < 0).any():
            raise InvalidModelError("/sensing_costs", "one cost >= 0 per variable")
        for j, terms in enumerate(self.rewards):
            for t in terms:
                if t.table.shape != (A,) + tuple(self.shape[i] for i in t.vars):
                    raise InvalidModelError(f"/objectives/{self.objectives[j]}", "a term's table has the wrong shape")
        return self
