"""Result types shared by every backend (frozen, typed, JSON-serialisable through ``to_dict``)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class Status(str, enum.Enum):  # noqa: UP042 (str mix-in: JSON-friendly on Python 3.11)
    """Outcome of a solve.  Each backend maps its own statuses here in exactly one table."""

    OPTIMAL = "optimal"
    INACCURATE = "optimal_inaccurate"  # answer returned, but the post-solve check failed
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    MAX_ITERATIONS = "max_iterations"
    TIME_LIMIT = "time_limit"
    SOLVER_ERROR = "solver_error"

    @property
    def ok(self) -> bool:
        return self in (Status.OPTIMAL, Status.INACCURATE)


BOUND_KINDS: tuple[str, ...] = ("bellman-residual", "lp-gap", "lagrangian", "interval", "none")


@dataclass(frozen=True)
class Bound:
    """What accuracy the backend guarantees.

    ``kind`` says what the guarantee is derived from: ``"bellman-residual"`` (``value_error`` bounds ``|V - V*|``
    in the sup norm, from the Bellman residual of the evaluated policy), ``"lp-gap"`` (the LP's duality gap with its
    residuals), ``"lagrangian"`` (the certified gap of column generation), ``"none"`` (nothing was certified: a
    failed solve; ``value_error`` is infinite).  ``residuals`` holds the raw numbers the guarantee came from.
    """

    kind: str  # one of BOUND_KINDS
    value_error: float
    residuals: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in BOUND_KINDS:
            raise ValueError(f"unknown bound kind {self.kind!r}; one of {list(BOUND_KINDS)}")

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "value_error": _f(self.value_error),
                "residuals": {k: _f(v) for k, v in self.residuals.items()}}


def _f(x: float) -> float | None:
    """JSON-safe float (NaN/inf are not JSON)."""
    x = float(x)
    return x if np.isfinite(x) else None


def jsonable(x: Any) -> Any:
    """Convert numpy scalars/arrays and nested containers into plain JSON types."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return _f(float(x))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, enum.Enum):
        return x.value
    if hasattr(x, "to_dict"):
        return x.to_dict()
    return x
