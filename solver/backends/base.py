"""The small protocol every backend implements, its declared capabilities, and the raw answer type they share."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..attention.options import OptionModel
from ..common.errors import CancelledError
from ..common.results import Status
from ..model.transitions import TransitionOperator

Progress = Callable[[float, str], "bool | None"]


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do (cvxpy's ``defines.py``): read by the one backend-choice rule and by the checks that
    reject options a backend cannot honour.

    Attributes
    ----------
    constraints
        Carries objective-bound rows (budget-constrained queries over randomized policies).
    warm_start
        Accepts a starting value ``V0``.
    joint_matrices
        Needs the joint transition matrices (and, for ``M_T``, the powers ``P_k^t``).
    auto_max_variables
        ``backend="auto"`` picks this backend while decision states x choices is at most this (``None``: any size).
    certificate
        What its answer's bound is derived from.
    """

    constraints: bool
    warm_start: bool
    joint_matrices: bool
    auto_max_variables: int | None
    certificate: str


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
    capabilities: Capabilities

    def solve_flat(self, trans: TransitionOperator, R: np.ndarray, gamma: float, tol: float,
                   terminal: np.ndarray | None = None, progress: Progress | None = None) -> BackendSolution:
        """Optimal deterministic policy of a flat MDP with rewards ``R`` (actions x states)."""
        ...

    def solve_options(self, om: OptionModel, weights: Sequence[float], tol: float, V0: np.ndarray | None = None,
                      progress: Progress | None = None) -> BackendSolution:
        """Optimal deterministic policy of ``M_T`` for a weighted reward."""
        ...

    def solve_options_many(self, om: OptionModel, weights: Sequence[Sequence[float]], tol: float,
                           V0: Sequence[np.ndarray | None] | None = None, progress: Progress | None = None
                           ) -> list[BackendSolution]:
        """``solve_options`` for each weight vector (answer ``i`` for ``weights[i]``)."""
        ...


def check_progress(progress: Progress | None, frac: float, msg: str) -> None:
    """Report progress; a callback returning ``False`` cancels the solve."""
    if progress is not None and progress(frac, msg) is False:
        raise CancelledError("cancelled by the caller")
