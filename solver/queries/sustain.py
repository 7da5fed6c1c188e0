"""The sustaining bound (SPEC §5): the smallest ``T`` after which sustaining attention longer does not pay.

``Vhat_T`` is element-wise non-decreasing in ``T`` (an ``M_T`` policy is an ``M_{T+1}`` policy), so ``Vhat_T`` is a
valid lower start for value iteration on ``M_{T+1}``: every step here is warm-started from the previous one, and
the same solve is also run cold so the saving is measured rather than claimed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..attention.options import OptionModel
from ..backends.base import Progress, check_progress
from ..backends.kernel import solve_options
from ..common.checks import check_int, check_tol, normalise_weights
from ..common.results import Status, jsonable
from .weighted import solve_weighted


@dataclass(frozen=True)
class SustainStep:
    """One ``T`` of the sweep: values at ``mu0`` and the cost of the warm and of the cold solve."""

    T: int
    status: Status
    objectives: dict[str, float]  # G, I, K, weighted at mu0
    max_increment: float | None  # max_x Vhat_T(x) - Vhat_{T-1}(x) (None at T = 1)
    min_increment: float | None  # min_x of the same (>= -accuracy: Vhat is non-decreasing in T)
    sweeps_warm: int
    sweeps_cold: int
    time_warm: float
    time_cold: float
    option_at_x0: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"T": self.T, "status": self.status.value, "objectives": self.objectives,
                         "max_increment": self.max_increment, "min_increment": self.min_increment,
                         "sweeps_warm": self.sweeps_warm, "sweeps_cold": self.sweeps_cold,
                         "timings": {"warm": self.time_warm, "cold": self.time_cold},
                         "option_at_x0": self.option_at_x0})


@dataclass(frozen=True)
class SustainResult:
    """Answer of a sustaining-bound query.

    ``T`` is the smallest sustaining bound with ``Vhat_{T+1} - Vhat_T <= tol`` at every state (``converged``), or
    ``T_max`` when the sweep stopped there first.  ``steps`` holds every ``T`` solved (one past ``T`` when
    converged, since the test needs ``Vhat_{T+1}``).  Sweep counts are value-iteration sweeps plus policy
    evaluation iterations of the DP backend, warm-started and cold.
    """

    status: Status
    T: int
    converged: bool
    T_max: int
    tol: float
    weights: tuple[float, float]
    steps: tuple[SustainStep, ...]
    sweeps_warm: int
    sweeps_cold: int
    monotone: bool
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def sweeps_saved(self) -> int:
        return self.sweeps_cold - self.sweeps_warm

    def to_dict(self) -> dict[str, Any]:
        return jsonable({"status": self.status.value, "T": self.T, "converged": self.converged,
                         "T_max": self.T_max, "tol": self.tol, "weights": list(self.weights),
                         "values": [s.to_dict() for s in self.steps], "sweeps_warm": self.sweeps_warm,
                         "sweeps_cold": self.sweeps_cold, "sweeps_saved": self.sweeps_saved,
                         "monotone": self.monotone, "solve_time": self.solve_time, "info": self.info})


def sustaining_bound(om: OptionModel, T_max: int = 20, tol: float = 1e-6, weights: Sequence[float] = (0.7, 0.3),
                     progress: Progress | None = None) -> SustainResult:
    """Increase ``T`` from 1, warm-starting from ``Vhat_T``, until ``Vhat_{T+1} - Vhat_T <= tol`` element-wise.

    Parameters
    ----------
    om
        An option model of the sub-policies (any ``T``: each ``M_T`` of the sweep is its truncation or extension).
    T_max
        Largest ``T`` tried.
    tol
        Absolute tolerance on the element-wise increment of the weighted value ``Vhat``.
    weights
        ``(w_G, w_I)`` of the weighted objective (normalised).
    progress
        ``progress(fraction, message)``; returning ``False`` cancels.

    Returns
    -------
    SustainResult
        The ``T`` found, the value curve (``G, I, K, weighted`` at ``mu0`` per ``T``) and the sweeps of the warm
        and of the cold solves.
    """
    T_max = check_int(T_max, "/T_max")
    tol = check_tol(tol, relative=False)
    w = normalise_weights(weights)
    t_start = time.perf_counter()
    solve_tol = max(1e-12, min(1e-9, tol * 1e-4))  # relative DP accuracy well inside the increment test
    steps: list[SustainStep] = []
    prev: np.ndarray | None = None
    found, converged = int(T_max), False
    status = Status.OPTIMAL
    monotone = True
    agree = 0.0
    for T in range(1, int(T_max) + 1):
        check_progress(progress, (T - 1) / T_max, f"T = {T}")
        om = om.with_T(T)
        # The warm-started sweep starts from this sweep's own Vhat_{T-1}; the cold one is the full weighted solve,
        # which also evaluates the reported policy exactly.
        t0 = time.perf_counter()
        warm = solve_options(om, w, tol=solve_tol, V0=prev)
        t_warm = time.perf_counter() - t0
        cold = solve_weighted(om, w, backend="dp", tol=solve_tol)
        if not (warm.status.ok and cold.status.ok):
            status = warm.status if not warm.status.ok else cold.status
            break
        if Status.INACCURATE in (warm.status, cold.status):
            status = Status.INACCURATE
        V = warm.V
        agree = max(agree, float(np.abs(V - cold.weighted_values).max()))
        inc_max = inc_min = None
        if prev is not None:
            diff = V - prev
            inc_max, inc_min = float(diff.max()), float(diff.min())
            accuracy = 2.0 * float(warm.bound) + 1e-12 * max(1.0, float(np.abs(V).max()))
            if inc_min < -max(tol, accuracy):
                monotone = False
        steps.append(SustainStep(T, cold.status, dict(cold.objectives), inc_max, inc_min, int(warm.iterations),
                                 int(cold.iterations), t_warm, float(cold.solve_time), cold.option_at_x0))
        if inc_max is not None and inc_max <= tol:
            found, converged = T - 1, True
            break
        prev = V.copy()
    return SustainResult(status, found, converged, int(T_max), float(tol), w, tuple(steps),
                         sum(s.sweeps_warm for s in steps), sum(s.sweeps_cold for s in steps), monotone,
                         time.perf_counter() - t_start, {"dp_tol": solve_tol, "warm_vs_cold_max_diff": agree})


__all__ = ["SustainResult", "SustainStep", "sustaining_bound"]
