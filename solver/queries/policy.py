"""Policies on the user's terms: variable values -> option ``(mode name, t)`` (or a distribution), or action name."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.compiled import CompiledMDP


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

    def usage(self) -> dict[str, int]:
        """How many decision states choose each option."""
        counts = np.bincount(self.choice[self.choice >= 0], minlength=len(self.options))
        return {f"{m}:{t}": int(c) for (m, t), c in zip(self.options, counts) if c}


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


__all__ = ["ActionPolicy", "OptionPolicy", "RandomizedOptionPolicy", "StatePolicy"]
