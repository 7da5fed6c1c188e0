"""Entry points: ``service.main:app`` for uvicorn, and ``serve()`` behind ``attnplan serve``."""

from __future__ import annotations

import os

from .app import create_app

app = create_app()


def serve(host: str = "127.0.0.1", port: int = 8000, workers: int | None = None, log_level: str = "info") -> None:
    """Run the service with uvicorn (presets are warmed in each solver process at start-up).

    ``workers`` defaults to ``$WEB_CONCURRENCY`` or 1 server process; each has its own solver processes
    (``ATTNPLAN_SOLVER_WORKERS``) and shares the SQLite store.
    """
    import uvicorn

    from .app import check_protected
    from .settings import get_settings

    try:
        check_protected(get_settings(), host)
    except RuntimeError as exc:
        raise SystemExit(f"attnplan serve: {exc}") from None
    os.environ["ATTNPLAN_HOST"] = host  # the server processes' own check sees the address they serve
    n = workers if workers is not None else int(os.environ.get("WEB_CONCURRENCY", "1"))
    uvicorn.run("service.main:app", host=host, port=port, workers=n, log_level=log_level,
                timeout_graceful_shutdown=10)
