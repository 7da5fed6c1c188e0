"""``python -m service``: the service's own entry point (``attnplan serve`` hands its process over to it, so the
CLI never imports the service)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="attnplan serve", description="start the REST service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    args = p.parse_args(argv)
    from .main import serve

    serve(host=args.host, port=args.port)


if __name__ == "__main__":
    main()
