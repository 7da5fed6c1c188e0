"""The FastAPI application: routers, error handlers, middleware (body limit, metrics) and the life cycle."""

from __future__ import annotations

import ipaddress
import json
import logging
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
from .routes import batch, controllers, health, jobs, models, planning, presets, temporal, ui
from .settings import Settings, get_settings

VERSION = "1.0.0"
log = logging.getLogger("attnplan.service")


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
    """A loopback address (IPv4, IPv6, an IPv4-mapped IPv6 one as a dual-stack socket reports it, or
    ``localhost``)."""
    if host == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


HOW_TO_PROTECT = ("set ATTNPLAN_API_TOKEN (or ATTNPLAN_API_TOKENS), or ATTNPLAN_ALLOW_ANONYMOUS=true to serve "
                  "anonymously")


def anonymous_refusal(settings: Settings, server: Any) -> str | None:
    """Protected mode (like Redis's), decided per connection from the address the server reports for the socket
    it accepted the connection on (ASGI ``scope["server"]``: uvicorn, gunicorn's uvicorn workers and hypercorn
    alike, whatever their command line or environment said): why this connection must not be served
    anonymously, or None.  With a token configured, or ``ATTNPLAN_ALLOW_ANONYMOUS``, nothing is refused here (the
    token is checked per route); otherwise an IP address must be loopback, and a socket without one (a unix
    socket: ``[path, None]`` or no ``server`` at all, which a reverse proxy may feed from anywhere) is refused.  A
    host *name* is not a socket's address (servers report the IP they accepted on): it is what an in-process
    client says (Starlette's TestClient: ``testserver``), no network involved, and is served."""
    if settings.tokens() or settings.allow_anonymous:
        return None
    pair = isinstance(server, list | tuple) and len(server) == 2
    host = server[0] if pair and isinstance(server[0], str) else None
    port = server[1] if pair and isinstance(server[1], int) else None
    if host is not None and port is not None:
        try:
            ipaddress.ip_address(host.strip("[]"))
        except ValueError:
            return None  # a name, not a socket's address: an in-process client
        if is_loopback(host):
            return None
        where = f"{host}:{port}"
    else:
        where = f"a socket without an IP address ({host or 'none reported'}: a unix socket?)"
    return f"refusing to serve anonymously on {where}: {HOW_TO_PROTECT}"


def check_protected(settings: Settings, host: str) -> None:
    """The same rule for an address about to be bound (``attnplan serve`` fails before it starts): loopback, or a
    token, or ``ATTNPLAN_ALLOW_ANONYMOUS``."""
    if not (settings.tokens() or settings.allow_anonymous or is_loopback(host)):
        raise RuntimeError(f"refusing to serve anonymously on {host}: {HOW_TO_PROTECT}")


class ProtectedMode:
    """Refuse (503, problem+json, logged once per address) every request on a connection that
    ``anonymous_refusal`` refuses; the outermost layer, so nothing else of the app runs for it."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app, self.settings = app, settings
        self._decided: dict[Any, str | None] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        server = scope.get("server")
        key = tuple(server) if isinstance(server, list | tuple) else server
        if key not in self._decided:
            self._decided[key] = anonymous_refusal(self.settings, server)
            if self._decided[key] is not None:
                log.error("%s", self._decided[key])
            else:
                log.info("serving on %s", key)
        reason = self._decided[key]
        if reason is None:
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        body = json.dumps({"type": problems.TYPE_BASE + "protected-mode", "title": "Refusing to serve anonymously",
                           "status": 503, "detail": reason, "instance": scope.get("path", "")}).encode()
        await send({"type": "http.response.start", "status": 503,
                    "headers": [(b"content-type", problems.PROBLEM_JSON.encode()),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; the planning service (solver processes, store) starts with the app's lifespan."""
    settings = settings or get_settings()
    protected_docs = bool(settings.tokens()) and not settings.public_docs

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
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
        dependencies=[Depends(problems.no_repeated_query)],  # strict parsing: a repeated query parameter is a 422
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
    for r in (presets.router, models.router, planning.router, batch.router, jobs.router, controllers.router,
              temporal.router):
        app.include_router(r, dependencies=protected)
    if settings.test_hooks:
        from .routes import testing

        app.include_router(testing.router, dependencies=protected)
    routers = [health.router, presets.router, models.router, planning.router, batch.router, jobs.router,
               controllers.router, temporal.router]
    app.state.route_methods = [(r.path_regex, r.methods) for router in routers for r in router.routes
                               if isinstance(r, APIRoute)]
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(Metrics)
    app.add_middleware(ProtectedMode, settings=settings)  # added last: the outermost layer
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
