"""Policies on the user's terms: variable values -> option ``(mode name, t)`` (or a distribution), or action name.

Also the one interface ``simulate`` and the ``Controller`` ask of a policy of options, offline or online
(``OptionChooser.choose``: the option to start at full observations), and the one reading of what the options
run (``OptionView``: each option's mode, length, attended variables and action), built from ``M_T`` for an offline
policy and by the planner for an online one (``solver.queries.online.OnlinePlanner.option_view``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from ..attention.options import OptionModel
from ..model.compiled import CompiledMDP


def _flat_terminal(model: CompiledMDP, X: np.ndarray) -> np.ndarray:
    """Terminal flags of full states ``(E, n)`` of a compiled model."""
    return model.terminal[np.ravel_multi_index(tuple(np.asarray(X).T), model.shape)]


@runtime_checkable
class OptionChooser(Protocol):
    """What ``simulate`` and the ``Controller`` call at a decision epoch (a full observation), for every policy of
    options: ``OptionPolicy``, ``RandomizedOptionPolicy`` and the online planner.

    ``choose(X, keys, u)``: ``X`` ``(E, n)`` full states (value indices, model order), ``keys`` ``(E, 2)`` the
    decisions' ``(episode, time)``, ``u`` ``(E,)`` uniform draws in ``[0, 1)`` when ``needs_draw`` (else None);
    returns ``(E,)`` option indices (``-1``: the policy has no option there).
    """

    needs_draw: bool

    def choose(self, X: np.ndarray, keys: np.ndarray, u: np.ndarray | None) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class OptionView:
    """What the options of a policy run, read the same way offline and online (SPEC §4, §10).

    ``option_mode[o]``/``option_length[o]``: option ``o``'s mode index and ``t``; per mode its name, attended
    variables (model order), the shape of ``Y_k`` and ``pi_k`` over ``Y_k`` (``acts``), and ``saving`` ``C_k``.
    ``fixed_action[o] >= 0`` makes option ``o`` that primitive action (the full-observation planner: one pseudo
    mode attending every variable, nothing saved).  ``terminal(X)`` flags full states ``(E, n)``;
    ``full_cost`` is what sensing every variable costs on a step (0 when nothing is priced).
    """

    T: int
    variables: tuple[str, ...]
    domains: tuple[tuple[str, ...], ...]
    actions: tuple[str, ...]
    mode_names: tuple[str, ...]
    attended: tuple[tuple[int, ...], ...]
    yshape: tuple[tuple[int, ...], ...]
    acts: tuple[np.ndarray, ...]
    saving: np.ndarray
    option_mode: np.ndarray
    option_length: np.ndarray
    fixed_action: np.ndarray
    terminal: Callable[[np.ndarray], np.ndarray]
    full_cost: float
    convention: str

    @classmethod
    def of_option_model(cls, om: OptionModel) -> OptionView:
        """The options of ``M_T``: ``(k, t)``, ``k`` major, ``t`` minor."""
        m = om.model
        n = om.n_options
        subs = om.subpolicies
        return cls(om.T, tuple(m.variables), tuple(tuple(d) for d in m.domains), tuple(m.actions),
                   tuple(om.mode_names), tuple(tuple(s.abstraction.attended) for s in subs),
                   tuple(tuple(s.abstraction.shape) for s in subs),
                   tuple(np.asarray(s.action_of_y, dtype=np.int64) for s in subs), np.asarray(om.saving, dtype=float),
                   np.arange(n) // om.T, np.arange(n) % om.T + 1, np.full(n, -1, dtype=np.int64),
                   partial(_flat_terminal, m), m.full_cost, om.convention)

    @property
    def n_options(self) -> int:
        return int(self.option_mode.size)

    def option(self, o: int) -> tuple[int, int]:
        """Option index -> ``(mode index, t)``."""
        return int(self.option_mode[o]), int(self.option_length[o])

    def action(self, O: np.ndarray, X: np.ndarray) -> np.ndarray:
        """The action of running option ``O[e]`` in full state ``X[e]``: ``pi_k(f_k(x))``, read from the attended
        variables alone (or the option's own primitive action)."""
        O = np.asarray(O, dtype=np.int64)
        a = self.fixed_action[O].copy()
        K = self.option_mode[O]
        for k, att in enumerate(self.attended):
            sel = (K == k) & (a < 0)
            if sel.any():
                y = np.ravel_multi_index(tuple(X[sel][:, i] for i in att), self.yshape[k])
                a[sel] = self.acts[k][y]
        return a


class OptionUsage(NamedTuple):
    """How many decision states of a deterministic policy choose the option ``(mode, t)``."""

    mode: str
    t: int
    decision_states: int


@dataclass(frozen=True, eq=False)
class StatePolicy:
    """What every policy offers: its view in one state (``at_index``) and, from it, lookups and tables."""

    model: CompiledMDP

    def at_index(self, s: int) -> dict[str, Any]:
        raise NotImplementedError

    def defined(self) -> np.ndarray:
        """Flat states where the policy makes a decision."""
        raise NotImplementedError

    def lookup(self, state: Mapping[str, Any] | Sequence[Any]) -> dict[str, Any]:
        """The decision in a state given by variable values (names, or value indices in model order)."""
        return self.at_index(self.model.state_index(state))

    def at_initial(self) -> dict[str, Any]:
        """The decision at the most likely initial state (``x0`` when ``mu0`` is a point mass)."""
        return self.at_index(int(np.argmax(self.model.mu0)))

    def table(self, limit: int | None = None) -> list[dict[str, Any]]:
        """Rows ``{"state": {...}, ...decision}`` for the states where it decides, in flat-state order."""
        idx = self.defined()
        if limit is not None:
            idx = idx[:limit]
        return [{"state": self.model.state_values(int(s)), **self.at_index(int(s))} for s in idx]


@dataclass(frozen=True, eq=False)
class OptionPolicy(StatePolicy):
    """A deterministic policy of ``M_T``: ``choice[x]`` indexes ``options`` (``-1`` on terminal states)."""

    options: tuple[tuple[str, int], ...]  # (mode name, t), k major, t minor
    choice: np.ndarray

    def at_index(self, s: int) -> dict[str, Any]:
        c = int(self.choice[s])
        if c < 0:
            return {"terminal": True}
        mode, t = self.options[c]
        return {"mode": mode, "t": t}

    def defined(self) -> np.ndarray:
        return np.flatnonzero(self.choice >= 0)

    needs_draw = False

    def choose(self, X: np.ndarray, keys: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """``choice`` at full states ``X`` (``OptionChooser``; the keys and draws are not needed)."""
        return np.asarray(self.choice, dtype=np.int64)[np.ravel_multi_index(tuple(np.asarray(X).T),
                                                                            self.model.shape)]

    def usage_items(self) -> tuple[OptionUsage, ...]:
        """How many decision states choose each option, in the order of the options (those chosen somewhere)."""
        counts = np.bincount(self.choice[self.choice >= 0], minlength=len(self.options))
        return tuple(OptionUsage(m, int(t), int(c)) for (m, t), c in zip(self.options, counts) if c)

    def usage(self) -> dict[str, int]:
        """``usage_items`` keyed ``"mode:t"`` (the library's summary and the CLI's)."""
        return {f"{u.mode}:{u.t}": u.decision_states for u in self.usage_items()}


@dataclass(frozen=True, eq=False)
class RandomizedOptionPolicy(StatePolicy):
    """A randomized stationary policy of ``M_T``: ``probs[x, o]`` = probability of option ``o`` in state ``x``.

    Rows of terminal states are all zero.  Options are ``(mode name, t)``, ``k`` major and ``t`` minor.
    """

    options: tuple[tuple[str, int], ...]
    probs: np.ndarray  # (S, n_options)

    def at_index(self, s: int) -> dict[str, Any]:
        row = self.probs[int(s)]
        if not row.any():
            return {"terminal": True} if self.model.terminal[int(s)] else {"unreached": True}
        idx = np.flatnonzero(row > 0)
        if idx.size == 1:
            mode, t = self.options[int(idx[0])]
            return {"mode": mode, "t": t}
        return {"randomized": [{"mode": self.options[int(o)][0], "t": self.options[int(o)][1],
                                "probability": float(row[o])} for o in idx]}

    def defined(self) -> np.ndarray:
        return np.flatnonzero(self.probs.any(axis=1))

    needs_draw = True

    def choose(self, X: np.ndarray, keys: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """The option of cumulative probability passing ``u * total`` in each state's row (``OptionChooser``;
        ``-1`` where the row is empty)."""
        if u is None:
            raise ValueError("a randomized policy needs the decisions' draws u")
        cum = np.cumsum(self.probs[np.ravel_multi_index(tuple(np.asarray(X).T), self.model.shape)], axis=1)
        o = np.minimum((cum <= np.asarray(u)[:, None] * cum[:, -1:]).sum(axis=1), self.probs.shape[1] - 1)
        return np.where(cum[:, -1] > 0, o, -1).astype(np.int64)

    @property
    def randomized_states(self) -> np.ndarray:
        """Flat states where more than one option has positive probability."""
        return np.flatnonzero((self.probs > 0).sum(axis=1) > 1)


@dataclass(frozen=True, eq=False)
class ActionPolicy(StatePolicy):
    """A deterministic policy of a flat MDP: ``action[x]`` indexes ``model.actions``."""

    action: np.ndarray

    def at_index(self, s: int) -> dict[str, Any]:
        return {"action": self.model.actions[int(self.action[s])]}

    def defined(self) -> np.ndarray:
        return np.flatnonzero(~self.model.terminal)


__all__ = ["ActionPolicy", "OptionChooser", "OptionPolicy", "OptionView", "RandomizedOptionPolicy", "StatePolicy"]
