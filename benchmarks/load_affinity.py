"""Does solver-process affinity pay?  Closed-loop clients send distinct weighted solves spread over several stored
models to a server with two solver processes, once with ``ATTNPLAN_SOLVER_AFFINITY=true`` and once with ``false``
(alternating, in one run); prints req/s, p50/p99, planner builds (cache misses) and solver CPU per request, and the
ratios of the two arms.

    .venv/bin/python benchmarks/load_affinity.py                          # 6 models, planner cache 4, 20 s an arm
    .venv/bin/python benchmarks/load_affinity.py --models 3 --cache 8     # every model fits every process

Only 127.0.0.1 is addressed; each server is started here and stopped after its arm.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def model(i: int, size: int) -> dict:
    """A capture world per index: the same size, the agents elsewhere (a distinct planner each)."""
    return {"kind": "capture", "rows": size, "cols": size, "robot": [0, 0],
            "agents": [[size - 1, i % size], [(i // size) % (size - 1), size - 1]]}


def cpu_s(pid: int) -> float:
    """CPU seconds of a process's children (the solver processes)."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            for c in fh.read().split():
                try:
                    with open(f"/proc/{c}/stat") as st:
                        f = st.read().rsplit(")", 1)[1].split()
                    total += (int(f[11]) + int(f[12])) / tick
                except FileNotFoundError:
                    continue
    return total


def metric(text: str, name: str) -> float:
    m = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    return float(m.group(1)) if m else 0.0


async def arm(affinity: bool, args: argparse.Namespace) -> dict:
    port = free_port()
    data = tempfile.mkdtemp()
    env = {**os.environ, "ATTNPLAN_DATA_DIR": data, "ATTNPLAN_SOLVER_AFFINITY": str(affinity).lower(),
           "ATTNPLAN_PLANNER_CACHE_SIZE": str(args.cache), "ATTNPLAN_WARM_PRESETS": "[]"}
    proc = subprocess.Popen([str(Path(sys.executable).with_name("attnplan")), "serve", "--port", str(port)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=120) as client:
            for _ in range(600):
                try:
                    if (await client.get("/readyz")).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.2)
            ids = []
            for i in range(args.models):
                r = await client.post("/v1/models", json={"model": model(i, args.size)})
                r.raise_for_status()
                ids.append(r.json()["id"])
            assert len(set(ids)) == args.models, "the models must be distinct"
            counter = [0]
            rng = random.Random(0)  # the model of each request: random (round robin over an even number of
            # models would split them between two processes by itself), the same sequence in both arms
            lat: list[float] = []
            errors = [0]
            deadline = time.monotonic() + args.duration
            cpu0 = cpu_s(proc.pid)

            async def one_client() -> None:
                while time.monotonic() < deadline:
                    n = counter[0]
                    counter[0] += 1
                    w = 0.05 + (n * 0.6180339887) % 0.9
                    body = {"model_id": ids[rng.randrange(len(ids))], "T": args.T, "weights": [w, 1 - w]}
                    t0 = time.perf_counter()
                    r = await client.post("/v1/solve", json=body)
                    lat.append(time.perf_counter() - t0)
                    if r.status_code != 200:
                        errors[0] += 1

            t0 = time.monotonic()
            await asyncio.gather(*(one_client() for _ in range(args.clients)))
            elapsed = time.monotonic() - t0
            cpu = cpu_s(proc.pid) - cpu0
            text = (await client.get("/metrics")).text
    finally:
        proc.terminate()
        proc.wait(30)
    lat.sort()
    return {"affinity": affinity, "requests": len(lat), "errors": errors[0], "rps": len(lat) / elapsed,
            "p50": 1000 * statistics.median(lat), "p99": 1000 * lat[int(0.99 * (len(lat) - 1))],
            "builds": metric(text, 'attnplan_planner_cache_total{result="miss"}'),
            "cpu_ms": 1000 * cpu / max(1, len(lat))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=int, default=6)
    ap.add_argument("--cache", type=int, default=4, help="ATTNPLAN_PLANNER_CACHE_SIZE")
    ap.add_argument("--size", type=int, default=4, help="capture grid side")
    ap.add_argument("--T", type=int, default=2)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    rows = []
    for _ in range(args.repeats):
        for affinity in (True, False):
            rows.append(asyncio.run(arm(affinity, args)))
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    print(f"\n{args.models} stored {args.size}x{args.size} capture models, planner cache {args.cache}, T={args.T}, "
          f"{args.clients} clients, {args.duration:g} s an arm\n")
    print("| affinity | requests | errors | req/s | p50 ms | p99 ms | planner builds | solver CPU ms/request |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['affinity']} | {r['requests']} | {r['errors']} | {r['rps']:.1f} | {r['p50']:.0f} | "
              f"{r['p99']:.0f} | {r['builds']:.0f} | {r['cpu_ms']:.1f} |")
    on = [r for r in rows if r["affinity"]]
    off = [r for r in rows if not r["affinity"]]
    def ratio(key: str) -> float:
        return statistics.median(r[key] for r in on) / statistics.median(r[key] for r in off)

    print(f"\nratio on/off (medians): req/s {ratio('rps'):.2f}, p99 {ratio('p99'):.2f}, "
          f"solver CPU per request {ratio('cpu_ms'):.2f}")


if __name__ == "__main__":
    main()
