"""Batches: many (model, query) items as one job, per-item statuses and results, progress as items finish."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter
from pydantic import Field

from ..deps import CallerDep, Planning
from ..planning import SOURCE_FIELDS, Claim
from ..problems import FieldError, ProblemError, StrictRoute, problem_responses
from ..schemas import (
    ConstrainedRequest,
    JobStatus,
    ParetoRequest,
    SimulateRequest,
    SolveRequest,
    SustainingBoundRequest,
    _Body,
)
from ..tasks import BatchParams, Task

router = APIRouter(route_class=StrictRoute, prefix="/v1", tags=["batch"])

MAX_ITEMS = 1000
ItemId = Annotated[str, Field(min_length=1, max_length=128)]


class SolveItem(SolveRequest):
    query: Literal["solve"]
    id: ItemId | None = None


class ConstrainedItem(ConstrainedRequest):
    query: Literal["constrained"]
    id: ItemId | None = None


class ParetoItem(ParetoRequest):
    query: Literal["pareto"]
    id: ItemId | None = None


class SustainingBoundItem(SustainingBoundRequest):
    query: Literal["sustaining_bound"]
    id: ItemId | None = None


class SimulateItem(SimulateRequest):
    query: Literal["simulate"]
    id: ItemId | None = None


BatchItem = Annotated[SolveItem | ConstrainedItem | ParetoItem | SustainingBoundItem | SimulateItem,
                      Field(discriminator="query")]


class BatchRequest(_Body):
    """Items, each the body of a planning route plus ``query`` naming the route (and an optional ``id``)."""

    items: list[BatchItem] = Field(min_length=1, max_length=MAX_ITEMS, examples=[[
        {"query": "solve", "preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3], "id": "w07"},
        {"query": "constrained", "preset": "paper-4x4", "T": 4, "maximize": "G",
         "bounds": [{"objective": "K", "op": "<=", "value": 68}]}]])


def _item_task(planning: Any, i: int, item: Any, tenant: str) -> dict[str, Any]:
    """The solver side of one item (its full spec and parameters), or a 422 pointing into ``/items/i``."""
    from solver import preset_spec

    try:
        source = planning.source_of(item, tenant)
        params = item.model_dump(exclude=SOURCE_FIELDS | {"query", "id"})
        planning._check_limits(params)
    except ProblemError as p:
        p.errors = [FieldError(pointer=f"/items/{i}{e.pointer}", detail=e.detail) for e in p.errors or []]
        raise
    spec = preset_spec(source["preset"]) if "preset" in source else source["spec"]
    return {"query": item.query, "spec": spec, "params": params, "id": item.id}


@router.post("/batch", response_model=JobStatus, status_code=202,
             responses=problem_responses(400, 401, 409, 413, 422, 429, 503))
async def batch(body: BatchRequest, planning: Planning, caller: CallerDep) -> Any:
    """Run many (model, query) items as one job (202 + Location): the job's progress is the fraction of items
    done; its result holds one outcome per item in order (``status`` succeeded | failed | cancelled, ``result``
    as the item's route answers, or ``error`` with its pointer), ``counts`` and ``executor``.  Items of one model
    share a warm planner; with ``ATTNPLAN_EXECUTOR=ray`` they run on the Ray cluster.  DELETE on the job cancels
    the items not yet done."""
    planning.admit(caller)

    async def run(claim: Claim | None) -> Any:
        planning._check_concurrency(caller.tenant)
        items = [_item_task(planning, i, item, caller.tenant) for i, item in enumerate(body.items)]
        task = Task("batch", None, BatchParams(items=items))
        return planning.submit_job("batch", task, body.model_dump(mode="json", exclude_unset=True), caller.tenant,
                                   claim)

    return await planning.idempotent(caller, "/v1/batch", body.model_dump(mode="json", exclude_unset=True), run,
                                     job=True)
