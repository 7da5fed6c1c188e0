"""The automaton of a temporal task (SPEC §8) and its declared place on a compiled model.

``DFA`` is a complete deterministic automaton over the letters ``2^props`` (``solver.model.temporal`` builds it
from a formula or a given automaton and minimises it); ``TaskAutomaton`` is what a temporal product carries
beside its states (``CompiledMDP.automaton``): the DFA, the propositions' labelling of the base model's variables
and the accepting product states, so the queries, the simulator and the controller read them from one typed field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Per proposition: (the base variables its truth depends on, in model order; a boolean mask over their joint
# values, axes in that order).
Labels = tuple[tuple[tuple[int, ...], np.ndarray], ...]


@dataclass(frozen=True, eq=False)
class DFA:
    """A complete deterministic automaton over the letters ``2^props``.

    Letter ``l`` is the valuation in which proposition ``j`` holds iff bit ``j`` of ``l`` is set; ``delta[q, l]``
    is the successor of state ``q``.  State 0 is the initial state (after ``minimise``, states are numbered in
    breadth-first order from it).
    """

    props: tuple[str, ...]
    states: tuple[str, ...]
    initial: int
    accepting: np.ndarray  # bool (n_states,)
    delta: np.ndarray  # int64 (n_states, 2^n_props)

    @property
    def n_states(self) -> int:
        return len(self.states)

    def trap(self) -> np.ndarray:
        """States from which no accepting state can be reached (rejecting sinks)."""
        alive = self.accepting.copy()
        while True:
            nxt = alive | alive[self.delta].any(axis=1)
            if (nxt == alive).all():
                return ~alive
            alive = nxt

    def to_dict(self) -> dict[str, Any]:
        """The DFA as the spec's ``"dfa"`` field would give it (one guard per letter, as a conjunction)."""
        def guard(letter: int) -> str:
            return " & ".join(p if letter >> j & 1 else f"!{p}" for j, p in enumerate(self.props)) or "true"
        return {"states": list(self.states), "initial": self.states[self.initial],
                "accepting": [s for s, a in zip(self.states, self.accepting, strict=True) if a],
                "transitions": [{"from": self.states[q], "to": self.states[int(self.delta[q, letter])],
                                 "guard": guard(letter)}
                                for q in range(self.n_states) for letter in range(self.delta.shape[1])]}



@dataclass(frozen=True, eq=False)
class TaskAutomaton:
    """What a temporal product knows of its task (``CompiledMDP.automaton``).

    Attributes
    ----------
    dfa
        The minimal DFA; the product's ``task`` variable (``variable``) ranges over its states.
    labels
        Per proposition ``dfa.props[j]``, the base variables it reads and its truth table over them.
    accepting
        Boolean over the product's flat states: the task is satisfied there (all of them terminal).
    variable
        Index of the ``task`` variable (the last one).
    """

    dfa: DFA
    labels: Labels
    accepting: np.ndarray
    variable: int

    def letter(self, values: dict[int, int]) -> int | None:
        """The letter ``L(x)`` of a state given by some of its variables' value indices, or None when a
        proposition reads a variable not among them."""
        letter = 0
        for j, (vars_, mask) in enumerate(self.labels):
            if any(i not in values for i in vars_):
                return None
            if bool(mask[tuple(values[i] for i in vars_)]):
                letter |= 1 << j
        return letter

    def read_vars(self) -> tuple[int, ...]:
        """The variables the propositions read (model order)."""
        return tuple(sorted({i for vars_, _ in self.labels for i in vars_}))


__all__ = ["DFA", "Labels", "TaskAutomaton"]
