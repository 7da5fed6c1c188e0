"""Planning queries: weighted, constrained, Pareto, sustaining bound, simulation (at once or as jobs)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Query

from ..deps import CallerDep, Planning, known_query
from ..problems import StrictRoute, problem_responses
from ..schemas import (
    TYPED_JOBS,
    ConstrainedRequest,
    ConstrainedResponse,
    ParetoRequest,
    ParetoResponse,
    RunMode,
    SimulateRequest,
    SimulateResponse,
    SolveRequest,
    SolveResponse,
    SustainingBoundRequest,
    SustainingBoundResponse,
)

router = APIRouter(route_class=StrictRoute, prefix="/v1", tags=["planning"],
                   dependencies=[Depends(known_query("mode"))])

ModeQuery = Query("sync", description="'async' always answers 202 with a job; 'sync' does too when the "
                                       "estimated work exceeds the server's threshold.")
def _responses(kind: str) -> dict[int | str, dict[str, Any]]:
    """A planning route's other answers: 202 with a job of its own kind (the view of ``JobStatus`` whose result is
    the route's 200 model, so a generated client reads it typed), and its problems."""
    return {202: {"model": TYPED_JOBS[kind], "description": "Accepted as a job; poll the Location",
                  "headers": {"Location": {"description": "/v1/jobs/{id}", "schema": {"type": "string"}}}},
            **problem_responses(400, 401, 409, 413, 422, 429, 500, 503, 504)}


@router.post("/solve", response_model=SolveResponse, status_code=200, responses=_responses("solve"),
             response_model_exclude_unset=True)
async def solve(body: SolveRequest, planning: Planning, caller: CallerDep,
        mode: RunMode = ModeQuery) -> Any:
    """Weighted attention-shift solve: objectives, policy, backend, accuracy bound and timings."""
    return await planning.query("solve", body, mode, SolveResponse, caller)


@router.post("/constrained", response_model=ConstrainedResponse, status_code=200,
             responses=_responses("constrained"),
             response_model_exclude_unset=True)
async def constrained(body: ConstrainedRequest, planning: Planning, caller: CallerDep,
        mode: RunMode = ModeQuery) -> Any:
    """Maximise one objective subject to bounds (e.g. a sensing budget K <= b)."""
    return await planning.query("constrained", body, mode, ConstrainedResponse, caller)


@router.post("/pareto", response_model=ParetoResponse, status_code=200, responses=_responses("pareto"),
             response_model_exclude_unset=True)
async def pareto(body: ParetoRequest, planning: Planning, caller: CallerDep,
        mode: RunMode = ModeQuery) -> Any:
    """Every vertex of the Pareto boundary, each with its policy and weight interval."""
    return await planning.query("pareto", body, mode, ParetoResponse, caller)


@router.post("/sustaining-bound", response_model=SustainingBoundResponse, status_code=200,
             responses=_responses("sustaining_bound"),
             response_model_exclude_unset=True)
async def sustaining_bound(body: SustainingBoundRequest, planning: Planning, caller: CallerDep,
        mode: RunMode = ModeQuery) -> Any:
    """Increase T until the value stops improving (or T_max): the T found and the value curve."""
    return await planning.query("sustaining_bound", body, mode, SustainingBoundResponse, caller)


@router.post("/simulate", response_model=SimulateResponse, status_code=200, responses=_responses("simulate"),
             response_model_exclude_unset=True)
async def simulate(body: SimulateRequest, planning: Planning, caller: CallerDep,
        mode: RunMode = ModeQuery) -> Any:
    """Monte-Carlo estimates of the weighted policy's objectives, with 95% confidence intervals."""
    return await planning.query("simulate", body, mode, SimulateResponse, caller)
