"""Dependencies shared by the routes: the planning service, bearer-token auth (naming the tenant) and the caller.

Each is ``async`` although none awaits anything: FastAPI runs a plain ``def`` dependency in its thread pool, a
thread hand-off per dependency and request (a third of the server's time in a route under load, py-spy); these do
no blocking I/O (a few dict lookups and constant-time compares), so they run on the event loop."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Header, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from . import metrics
from .planning import Caller, PlanningService
from .problems import FieldError, ProblemError

bearer = HTTPBearer(auto_error=False, description="Needed when the server sets ATTNPLAN_API_TOKEN(S); the token "
                                                  "names the tenant.")


async def get_planning(request: Request) -> PlanningService:
    """The process's planning service."""
    return request.app.state.planning


def tenant_of(request: Request, credentials: HTTPAuthorizationCredentials | None) -> str:
    """The tenant whose token the request carries ('' when no token is configured); 401 otherwise.  Every
    configured token is compared in constant time."""
    tokens = request.app.state.settings.tokens()
    if not tokens:
        return ""
    given = credentials.credentials.encode() if credentials is not None else b""
    found = ""
    for tenant, token in tokens.items():
        if hmac.compare_digest(given, token.encode()):
            found = tenant
    if not found:
        raise ProblemError(401, "unauthorized", "Unauthorized", "a valid 'Authorization: Bearer <token>' is needed",
                           headers={"WWW-Authenticate": 'Bearer realm="attnplan"'})
    return found


async def require_token(request: Request,
                        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
    """401 unless the request carries a configured bearer token; remembers the tenant for the route."""
    request.state.tenant = tenant_of(request, credentials)
    if request.state.tenant:
        metrics.TENANT_REQUESTS.labels(tenant=request.state.tenant).inc()


async def get_caller(request: Request, idempotency_key: Annotated[str | None, Header(
        alias="Idempotency-Key", min_length=1, max_length=128, pattern=r"^[\x21-\x7e]+$",
        description="Submit at most once: the same key and body return the same job or answer; the same key "
                    "with another body is a 422.")] = None) -> Caller:
    """The tenant (set by ``require_token``) and the request's idempotency key."""
    return Caller(tenant=getattr(request.state, "tenant", ""), idempotency_key=idempotency_key)


def known_query(*names: str) -> Callable[[Request], Awaitable[None]]:
    """A dependency: 422 naming ``query:<name>`` for a query parameter the route does not take (never ignored)."""

    async def check(request: Request) -> None:
        unknown = sorted(set(request.query_params) - set(names))
        if unknown:
            raise ProblemError(422, "validation-error", "Request validation failed",
                               f"unknown query parameter(s) {unknown}; known: {list(names)}",
                               [FieldError(pointer=f"query:{n}", detail="unknown query parameter") for n in unknown])

    return check


async def get_tenant(request: Request) -> str:
    return str(getattr(request.state, "tenant", ""))


Planning = Annotated[PlanningService, Depends(get_planning)]
CallerDep = Annotated[Caller, Depends(get_caller)]
Tenant = Annotated[str, Depends(get_tenant)]
