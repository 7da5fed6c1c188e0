"""The small protocol every backend implements, and the raw answer type they share."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import CancelledError
from ..options import OptionModel
from ..results import Status
from ..transitions import TransitionOperator

Progress = Callable[[float, str], "bool | None"]


@dataclass(frozen=True, eq=False)
class BackendSolution:
    """Raw backend answer: value per state, deterministic choice per state, certified sup-norm bound."""

    status: Status
    V: np.ndarray
    choice: np.ndarray
    bound: float
    iterations: int
    solve_time: float
    info: dict[str, float] = field(default_factory=dict)


class Backend(Protocol):
    name: str
    supports_constraints: bool

    def solve_flat(self, trans: TransitionOperator, R: np.ndarray, gamma: float, tol: float = 1e-9,
                   progress: Progress | None = None, terminal: np.ndarray | None = None) -> BackendSolution:
        """Optimal deterministic policy of a flat MDP with rewards ``R`` (actions x states)."""
        ...

    def solve_options(self, om: OptionModel, weights: Sequence[float], tol: float = 1e-9,
                      V0: np.ndarray | None = None, progress: Progress | None = None) -> BackendSolution:
        """Optimal deterministic policy of ``M_T`` for a weighted reward."""
        ...


def check_progress(progress: Progress | None, frac: float, msg: str) -> None:
    """Report progress; a callback returning ``False`` cancels the solve."""
    if progress is not None and progress(frac, msg) is False:
        raise CancelledError("cancelled by the caller")
