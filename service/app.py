"""The FastAPI application: routers, error handlers, middleware (body limit, metrics) and the life cycle."""

from __future__ import annotations

import ipaddress
import json
import os
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from . import metrics, problems
from .deps import require_token
from .planning import PlanningService
from .routes import batch, controllers, health, jobs, models, planning, presets, ui
from .settings import Settings, get_settings

VERSION = "1.0.0"


def operation_id(route: APIRoute) -> str:
    """Stable operation ids: the route function's name (unique across the app)."""
    return route.name


class BodyLimit:
    """413 for a request body larger than the limit (Content-Length or, when streamed, the bytes read)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "DELETE", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._reject(scope, send)
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._reject(scope, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, scope: Scope, send: Send) -> None:
        body = json.dumps({"type": problems.TYPE_BASE + "too-large", "title": "Content too large", "status": 413,
                           "detail": f"the request body exceeds {self.max_bytes} bytes",
                           "instance": scope.get("path", "")}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", problems.PROBLEM_JSON.encode()),
                                (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


class Metrics:
    """Count requests and time them, labelled by route template (not by raw path)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = [500]

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            metrics.REQUESTS.labels(method=scope["method"], route=path, status=str(status[0])).inc()
            metrics.LATENCY.labels(method=scope["method"], route=path).observe(time.perf_counter() - t0)


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def bind_host(settings: Settings, argv: list[str] | None = None) -> str:
    """The address this server listens on: uvicorn's ``--host`` when started by the uvicorn command line (as the
    container is), else ``ATTNPLAN_HOST`` (``attnplan serve`` / ``scripts/run``)."""
    argv = sys.argv if argv is None else argv
    if argv and "uvicorn" in os.path.basename(os.path.dirname(argv[0])) + os.path.basename(argv[0]):
        host = os.environ.get("UVICORN_HOST", "127.0.0.1")
        for i, a in enumerate(argv):
            if a == "--host" and i + 1 < len(argv):
                host = argv[i + 1]
            elif a.startswith("--host="):
                host = a.split("=", 1)[1]
        return host
    return settings.host


def check_protected(settings: Settings, host: str) -> None:
    """Protected by default (like Redis's protected mode): no anonymous server on a non-loopback address."""
    if not is_loopback(host) and not settings.tokens() and not settings.allow_anonymous:
        raise RuntimeError(f"refusing to serve on {host} without a token: set ATTNPLAN_API_TOKEN (or "
                           "ATTNPLAN_API_TOKENS), or ATTNPLAN_ALLOW_ANONYMOUS=true to serve anonymously")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; the planning service (solver processes, store) starts with the app's lifespan."""
    settings = settings or get_settings()
    protected_docs = bool(settings.tokens()) and not settings.public_docs

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        check_protected(settings, bind_host(settings))
        service = PlanningService(settings)
        app.state.planning = service
        await service.start()
        try:
            yield
        finally:
            await service.stop()

    app = FastAPI(
        title="attnplan planning service",
        version=VERSION,
        summary="Attention-based probabilistic planning with active perception: what to sense, and for how long.",
        description="Weighted, constrained and Pareto queries on attention-shift MDPs (see SPEC.md). Errors are "
                    "application/problem+json (RFC 9457) with the JSON pointer of each offending field.",
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
        separate_input_output_schemas=False,
        docs_url=None,  # /docs and /redoc come from packaged assets, no CDN (service/routes/ui.py)
        redoc_url=None,
        openapi_url=None if protected_docs else "/openapi.json",
    )
    app.state.settings = settings
    problems.install(app)
    protected: list[Any] = [Depends(require_token)]
    if protected_docs:  # the documents follow the token (ATTNPLAN_PUBLIC_DOCS=true opens them)
        from fastapi.responses import JSONResponse

        @app.get("/openapi.json", include_in_schema=False, dependencies=protected)
        async def openapi_document() -> JSONResponse:
            return JSONResponse(app.openapi())
    ui.install(app, docs_dependencies=protected if protected_docs else [])

    app.include_router(health.router)
    for r in (presets.router, models.router, planning.router, batch.router, jobs.router, controllers.router):
        app.include_router(r, dependencies=protected)
    if settings.test_hooks:
        from .routes import testing

        app.include_router(testing.router, dependencies=protected)
    routers = [health.router, presets.router, models.router, planning.router, batch.router, jobs.router,
               controllers.router]
    app.state.route_methods = [(r.path_regex, r.methods) for router in routers for r in router.routes
                               if isinstance(r, APIRoute)]
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(Metrics)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """The generated schema, with every error response as application/problem+json only."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    schema = get_openapi(title=app.title, version=app.version, summary=app.summary, description=app.description,
                         routes=app.routes, separate_input_output_schemas=False)
    problem = {problems.PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for path in schema.get("paths", {}).values():
        for op in path.values():
            for code, resp in op.get("responses", {}).items():
                if str(code).startswith(("4", "5")):
                    resp["content"] = dict(problem)
                    if code == "422":
                        resp["description"] = "Invalid request or model (JSON pointers in errors)"
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        comps.pop(name, None)
    if "Problem" not in comps:
        comps["Problem"] = problems.Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    app.openapi_schema = schema
    return schema
