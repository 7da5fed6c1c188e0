"""Temporal-task queries (SPEC §9): the undiscounted M_0, weighted, Pareto, budget, sustaining-bound and simulation
queries of a model of kind 'temporal' (at once or as jobs, exactly as the discounted planning routes)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from ..deps import CallerDep, Planning, known_query
from ..problems import StrictRoute
from ..schemas import (
    RunMode,
    TaskBudgetRequest,
    TaskBudgetResponse,
    TaskM0Request,
    TaskM0Response,
    TaskParetoRequest,
    TaskParetoResponse,
    TaskSimulateRequest,
    TaskSimulateResponse,
    TaskSustainRequest,
    TaskSustainResponse,
    TaskWeightedRequest,
    TaskWeightedResponse,
)
from .planning import ModeQuery, _responses

router = APIRouter(route_class=StrictRoute, prefix="/v1", tags=["planning"],
                   dependencies=[Depends(known_query("mode"))])


@router.post("/task-m0", response_model=TaskM0Response, status_code=200, responses=_responses("task_m0"),
             response_model_exclude_unset=True)
async def task_m0(body: TaskM0Request, planning: Planning, caller: CallerDep, mode: RunMode = ModeQuery) -> Any:
    """Full observation: the largest P(satisfy), or the smallest expected steps until the task ends."""
    return await planning.query("task_m0", body, mode, TaskM0Response, caller)


@router.post("/task-weighted", response_model=TaskWeightedResponse, status_code=200,
             responses=_responses("task_weighted"), response_model_exclude_unset=True)
async def task_weighted(body: TaskWeightedRequest, planning: Planning, caller: CallerDep,
                        mode: RunMode = ModeQuery) -> Any:
    """The largest w_P P(satisfy) - w_K K over M_T (gamma = 1): certified bracket, objectives and policy."""
    return await planning.query("task_weighted", body, mode, TaskWeightedResponse, caller)


@router.post("/task-pareto", response_model=TaskParetoResponse, status_code=200,
             responses=_responses("task_pareto"), response_model_exclude_unset=True)
async def task_pareto(body: TaskParetoRequest, planning: Planning, caller: CallerDep,
                      mode: RunMode = ModeQuery) -> Any:
    """Every vertex of the (P(satisfy), K) front, each with its policy, and the certified error."""
    return await planning.query("task_pareto", body, mode, TaskParetoResponse, caller)


@router.post("/task-budget", response_model=TaskBudgetResponse, status_code=200,
             responses=_responses("task_budget"), response_model_exclude_unset=True)
async def task_budget(body: TaskBudgetRequest, planning: Planning, caller: CallerDep,
                      mode: RunMode = ModeQuery) -> Any:
    """The largest P(satisfy) if the information cost paid may be at most the budget, and its mixture."""
    return await planning.query("task_budget", body, mode, TaskBudgetResponse, caller)


@router.post("/task-sustain", response_model=TaskSustainResponse, status_code=200,
             responses=_responses("task_sustain"), response_model_exclude_unset=True)
async def task_sustain(body: TaskSustainRequest, planning: Planning, caller: CallerDep,
                       mode: RunMode = ModeQuery) -> Any:
    """Increase T until the weighted optimum stops growing by the increment (or T_max): the T and the curve."""
    return await planning.query("task_sustain", body, mode, TaskSustainResponse, caller)


@router.post("/task-simulate", response_model=TaskSimulateResponse, status_code=200,
             responses=_responses("task_simulate"), response_model_exclude_unset=True)
async def task_simulate(body: TaskSimulateRequest, planning: Planning, caller: CallerDep,
                        mode: RunMode = ModeQuery) -> Any:
    """Monte-Carlo episodes of the weighted policy until the task ends: P, K and steps with 95% intervals, and a
    trace with the DFA state."""
    return await planning.query("task_simulate", body, mode, TaskSimulateResponse, caller)
