"""Size limits checked before a model is built (one place: the compiler and the importers read them)."""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..common.errors import InvalidOptionError

__all__ = ["Limits"]


@dataclass(frozen=True)
class Limits:
    """Size limits checked before a model is built (they are not part of the spec).

    Parameters
    ----------
    max_states
        Largest product of the domain sizes.
    max_transitions
        Largest total number of stored transition probabilities, summed over actions (a factored model that
        keeps its matrix-free operator stores none; building its joint matrices later, e.g. for the LP or an
        export, is held to the same limit).
    max_work_per_sweep
        Largest estimated flops of one Bellman sweep ``P_a V`` over every action (``TransitionOperator``'s
        ``work_per_sweep``: the planned sweep's flops), checked for factored models before anything state-sized is
        allocated.
    max_variables, max_actions, max_objectives, max_modes
        Largest number of variables, actions, objectives and (non-null) attention modes.
    """

    max_states: int = 2_000_000
    max_transitions: int = 50_000_000
    max_work_per_sweep: int = 20_000_000_000
    max_variables: int = 32
    max_actions: int = 64
    max_objectives: int = 8
    max_modes: int = 64

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidOptionError(f"/limits/{f.name}", f"must be an integer >= 1, got {v!r}")
