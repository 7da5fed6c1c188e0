"""The project's web page at /ui and the API docs (/docs, /redoc) from assets shipped in the packages (no CDN)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent.parent / "static"

# The docs pages load only from this server: ReDoc's bundle would otherwise fetch its logo from its vendor's CDN.
SAME_ORIGIN = ("default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; "
               "script-src 'self' 'unsafe-inline'; worker-src 'self' blob:; font-src 'self' data:")

router = APIRouter(include_in_schema=False)
docs_router = APIRouter(include_in_schema=False)  # behind the token when the server protects its documents


@router.get("/ui")
async def ui_page() -> FileResponse:
    """The page: model and weights, the exact Pareto front, a budget query, an episode on the grid."""
    return FileResponse(STATIC / "ui" / "index.html", media_type="text/html")


@router.get("/favicon.ico")
async def favicon() -> FileResponse:
    """The page's icon (an SVG, which browsers take at the address they ask for)."""
    return FileResponse(STATIC / "ui" / "favicon.svg", media_type="image/svg+xml")


@router.get("/")
async def root() -> RedirectResponse:
    return RedirectResponse("/ui")


@docs_router.get("/docs")
async def swagger_ui() -> HTMLResponse:
    """Swagger UI, vendored from the npm registry (swagger-ui-dist, scripts/vendor_docs.sh)."""
    page = get_swagger_ui_html(openapi_url="/openapi.json", title="attnplan API",
                               swagger_js_url="/docs/static/swagger-ui-bundle.js",
                               swagger_css_url="/docs/static/swagger-ui.css",
                               swagger_favicon_url="/docs/static/favicon-32x32.png")
    page.headers["Content-Security-Policy"] = SAME_ORIGIN
    return page


@docs_router.get("/redoc")
async def redoc() -> HTMLResponse:
    """ReDoc from its standalone bundle, vendored from the npm registry (scripts/vendor_docs.sh)."""
    page = get_redoc_html(openapi_url="/openapi.json", title="attnplan API",
                          redoc_js_url="/redoc/static/redoc.standalone.js", with_google_fonts=False,
                          redoc_favicon_url="/docs/static/favicon-32x32.png")
    page.headers["Content-Security-Policy"] = SAME_ORIGIN
    return page


def install(app: FastAPI, docs_dependencies: list[Any]) -> None:
    """Mount the page's files and the docs' assets, and add the routes (the app is built with docs_url=None)."""
    app.mount("/ui/static", StaticFiles(directory=STATIC / "ui"), name="ui-static")
    app.mount("/docs/static", StaticFiles(directory=STATIC / "vendor" / "swagger-ui"), name="swagger-static")
    app.mount("/redoc/static", StaticFiles(directory=STATIC / "vendor" / "redoc"), name="redoc-static")
    app.include_router(router)
    app.include_router(docs_router, dependencies=docs_dependencies)
