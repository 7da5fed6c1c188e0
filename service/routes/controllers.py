"""The runtime controller: create one (a stored policy), then step it with what the robot observed."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path

from .. import controllers
from ..controllers import (
    ControllerCreateRequest,
    ControllerResetRequest,
    ControllerResponse,
    ControllerStepRequest,
    ControlStepResponse,
    EpisodeResponse,
)
from ..deps import Planning, get_tenant
from ..planning import Caller
from ..problems import StrictRoute, problem_responses

router = APIRouter(route_class=StrictRoute, prefix="/v1/controllers", tags=["controllers"])

ERRORS = problem_responses(400, 401, 404, 409, 413, 422, 429, 500, 503, 504)
Tenant = Annotated[str, Depends(get_tenant)]
ControllerId = Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$", description="Controller id.")


@router.post("", response_model=ControllerResponse, status_code=201, responses=ERRORS)
async def create_controller(body: ControllerCreateRequest, planning: Planning, tenant: Tenant) -> Any:
    """Store a controller of a weighted or budget policy of M_T; answers its id and first option state."""
    planning.admit(Caller(tenant=tenant))  # a create runs a solve: the tenant's rate limit applies
    return await controllers.create(planning, tenant, body)


@router.get("/{controller_id}", response_model=ControllerResponse, status_code=200, responses=ERRORS)
async def get_controller(planning: Planning, tenant: Tenant, controller_id: str = ControllerId) -> Any:
    """A stored controller with its current (stateful) option state."""
    return controllers.get(planning, tenant, controller_id)


@router.post("/{controller_id}/step", response_model=ControlStepResponse, status_code=200, responses=ERRORS)
async def step_controller(body: ControllerStepRequest, planning: Planning, tenant: Tenant,
                          controller_id: str = ControllerId) -> Any:
    """The action for this observation, the variables to sense next and the steps left in the option."""
    return await controllers.step(planning, tenant, controller_id, body)


@router.post("/{controller_id}/episodes", response_model=EpisodeResponse, status_code=200, responses=ERRORS)
async def start_episode(body: ControllerResetRequest, planning: Planning, tenant: Tenant,
                        controller_id: str = ControllerId) -> Any:
    """Start a new episode (a mixture controller draws its deterministic policy here)."""
    return await controllers.reset(planning, tenant, controller_id, body)
