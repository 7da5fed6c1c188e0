"""Entry points: ``service.main:app`` for uvicorn, and ``serve()`` behind ``attnplan serve``."""

from __future__ import annotations

import os

from pydantic import ValidationError

from .app import create_app
from .settings import get_settings

try:
    _settings = get_settings()
except ValidationError as exc:  # a clear message at start-up, not a traceback (or a server that is not protected)
    raise SystemExit("attnplan: invalid settings:\n" + "\n".join(
        f"  {'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())) from None
app = create_app(_settings)


def serve(host: str = "127.0.0.1", port: int = 8000, workers: int | None = None, log_level: str = "info") -> None:
    """Run the service with uvicorn (presets are warmed in each solver process at start-up).

    ``workers`` defaults to ``$WEB_CONCURRENCY`` or 1 server process; each has its own solver processes
    (``ATTNPLAN_SOLVER_WORKERS``) and shares the SQLite store.
    """
    import uvicorn

    from .app import check_protected

    try:
        check_protected(get_settings(), host)
    except RuntimeError as exc:
        raise SystemExit(f"attnplan serve: {exc}") from None
    n = workers if workers is not None else int(os.environ.get("WEB_CONCURRENCY", "1"))
    uvicorn.run("service.main:app", host=host, port=port, workers=n, log_level=log_level,
                timeout_graceful_shutdown=10)
