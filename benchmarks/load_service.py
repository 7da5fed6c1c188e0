"""Load test of the planning service on loopback: concurrent clients sending weighted solves of the cached
paper-4x4 preset for a bounded time; prints throughput, p50/p99 latency, errors and server RSS as markdown.

    .venv/bin/python benchmarks/load_service.py                  # starts its own server on 127.0.0.1
    .venv/bin/python benchmarks/load_service.py --clients 50 --duration 60 --solver-workers 2

Only 127.0.0.1 is ever addressed; the run stops by itself after --duration seconds (and at most --max-requests).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
QUERY = {"preset": "paper-4x4", "T": 4, "weights": [0.7, 0.3]}
VARY = [False]  # --vary-weights: every request asks for its own w_G, so no result is served from memory


def query(i: int) -> dict:
    if not VARY[0]:
        return QUERY
    w = 0.05 + (i * 0.6180339887) % 0.9  # distinct weights, spread over (0.05, 0.95)
    return {**QUERY, "weights": [round(w, 6), round(1 - w, 6)]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_kib(pid: int) -> int:
    """RSS of a process and all its descendants (KiB), from /proc."""
    total = 0
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1])
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total


async def client_loop(client: httpx.AsyncClient, stop_at: float, budget: list[int], lat: list[float],
                      errors: dict[str, int]) -> None:
    while time.monotonic() < stop_at and budget[0] > 0:
        budget[0] -= 1
        t0 = time.perf_counter()
        try:
            r = await client.post("/v1/solve", json=query(budget[0]))
            if r.status_code == 200:
                lat.append(time.perf_counter() - t0)
            else:
                errors[str(r.status_code)] = errors.get(str(r.status_code), 0) + 1
                if r.status_code == 429:
                    await asyncio.sleep(float(r.headers.get("retry-after", "1")) / 10)
        except httpx.HTTPError as exc:
            errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1


async def run(base: str, clients: int, duration: float, max_requests: int) -> tuple[list[float], dict[str, int],
                                                                                   float]:
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, timeout=120, limits=limits) as client:
        r = await client.post("/v1/solve", json=QUERY)  # the planner is warm; this checks it
        r.raise_for_status()
        lat: list[float] = []
        errors: dict[str, int] = {}
        budget = [max_requests]
        t0 = time.monotonic()
        await asyncio.gather(*(client_loop(client, t0 + duration, budget, lat, errors) for _ in range(clients)))
        return lat, errors, time.monotonic() - t0


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of load (bounded)")
    ap.add_argument("--max-requests", type=int, default=200_000)
    ap.add_argument("--solver-workers", type=int, default=2)
    ap.add_argument("--queue-size", type=int, default=64)
    ap.add_argument("--web-workers", type=int, default=1)
    ap.add_argument("--vary-weights", action="store_true",
                    help="a different w_G on every request (measures solves, not the result cache)")
    args = ap.parse_args()
    VARY[0] = args.vary_weights
    duration = min(args.duration, 600.0)

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    data = tempfile.mkdtemp(prefix="attnplan-load-")
    env = {**os.environ, "ATTNPLAN_DATA_DIR": data, "ATTNPLAN_SOLVER_WORKERS": str(args.solver_workers),
           "ATTNPLAN_QUEUE_SIZE": str(args.queue_size)}
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1",
                               "--port", str(port), "--workers", str(args.web_workers), "--log-level", "warning",
                               "--no-access-log"], cwd=ROOT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(base + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                print("server did not become ready", file=sys.stderr)
                return 1
            time.sleep(0.2)
        rss_before = rss_kib(server.pid)
        load_before = os.getloadavg()
        lat, errors, elapsed = asyncio.run(run(base, args.clients, duration, args.max_requests))
        load_after = os.getloadavg()
        rss_after = rss_kib(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()

    n = len(lat)
    kind = "distinct weights per request" if args.vary_weights else "the same query repeated"
    print(f"### Service load: {args.clients} clients, weighted solve of cached paper-4x4 (T=4), {kind}, "
          f"{elapsed:.0f} s, {args.web_workers} server process(es) x {args.solver_workers} solver processes\n")
    print("| requests ok | errors | throughput (req/s) | p50 (ms) | p99 (ms) | mean (ms) | RSS before (MiB) "
          "| RSS after (MiB) | load average (1 min) start -> end |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---|")
    err = ", ".join(f"{k}: {v}" for k, v in sorted(errors.items())) or "0"
    mean = statistics.fmean(lat) * 1e3 if lat else float("nan")
    print(f"| {n} | {err} | {n / elapsed:.1f} | {pct(lat, 0.5) * 1e3:.1f} | {pct(lat, 0.99) * 1e3:.1f} "
          f"| {mean:.1f} | {rss_before / 1024:.0f} | {rss_after / 1024:.0f} "
          f"| {load_before[0]:.2f} -> {load_after[0]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
