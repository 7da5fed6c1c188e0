"""The built-in models, as full specs."""

from __future__ import annotations

from fastapi import APIRouter, Path

from ..problems import ProblemError, StrictRoute, problem_responses
from ..schemas import Preset, PresetList
from ..worker import spec_identity

router = APIRouter(route_class=StrictRoute, prefix="/v1/presets", tags=["models"])


def _preset(name: str) -> Preset:
    from solver import preset_names, preset_spec

    if name not in preset_names():
        raise ProblemError(404, "not-found", "Not found", f"no preset {name!r}; known: {preset_names()}")
    spec = preset_spec(name)
    query = _query(name)
    return Preset(name=name, id=spec_identity(spec), spec=spec, query=query)


def _query(name: str) -> dict[str, object]:
    from solver import preset_query

    return dict(preset_query(name))


@router.get("", response_model=PresetList, status_code=200, responses=problem_responses(401))
async def list_presets() -> PresetList:
    """The built-in models (paper-4x4 at least), each as its full spec."""
    from solver import preset_names

    return PresetList(presets=[_preset(n) for n in preset_names()])


@router.get("/{name}", response_model=Preset, status_code=200, responses=problem_responses(401, 404))
async def get_preset(name: str = Path(max_length=64, examples=["paper-4x4"])) -> Preset:
    """One built-in model as its full spec."""
    return _preset(name)
