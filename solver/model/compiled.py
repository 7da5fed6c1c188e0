"""The one compiled form that everything downstream consumes (SPEC §1–2).

Index convention: a state is the tuple ``(x_0, ..., x_{n-1})`` of value indices; its flat index is
``numpy.ravel_multi_index(x, shape)`` — mixed radix, row-major, ``X_0`` most significant.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..common.errors import InvalidModelError
from .automaton import TaskAutomaton
from .transitions import PROB_TOL, ChainOperator, TransitionOperator


@dataclass(frozen=True)
class AttentionMode:
    """Attention mode ``k``: the set ``I_k`` of attended variables (indices, in model order)."""

    name: str
    attended: tuple[int, ...]


def value_indices(variables: Sequence[str], domains: Sequence[Sequence[str]],
                  values: Mapping[str, Any] | Sequence[Any]) -> list[int]:
    """Value indices of a state given by its values' names (a mapping over ``variables``, or a sequence in their
    order): the one reading of a user's state, of flat and factored models alike; errors name ``/state/...``."""
    if isinstance(values, Mapping):
        missing = [v for v in variables if v not in values]
        if missing:
            raise InvalidModelError("/state", f"missing variable(s) {missing}")
        unknown = [k for k in values if k not in variables]
        if unknown:
            raise InvalidModelError("/state", f"unknown variable(s) {unknown}")
        seq = [values[v] for v in variables]
    else:
        seq = list(values)
        if len(seq) != len(variables):
            raise InvalidModelError("/state", f"expected {len(variables)} values, got {len(seq)}")
    out = []
    for i, v in enumerate(seq):
        try:
            out.append(list(domains[i]).index(str(v)))
        except ValueError:
            raise InvalidModelError(f"/state/{variables[i]}",
                                    f"unknown value {v!r} of variable {variables[i]!r}") from None
    return out


@dataclass(frozen=True, eq=False)
class CompiledMDP:
    """A factored MDP in sparse tabular form.

    Attributes
    ----------
    variables, domains
        Variable names and, per variable, its value names (domain order = value index).
    actions
        Action names; order matters for tie-breaking (SPEC §7).
    transitions
        ``P(s' | s, a)`` over flat state indices, as a ``TransitionOperator`` (joint CSR matrices or a two-slice
        DBN's matrix-free operator); every step downstream uses only its protocol.
    R
        Expected rewards, shape ``(n_objectives, n_actions, n_states)``: ``R[j, a, s] = r_j(s, a)``.
    objectives
        Objective names; ``objectives[task]`` is the task objective used for sub-policies and ``G``.
    mu0
        Initial distribution over flat states, shape ``(n_states,)``.
    terminal
        Boolean mask of absorbing zero-reward states (nothing is sensed there), shape ``(n_states,)``.
    gamma
        Discount factor in (0, 1).
    sensing_costs
        Per-variable sensing cost ``c_i >= 0`` per step, shape ``(n_vars,)``.
    modes
        Non-null attention modes ``1..m``; the null mode (all variables) is implicit.
    kind
        Where the model came from: ``"explicit"``, ``"factored"`` or ``"capture"`` (informational).
    automaton
        A temporal product's task (SPEC §8: its DFA, the propositions' labels, the accepting states); ``None``
        for any other model.
    """

    variables: tuple[str, ...]
    domains: tuple[tuple[str, ...], ...]
    actions: tuple[str, ...]
    transitions: TransitionOperator
    R: np.ndarray
    objectives: tuple[str, ...]
    mu0: np.ndarray
    terminal: np.ndarray
    gamma: float
    sensing_costs: np.ndarray
    modes: tuple[AttentionMode, ...]
    task: int = 0
    name: str = ""
    kind: str = ""
    automaton: TaskAutomaton | None = None

    # ------------------------------------------------------------------ shape
    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(d) for d in self.domains)

    @property
    def n_states(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def nnz(self) -> int:
        """Non-zero joint transitions (counted, not built, for structured operators)."""
        return int(self.transitions.nnz)

    def joint(self) -> tuple[sp.csr_matrix, ...]:
        """The joint CSR matrices ``P[a]`` (built on first use for structured operators)."""
        return self.transitions.joint()

    def chain(self, action_of_state: np.ndarray) -> ChainOperator:
        """Markov chain ``P_pi[s, s'] = P(s' | s, pi(s))`` of a deterministic policy (never the joint matrix)."""
        return self.transitions.chain(action_of_state)

    @property
    def r_task(self) -> np.ndarray:
        """Task reward, shape ``(n_actions, n_states)``."""
        return self.R[self.task]

    # ------------------------------------------------------------ state names
    def state_index(self, values: Mapping[str, Any] | Sequence[Any]) -> int:
        """Flat index of a state given by value names (or value indices), as a mapping or in model order."""
        return int(np.ravel_multi_index(value_indices(self.variables, self.domains, values), self.shape))

    def state_values(self, s: int) -> dict[str, str]:
        """The user's variable values of flat state ``s``."""
        idx = np.unravel_index(int(s), self.shape)
        return {v: self.domains[i][int(idx[i])] for i, v in enumerate(self.variables)}

    def state_matrix(self) -> np.ndarray:
        """Value indices of every state, shape ``(n_states, n_vars)`` (int32)."""
        return np.stack(np.unravel_index(np.arange(self.n_states), self.shape), axis=1).astype(np.int32)

    # ---------------------------------------------------------------- checks
    def validate(self) -> CompiledMDP:
        """Check the invariants every downstream step relies on; raise ``InvalidModelError`` naming the field."""
        n, na = self.n_states, self.n_actions
        if len(self.domains) != len(self.variables) or any(len(d) == 0 for d in self.domains):
            raise InvalidModelError("/variables", "one non-empty domain per variable")
        for fld, names in (("variables", self.variables), ("actions", self.actions),
                           ("objectives", self.objectives), ("modes", [m.name for m in self.modes])):
            if len(set(names)) != len(names):
                raise InvalidModelError(f"/{fld}", f"duplicate names in {list(names)}")
        for i, d in enumerate(self.domains):
            if len(set(d)) != len(d):
                raise InvalidModelError(f"/variables/{i}/values", "duplicate value names")
        if not 0 <= self.task < len(self.objectives):
            raise InvalidModelError("/task", f"task objective index {self.task} out of range")
        if not (0.0 < self.gamma < 1.0) or not np.isfinite(self.gamma):
            raise InvalidModelError("/gamma", f"must be in (0, 1), got {self.gamma}")
        if self.transitions.shape != self.shape or self.transitions.n_actions != na:
            got = (self.transitions.shape, self.transitions.n_actions)
            raise InvalidModelError("/transitions", f"operator over (shape, actions) {got}, not {(self.shape, na)}")
        if self.terminal.shape != (n,) or self.terminal.dtype != bool:
            raise InvalidModelError("/terminal", "must be a boolean mask over the states")
        self.transitions.validate(self.state_values, self.actions, self.terminal)
        if self.R.shape != (len(self.objectives), na, n):
            raise InvalidModelError("/objectives", f"reward array shape {self.R.shape}, expected "
                                                    f"{(len(self.objectives), na, n)}")
        if not np.all(np.isfinite(self.R)):
            raise InvalidModelError("/objectives", "rewards must be finite (NaN/inf found)")
        if self.mu0.shape != (n,) or not np.all(np.isfinite(self.mu0)) or self.mu0.min() < 0 \
                or abs(self.mu0.sum() - 1.0) > PROB_TOL:
            raise InvalidModelError("/mu0", "must be a probability distribution over the states")
        if self.sensing_costs.shape != (len(self.variables),) or not np.all(np.isfinite(self.sensing_costs)) \
                or (self.sensing_costs < 0).any():
            raise InvalidModelError("/sensing_costs", "one finite cost >= 0 per variable")
        for k, m in enumerate(self.modes):
            if not m.attended or any(not 0 <= i < len(self.variables) for i in m.attended) \
                    or list(m.attended) != sorted(set(m.attended)):
                raise InvalidModelError(f"/modes/{k}", "attended variables must be known, distinct, in model order")
        if self.automaton is not None:
            a = self.automaton
            if a.variable != len(self.variables) - 1 or len(self.domains[a.variable]) != a.dfa.n_states \
                    or a.accepting.shape != (n,) or a.accepting.dtype != bool or (a.accepting & ~self.terminal).any():
                raise InvalidModelError("/automaton", "the task's automaton must range over the last variable and "
                                                      "mark accepting states among the terminal ones")
        if self.terminal.any():
            t = np.flatnonzero(self.terminal)
            if np.any(self.R[:, :, t] != 0):
                raise InvalidModelError("/terminal", "every reward must be 0 in terminal states")
        return self

    # ------------------------------------------------------------- derived
    def mode_saving(self, k: int) -> float:
        """One-step sensor-deactivating reward ``C_k`` = sum of costs of the variables mode ``k`` does not attend."""
        mask = np.ones(len(self.variables), dtype=bool)
        mask[list(self.modes[k].attended)] = False
        return float(self.sensing_costs[mask].sum())

    @property
    def full_cost(self) -> float:
        """Cost of sensing every variable for one step."""
        return float(self.sensing_costs.sum())

    def summary(self) -> dict[str, Any]:
        # A DBN operator (or joint matrices expanded from a DBN) knows whether a mode is parent-closed (its M_k is
        # then the marginal DBN, built from the tables alone); operators without parent structure say None.
        closed = getattr(self.transitions, "parent_closed", None)
        return {"name": self.name, "n_states": self.n_states, "n_actions": self.n_actions,
                "n_transitions": self.nnz, "variables": list(self.variables),
                "domain_sizes": list(self.shape), "objectives": list(self.objectives),
                "modes": [{"name": m.name, "attended": [self.variables[i] for i in m.attended],
                           "parent_closed": closed(m.attended) if closed is not None else None}
                          for m in self.modes],
                "work_per_sweep": float(self.transitions.work_per_sweep),
                "gamma": self.gamma, "n_terminal": int(self.terminal.sum()), "kind": self.kind,
                "transitions": type(self.transitions).__name__}


def reward_of_policy(model: CompiledMDP, action_of_state: np.ndarray, objective: int | None = None) -> np.ndarray:
    """``r_j(s, pi(s))`` for one objective (task by default)."""
    j = model.task if objective is None else objective
    return model.R[j][action_of_state, np.arange(model.n_states)]
