"""attnplan's numerics: factored MDPs, attentional MDPs, the attention-shift semi-MDP, LP and DP backends.

Typical use::

    from solver import Planner, preset_model
    planner = Planner(preset_model("paper-4x4"))
    result = planner.solve(T=4, weights=(0.7, 0.3))
    result.objectives          # {"G": ..., "I": ..., "K": ..., "weighted": ...}
"""

from __future__ import annotations

from typing import Any

from .attention.options import mode_threads, set_threads
from .common.errors import CancelledError, InvalidModelError, InvalidOptionError, PlannerError, SolverError
from .common.results import Bound, Status
from .model.compiled import AttentionMode, CompiledMDP
from .model.gridworld import CaptureSpec, build_capture
from .model.presets import preset_model, preset_names, preset_query, preset_spec
from .planner import Planner
from .queries.weighted import AttentionResult, FlatResult


def load_model(spec: dict[str, Any], limits: Any = None) -> CompiledMDP:
    """Compile a model spec (``kind``: ``capture``, ``explicit`` or ``factored``; see docs/model-format.md)."""
    from .model.spec import compile_spec

    return compile_spec(spec, limits=limits)


__all__ = [
    "AttentionMode", "AttentionResult", "Bound", "CancelledError", "CaptureSpec", "CompiledMDP", "FlatResult",
    "InvalidModelError", "InvalidOptionError", "Planner", "PlannerError", "SolverError", "Status",
    "build_capture", "load_model", "mode_threads", "preset_model", "preset_names", "preset_query", "preset_spec",
    "set_threads",
]
