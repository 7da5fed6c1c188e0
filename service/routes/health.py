"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from .. import metrics
from ..deps import Planning, require_token
from ..problems import ProblemError, StrictRoute, problem_responses
from ..schemas import Health, Readiness

router = APIRouter(route_class=StrictRoute, tags=["health"])


@router.get("/healthz", response_model=Health, status_code=200, responses={})
async def healthz() -> Health:
    """The server process is alive."""
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, status_code=200, responses=problem_responses(503))
async def readyz(planning: Planning) -> Readiness:
    """The server can solve: a tiny model was solved end to end at start-up and a solver process is up."""
    ready = sum(s.ready for s in planning.pool.slots)
    if not planning.ready or ready == 0:
        raise ProblemError(503, "not-ready", "Not ready", "solver processes are starting")
    return Readiness(status="ready", solver_processes=len(planning.pool.slots), ready_processes=ready,
                     solver_threads=[s.threads for s in planning.pool.slots if s.ready and s.threads is not None])


@router.get("/metrics", status_code=200, dependencies=[Depends(require_token)],
            response_class=Response, responses={
                200: {"description": "Prometheus text exposition", "content": {"text/plain": {}}},
                **problem_responses(401)})
async def metrics_endpoint(planning: Planning) -> Response:
    """Prometheus metrics: requests, latencies, solves by kind and backend, queue depth, cache hits."""
    metrics.QUEUE_DEPTH.set(planning.pool.depth())
    body, ctype = metrics.render()
    return Response(body, media_type=ctype)
