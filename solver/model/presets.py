"""Built-in models, as full JSON specs (the service serves these) and as compiled models."""

from __future__ import annotations

from typing import Any

from ..common.errors import InvalidModelError
from .compiled import CompiledMDP
from .gridworld import PRESET_QUERIES, PRESETS, build_capture
from .spec import compile_spec

# Temporal tasks on the capture presets (SPEC §8): the base preset, the propositions and the formula.
TASK_PRESETS: dict[str, dict[str, Any]] = {
    # capture agent 1, then agent 2, never entering the penalty cell (2,3) before both are caught
    "paper-4x4-task": {
        "base": "paper-4x4",
        "props": {"one": {"any_of": [{"agent1": "captured"}]}, "two": {"any_of": [{"agent2": "captured"}]},
                  "bad": {"any_of": [{"robot": "(2,3)"}]}},
        "formula": "(!bad & !two) U (one & (!bad U two))",
        # the task queries ``attnplan reproduce`` runs (SPEC §9): the front and simulation at T, the sustain curve
        # up to T_max, weights (w_P, w_K)
        "query": {"T": 4, "weights": [0.9, 0.1], "T_max": 8},
    },
}


def preset_names() -> list[str]:
    return sorted([*PRESETS, *TASK_PRESETS])


def preset_spec(name: str) -> dict[str, Any]:
    """The full spec (``{"kind": "capture", ...}``, or ``{"kind": "temporal", ...}`` for a task) of a built-in
    model."""
    if name in TASK_PRESETS:
        t = TASK_PRESETS[name]
        return {"kind": "temporal", "name": name, "model": preset_spec(t["base"]), "props": t["props"],
                "formula": t["formula"], "monitor": "always", "monitor_cost": 0.0}
    if name not in PRESETS:
        raise InvalidModelError("/preset", f"unknown preset {name!r}; known: {preset_names()}")
    spec = PRESETS[name].to_dict()
    return {k: ([list(c) for c in v] if isinstance(v, tuple) and v and isinstance(v[0], tuple) else
                list(v) if isinstance(v, tuple) else v) for k, v in spec.items()}


def preset_query(name: str) -> dict[str, Any]:
    """The query the paper ran on a preset (``T`` values and weights); of a temporal task preset, the task
    queries' ``T``, weights ``(w_P, w_K)`` and the sustain query's ``T_max``."""
    if name in TASK_PRESETS:
        return dict(TASK_PRESETS[name]["query"])
    return dict(PRESET_QUERIES.get(name, {"T": [1, 2, 3, 4], "weights": [0.7, 0.3]}))


def preset_model(name: str) -> CompiledMDP:
    if name in TASK_PRESETS:
        return compile_spec(preset_spec(name))
    if name not in PRESETS:
        raise InvalidModelError("/preset", f"unknown preset {name!r}; known: {preset_names()}")
    return build_capture(PRESETS[name])
