"""The paper's weight sweep on ``M_T`` (SPEC §5): one weighted solve per task weight ``w_G``, points, not a
front."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..attention.options import OptionModel
from ..backends import get_backend
from ..backends.base import Progress, check_progress
from ..common.checks import check_task_weights
from ..common.results import Status, jsonable
from .policy import OptionPolicy
from .weighted import option_backend, solve_weighted


# ============================================================================================ weight grid
@dataclass(frozen=True, eq=False)
class WeightGridPoint:
    """One weighted solve of the paper's sweep."""

    w_G: float
    w_I: float
    status: Status
    objectives: dict[str, float]  # G, I, K, weighted
    option_at_x0: dict[str, Any]
    policy: OptionPolicy

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"w_G": self.w_G, "w_I": self.w_I, "status": self.status.value,
                         "objectives": self.objectives, "option_at_x0": self.option_at_x0})


@dataclass(frozen=True, eq=False)
class WeightGridResult:
    """The paper's weight sweep at one ``T``: points, not a front (SPEC §5)."""

    T: int
    points: tuple[WeightGridPoint, ...]
    solve_time: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"T": self.T, "points": [p.to_dict() for p in self.points], "solve_time": self.solve_time})


def weight_grid(om: OptionModel, w_G: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
                progress: Progress | None = None, backend: str = "dp", tol: float = 1e-9) -> WeightGridResult:
    """The paper's sweep: one weighted solve ``(w_G, 1 - w_G)`` per value, each summarised.

    Parameters
    ----------
    om
        The option model ``M_T``.
    w_G
        Task weights in ``[0, 1]``; ``w_I = 1 - w_G``.
    progress
        ``progress(fraction, message)``.
    backend, tol
        Passed to ``solve_weighted``; each solve starts from the previous point's values when the backend takes
        a starting value (any start converges, and the bound is certified after the solve).
    """
    t0 = time.perf_counter()
    vals = check_task_weights(w_G)
    warm = get_backend(option_backend(om, backend)).capabilities.warm_start
    pts = []
    V0: np.ndarray | None = None
    for i, w in enumerate(vals):
        check_progress(progress, i / max(1, len(vals)), f"w_G = {w:g}")
        r = solve_weighted(om, (w, 1.0 - w), backend=backend, tol=tol, V0=V0)
        if warm and r.status.ok:
            V0 = r.weighted_values
        pts.append(WeightGridPoint(w, 1.0 - w, r.status, dict(r.objectives), r.option_at_x0, r.policy))
    return WeightGridResult(om.T, tuple(pts), time.perf_counter() - t0)



__all__ = ["WeightGridPoint", "WeightGridResult", "weight_grid"]
