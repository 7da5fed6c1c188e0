"""Built-in models, as full JSON specs (the service serves these) and as compiled models."""

from __future__ import annotations

from typing import Any

from ..common.errors import InvalidModelError
from .compiled import CompiledMDP
from .gridworld import PRESET_QUERIES, PRESETS, build_capture


def preset_names() -> list[str]:
    return sorted(PRESETS)


def preset_spec(name: str) -> dict[str, Any]:
    """The full spec (``{"kind": "capture", ...}``) of a built-in model."""
    if name not in PRESETS:
        raise InvalidModelError("/preset", f"unknown preset {name!r}; known: {preset_names()}")
    spec = PRESETS[name].to_dict()
    return {k: ([list(c) for c in v] if isinstance(v, tuple) and v and isinstance(v[0], tuple) else
                list(v) if isinstance(v, tuple) else v) for k, v in spec.items()}


def preset_query(name: str) -> dict[str, Any]:
    """The query the paper ran on a preset (``T`` values and weights)."""
    return dict(PRESET_QUERIES.get(name, {"T": [1, 2, 3, 4], "weights": [0.7, 0.3]}))


def preset_model(name: str) -> CompiledMDP:
    if name not in PRESETS:
        raise InvalidModelError("/preset", f"unknown preset {name!r}; known: {preset_names()}")
    return build_capture(PRESETS[name])
