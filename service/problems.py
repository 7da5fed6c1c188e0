"""Errors as ``application/problem+json`` (RFC 9457), with the JSON pointer of each offending field."""

from __future__ import annotations

import json
import logging
from collections import Counter
from collections.abc import Callable, Coroutine, Sequence
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from solver.common.errors import CancelledError, InvalidModelError, ModelTooLargeError, PlannerError

PROBLEM_JSON = "application/problem+json"
TYPE_BASE = "https://attnplan.dev/problems/"
log = logging.getLogger("attnplan.service")


class FieldError(BaseModel):
    """One offending field of a request."""

    model_config = ConfigDict(extra="forbid")

    pointer: str = Field(description="JSON pointer (RFC 6901) into the request body, or a query/path parameter.")
    detail: str


class Problem(BaseModel):
    """An RFC 9457 problem document."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="URI naming the kind of problem.")
    title: str
    status: int
    detail: str = ""
    instance: str = Field(default="", description="The request path the problem happened on.")
    errors: list[FieldError] | None = None


class ProblemError(Exception):
    """Raised by routes and services; turned into a problem response by the handler below."""

    def __init__(self, status: int, kind: str, title: str, detail: str = "",
                 errors: Sequence[FieldError] | None = None, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail or title)
        self.status, self.kind, self.title, self.detail = status, kind, title, detail
        self.errors = list(errors) if errors else None
        self.headers = headers


def problem_response(request: Request, status: int, kind: str, title: str, detail: str = "",
                     errors: Sequence[FieldError] | None = None,
                     headers: dict[str, str] | None = None) -> JSONResponse:
    body = Problem(type=TYPE_BASE + kind, title=title, status=status, detail=_safe(detail),
                   instance=request.url.path,
                   errors=[FieldError(pointer=_safe(e.pointer), detail=_safe(e.detail)) for e in errors]
                   if errors else None)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, media_type=PROBLEM_JSON,
                        headers=headers)


def pointer_of(loc: Sequence[Any]) -> str:
    """RFC 6901 pointer of a pydantic error location (``("body", "model", "gamma")`` -> ``/model/gamma``); a
    query, path or header parameter is named ``query:<name>`` (``path:``, ``header:``), as documented."""
    parts = list(loc)
    if parts and parts[0] in ("query", "path", "header"):
        return f"{parts[0]}:{parts[1]}" if len(parts) > 1 else str(parts[0])
    if parts and parts[0] == "body":
        parts = parts[1:]
    escaped = [str(p).replace("~", "~0").replace("/", "~1") for p in parts]
    return "/" + "/".join(escaped) if escaped else ""


def _line_column(body: bytes, pos: int) -> tuple[int, int]:
    """1-based line and column of character ``pos`` of the (UTF-8) body."""
    text = body.decode("utf-8", errors="replace")[:pos]
    return text.count("\n") + 1, pos - (text.rfind("\n") + 1) + 1


def model_error(exc: InvalidModelError, where: str) -> ProblemError:
    """A solver ``InvalidModelError`` as a 422 whose pointer is prefixed by where the model sat in the request."""
    field = exc.field if exc.field != "/" else ""
    pointer = (where.rstrip("/") + field) if where else (field or "/")
    kind, title = ("model-too-large", "Model too large") if isinstance(exc, ModelTooLargeError) \
        else ("invalid-model", "Invalid model or query")
    return ProblemError(422, kind, title, str(exc.reason),
                        errors=[FieldError(pointer=pointer or "/", detail=str(exc.reason))])


def _without_null_branches(errors: Sequence[Any]) -> list[Any]:
    """Errors of a field ``X | SkipJsonSchema[None]`` (None only as the default of a field left out; an explicit
    null is refused by ``schemas._Request`` at the field) come as one error per union member: drop the ``none``
    member's and the member tag from the others' locations, so that pointers name the request's own fields
    (``/budget/tol``, not ``/budget/BudgetQuery/tol``; ``/task/budget`` of an optional field inside an optional
    model, not ``/task/TaskControllerQuery/budget``)."""
    unions = {tuple(e["loc"][:-1]) for e in errors if e.get("type") == "none_required" and e.get("loc")
              and e["loc"][-1] == "none"}
    out = []
    for e in errors:
        loc = tuple(e.get("loc", ()))
        if e.get("type") == "none_required" and loc[:-1] in unions:
            continue
        tags = [n for n in range(1, len(loc)) if loc[:n] in unions]  # every level (nested optional models)
        if tags:
            e = {**e, "loc": tuple(part for n, part in enumerate(loc) if n not in tags)}
        out.append(e)
    return out


def _validation_errors(exc: RequestValidationError) -> list[FieldError]:
    out: list[FieldError] = []
    for e in _without_null_branches(exc.errors()):
        loc = list(e.get("loc", ()))
        msg = str(e.get("msg", "invalid"))
        if e.get("type") == "extra_forbidden":
            msg = f"unknown field {loc[-1]!r}" if loc else "unknown field"
        elif e.get("type") == "json_invalid":
            msg = f"invalid JSON: {e.get('ctx', {}).get('error', msg)}"
        out.append(FieldError(pointer=pointer_of(loc), detail=msg))
    return out


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers on this path (``app.state.route_methods``: (regex, methods)
    pairs collected by ``create_app``)."""
    methods: set[str] = set()
    for regex, route_methods in getattr(request.app.state, "route_methods", ()):
        if regex.match(request.url.path):
            methods |= set(route_methods)
    if "GET" in methods:
        methods.add("HEAD")
    return sorted(methods)


def _safe(text: str) -> str:
    """Text that can be encoded as UTF-8: lone surrogates (from the client's own input) shown escaped."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def install(app: FastAPI) -> None:
    """Register the handlers that turn every error into a problem document (never a bare 500 for bad input)."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.kind, exc.title, exc.detail, exc.errors, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        bad_json = [e for e in exc.errors() if e.get("type") == "json_invalid"]
        if not bad_json and not await request.body() and request.method in ("POST", "PUT", "PATCH"):
            bad_json = [{"loc": ("body", 0), "ctx": {"error": "the body is empty"}}]
        if bad_json:  # not JSON at all: 400, with where the parser stopped
            e = bad_json[0]
            loc = list(e.get("loc", ()))
            pos = int(loc[1]) if len(loc) > 1 and isinstance(loc[1], int) else 0
            line, col = _line_column(await request.body(), pos)
            reason = e.get("ctx", {}).get("error", e.get("msg", "invalid JSON"))
            return problem_response(request, 400, "bad-request", "Unparsable request body",
                                    f"invalid JSON at line {line}, column {col} (character {pos}): {reason}",
                                    [FieldError(pointer="", detail=f"line {line}, column {col}: {reason}")])
        errors = _validation_errors(exc)
        detail = "; ".join(f"{e.pointer or '/'}: {e.detail}" for e in errors[:5])
        return problem_response(request, 422, "validation-error", "Request validation failed", detail, errors)

    @app.exception_handler(InvalidModelError)
    async def _invalid(request: Request, exc: InvalidModelError) -> JSONResponse:
        p = model_error(exc, "")
        return problem_response(request, p.status, p.kind, p.title, p.detail, p.errors)

    @app.exception_handler(CancelledError)
    async def _cancelled(request: Request, exc: CancelledError) -> JSONResponse:
        return problem_response(request, 409, "cancelled", "Cancelled", str(exc))

    @app.exception_handler(PlannerError)
    async def _planner(request: Request, exc: PlannerError) -> JSONResponse:
        log.warning("solver error on %s: %s", request.url.path, exc)
        return problem_response(request, 500, "solver-error", "Solver failed", str(exc))

    @app.exception_handler(DuplicateKeyError)
    async def _duplicate(request: Request, exc: DuplicateKeyError) -> JSONResponse:
        return problem_response(request, 400, "duplicate-key", "Duplicate key in the request body", str(exc.detail),
                                [FieldError(pointer=exc.pointer, detail=f"duplicate key {exc.key!r}")])

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        titles = {400: "Bad request", 404: "Not found", 405: "Method not allowed", 401: "Unauthorized",
                  413: "Content too large"}
        kinds = {400: "bad-request", 404: "not-found", 405: "method-not-allowed", 401: "unauthorized"}
        kind = kinds.get(exc.status_code, "http-error")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:  # Starlette lists the methods of the first matching route only
            headers["Allow"] = ", ".join(allowed_methods(request))
        return problem_response(request, exc.status_code, kind, titles.get(exc.status_code, "HTTP error"),
                                str(exc.detail), headers=headers or None)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error on %s", request.url.path)
        return problem_response(request, 500, "internal-error", "Internal server error",
                                f"{type(exc).__name__}; see the server log")


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries for the given error codes, each a problem document."""
    text = {400: "Bad request", 401: "Missing or wrong bearer token", 404: "Not found",
            409: "Conflict", 413: "Request body too large", 422: "Invalid request or model (pointer in errors)",
            429: "Queue full; retry after Retry-After seconds", 503: "Not ready",
            504: "The solve exceeded its time limit"}
    out: dict[int | str, dict[str, Any]] = {}
    for c in codes:
        out[c] = {"description": text.get(c, "Error"), "model": Problem,
                  "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}}
    return out


# ------------------------------------------------------------------------------------------ strict parsing
class DuplicateKeyError(StarletteHTTPException):
    """A JSON object of the body names a member twice (``{"T": 4, "T": 3}``): a 400 naming the key and its
    pointer, never "the last one wins"."""

    def __init__(self, pointer: str, key: str) -> None:
        super().__init__(400, f"duplicate key {key!r} at {pointer} (a JSON object names each member once)")
        self.pointer, self.key = pointer, key


class _Pairs(list[tuple[str, Any]]):
    """An object's members in order, duplicates kept (to find the first duplicate's pointer)."""


def _unique_object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise _Duplicate
    return d


class _Duplicate(Exception):
    pass


def _escape(key: str) -> str:
    return key.replace("~", "~0").replace("/", "~1")


def _first_duplicate(x: Any, path: str) -> tuple[str, str] | None:
    """(pointer, key) of the first duplicated member, in document order, top down."""
    if isinstance(x, _Pairs):
        seen: set[str] = set()
        for k, _ in x:
            if k in seen:
                return f"{path}/{_escape(k)}", k
            seen.add(k)
        children = ((f"{path}/{_escape(k)}", v) for k, v in x)
    elif isinstance(x, list):
        children = ((f"{path}/{i}", v) for i, v in enumerate(x))
    else:
        return None
    for p, v in children:
        found = _first_duplicate(v, p)
        if found is not None:
            return found
    return None


def loads_strict(body: bytes | str) -> Any:
    """``json.loads`` that refuses duplicate keys (``DuplicateKeyError`` naming the first one); otherwise the
    same result and the same ``JSONDecodeError`` for text that is not JSON."""
    try:
        return json.loads(body, object_pairs_hook=_unique_object)
    except _Duplicate:
        found = _first_duplicate(json.loads(body, object_pairs_hook=_Pairs), "")
        assert found is not None  # the first parse saw one
        raise DuplicateKeyError(*found) from None


class StrictJSONRequest(Request):
    """A request whose JSON body is parsed by ``loads_strict``."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            self._json = loads_strict(await self.body())
        return self._json


class StrictRoute(APIRoute):
    """The route class of every router: bodies parsed strictly (FastAPI's documented custom-Request pattern)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            # the body is read (and kept) by the request the exception handlers see, then shared with ours
            body = await request.body()
            ours = StrictJSONRequest(request.scope, request.receive)
            ours._body = body
            return await handler(ours)

        return strict


async def no_repeated_query(request: Request) -> None:
    """A query parameter given twice (``?mode=sync&mode=async``) is a 422 naming it, never "the last one wins"."""
    counts = Counter(k for k, _ in request.query_params.multi_items())
    repeated = sorted(k for k, n in counts.items() if n > 1)
    if repeated:
        raise ProblemError(422, "validation-error", "Request validation failed",
                           f"query parameter(s) given more than once: {repeated}",
                           [FieldError(pointer=f"query:{k}", detail="given more than once") for k in repeated])
