"""Stored models: POST validates and stores a spec under the hash of its canonical form."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Path
from fastapi.responses import JSONResponse

from ..deps import CallerDep, Planning, Tenant
from ..problems import ProblemError, StrictRoute, problem_responses
from ..schemas import ModelCreateRequest, ModelInfo

router = APIRouter(route_class=StrictRoute, prefix="/v1/models", tags=["models"])


@router.post("", response_model=ModelInfo, status_code=201,
             responses={200: {"model": ModelInfo, "description": "The same model was already stored"},
                        **problem_responses(400, 401, 413, 422, 429, 500, 503, 504)})
async def create_model(body: ModelCreateRequest, planning: Planning, caller: CallerDep) -> Any:
    """Validate a model spec and store it for the caller's tenant; its id is the hash of its canonical form
    (idempotent: 201 the first time this tenant stores it, 200 after; another tenant's copy is not seen)."""

    async def run(claim: Any) -> JSONResponse:
        mid, summary, canonical = await planning.describe(body.model)
        created = planning.store.put_model(caller.tenant, mid, canonical, summary)
        stored = planning.store.get_model(caller.tenant, mid) or {"spec": canonical, "summary": summary}
        info = ModelInfo(id=mid, summary=stored["summary"], spec=stored["spec"], location=f"/v1/models/{mid}")
        return JSONResponse(info.model_dump(mode="json"), status_code=201 if created else 200,
                            headers={"Location": info.location})

    planning.admit(caller)
    return await planning.idempotent(caller, "/v1/models", body.model_dump(mode="json"), run)


@router.get("/{model_id}", response_model=ModelInfo, status_code=200, responses=problem_responses(401, 404))
async def get_model(planning: Planning, tenant: Tenant, model_id: str = Path(max_length=128)) -> ModelInfo:
    """A stored model of the caller's tenant: its spec and summary (another tenant's is a 404)."""
    stored = planning.store.get_model(tenant, model_id)
    if stored is None:
        raise ProblemError(404, "not-found", "Not found", f"no model {model_id!r}")
    return ModelInfo(id=model_id, summary=stored["summary"], spec=stored["spec"], location=f"/v1/models/{model_id}")
