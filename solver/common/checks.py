"""Every argument rule and the one post-solve certification rule, in one place.

Argument checks raise ``InvalidOptionError`` naming the field (a JSON pointer).  ``certify`` is the single rule
that turns "the backend says optimal" plus "this is the error bound the post-solve check proved" into a status
(scipy's ``_check_result``): a result is ``optimal`` only when the *certified* bound is within the tolerance that
was asked for, never a looser one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import InvalidOptionError
from .results import Status


def check_int(value: Any, field: str, lo: int = 1, hi: int | None = None) -> int:
    """An integer (not a bool) in ``lo..hi``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo \
            or (hi is not None and value > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise InvalidOptionError(field, f"must be an integer {rng}, got {value!r}")
    return int(value)


def check_tol(value: Any, field: str = "/tol", relative: bool = True) -> float:
    """A tolerance: relative ones lie in ``(0, 1)``, absolute ones are any finite number ``> 0``."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.floating)) and math.isfinite(value) \
        and value > 0 and (not relative or value < 1)
    if not ok:
        raise InvalidOptionError(field, f"must be a number in (0, 1), got {value!r}" if relative
                                 else f"must be a finite number > 0, got {value!r}")
    return float(value)


def normalise_weights(weights: Sequence[float], field: str = "/weights") -> tuple[float, float]:
    """``(w_G, w_I)`` with ``w >= 0`` scaled to sum to 1 (SPEC §4)."""
    if isinstance(weights, (str, bytes)) or not isinstance(weights, Sequence | np.ndarray):
        raise InvalidOptionError(field, "two numbers (w_G, w_I)")
    if len(weights) != 2:
        raise InvalidOptionError(field, f"two numbers (w_G, w_I), got {len(weights)}")
    w = []
    for i, x in enumerate(weights):
        if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)) \
                or not math.isfinite(float(x)) or x < 0:
            raise InvalidOptionError(f"{field}/{i}", f"must be a finite number >= 0, got {x!r}")
        w.append(float(x))
    if sum(w) <= 0:
        raise InvalidOptionError(field, "weights must not both be 0")
    s = sum(w)
    return (w[0] / s, w[1] / s)


def check_task_weights(w_G: Sequence[float], field: str = "/w_G") -> list[float]:
    """Task weights of a weight sweep: each a finite number in ``[0, 1]`` (``w_I = 1 - w_G``)."""
    vals = []
    for i, w in enumerate(w_G):
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or not 0 <= w <= 1:
            raise InvalidOptionError(f"{field}/{i}", f"must be in [0, 1], got {w!r}")
        vals.append(float(w))
    return vals


def value_scale(V: np.ndarray | float) -> float:
    """The scale relative tolerances refer to: ``max(1, ||V||_inf)``."""
    return max(1.0, float(np.abs(np.asarray(V, dtype=float)).max(initial=0.0)))


def certify(status: Status, bound: float, tol: float, scale: float) -> Status:
    """The status a result may carry: ``optimal`` only if ``bound <= tol * scale`` was proven.

    ``bound`` is what the post-solve check certified (Bellman residual bound, LP gap and residuals, Lagrangian
    gap); a backend's ``optimal`` with a larger bound becomes ``optimal_inaccurate``.
    """
    if status is Status.OPTIMAL and not bound <= tol * scale:
        return Status.INACCURATE
    return status


__all__ = ["certify", "check_int", "check_task_weights", "check_tol", "normalise_weights", "value_scale"]
