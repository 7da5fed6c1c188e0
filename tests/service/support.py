"""Constants and helpers of the service tests: small models, app and server starters, assertions."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]

# A 3x3 capture grid with one agent: 8 x 9 = 72 states, one attention mode.
TINY: dict[str, Any] = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0],
                        "agents": [[2, 2]]}
# Two variables, two states each: a coin to flip and a light to watch; flipping a heads coin pays.
TINY_EXPLICIT: dict[str, Any] = {
    "kind": "explicit", "name": "coin-light", "gamma": 0.9,
    "variables": [{"name": "coin", "values": ["tails", "heads"]}, {"name": "light", "values": ["off", "on"]}],
    "actions": ["wait", "flip"],
    "transitions": [
        {"state": [c, li], "action": a,
         "next": ([{"state": [c, "off"], "p": 0.5}, {"state": [c, "on"], "p": 0.5}] if a == "wait" else
                  [{"state": ["heads" if c == "tails" else "tails", li], "p": 1.0}])}
        for c in ("tails", "heads") for li in ("off", "on") for a in ("wait", "flip")],
    "objectives": {"task": [{"state": ["heads", "off"], "action": "flip", "r": 1.0},
                            {"state": ["heads", "on"], "action": "flip", "r": 2.0}]},
    "x0": ["tails", "off"],
    "sensing_costs": [1.0, 0.5],
    "modes": [{"name": "coin-only", "attended": ["coin"]}, {"name": "light-only", "attended": ["light"]}],
}
# A real solve that takes a few seconds (122,500 states; about 8 s at T=20 on this machine in Dec 2026).
# Tests whose point is timing (time limits, full queues, interruption) use the solver-independent
# /v1/_test/sleep hook instead, so that they do not depend on how fast the solver is.
SLOW: dict[str, Any] = {"kind": "capture", "rows": 7, "cols": 7, "agents": [[6, 6], [0, 6]]}
SLOW_T = 20
PAPER_X0 = {"robot": "(1,0)", "agent1": "(3,2)", "agent2": "(0,3)"}


def settings(tmp: Path, **overrides: Any) -> Settings:
    base: dict[str, Any] = {"data_dir": tmp, "solver_workers": 2, "queue_size": 8, "warm_presets": [],
                            "test_hooks": True}
    base.update(overrides)
    return Settings(**base)


def wait_ready(client: TestClient | httpx.Client, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if client.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise AssertionError("the service did not become ready")


@contextmanager
def service_client(tmp: Path, **overrides: Any) -> Iterator[TestClient]:
    """A fresh app (its own solver processes and store) for tests that need other settings."""
    app = create_app(settings(tmp, **overrides))
    with TestClient(app, raise_server_exceptions=False) as client:
        wait_ready(client)
        yield client


def wait_job(client: TestClient | httpx.Client, location: str, timeout: float = 60.0,
             until: tuple[str, ...] = ("succeeded", "failed", "cancelled", "timed_out", "rejected"),
             headers: dict[str, str] | None = None) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(location, headers=headers).json()
        if job["status"] in until:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {location} still {job['status']} after {timeout} s")


def assert_problem(r: httpx.Response, status: int, pointer: str | None = None) -> dict[str, Any]:
    """An RFC 9457 problem with the given status (and, if given, an error at that pointer)."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers["content-type"]
    body = r.json()
    for key in ("type", "title", "status", "detail", "instance"):
        assert key in body, body
    assert body["status"] == status
    if pointer is not None:
        pointers = [e["pointer"] for e in body.get("errors", [])]
        assert pointer in pointers, body
    return body


def sleep_job(client: TestClient | httpx.Client, seconds: float, ignore_cancel: bool = False) -> str:
    """Start a job that sleeps in a solver process; wait until it runs; return its location."""
    r = client.post(f"/v1/_test/sleep?mode=async&seconds={seconds}&ignore_cancel={str(ignore_cancel).lower()}")
    assert r.status_code == 202, r.text
    wait_job(client, r.headers["location"], until=("running",))
    return str(r.headers["location"])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_uvicorn(port: int, data_dir: Path, **env: str) -> subprocess.Popen[bytes]:
    """A real server process on 127.0.0.1 (its own process group, so that its solver processes go with it)."""
    e = {**os.environ, "ATTNPLAN_DATA_DIR": str(data_dir), "ATTNPLAN_SOLVER_WORKERS": "1",
         "ATTNPLAN_WARM_PRESETS": "[]", "ATTNPLAN_HEARTBEAT_S": "0.5", "ATTNPLAN_TEST_HOOKS": "1", **env}
    return subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1",
                             "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=e,
                            start_new_session=True)


# Keys that legitimately differ between two runs of the same query (wall time, warm starts).
VOLATILE = {"timings", "solve_time", "iterations", "bound", "residuals", "elapsed", "seconds"}
# Keys the service adds to the solver's answer: the model id, the cache flag, its timings, policy views on user values.
SERVICE_KEYS = {"model_id", "cache_hit", "timings", "policy"}


def assert_same(http: Any, lib: Any, path: str = "", rel: float = 1e-7, abs_: float = 1e-8,
                extra: frozenset[str] | set[str] = frozenset(SERVICE_KEYS)) -> None:
    """``http`` holds exactly the keys of ``lib`` (plus the service's own ``extra`` keys) with equal values
    (floats to ``rel``); volatile keys are present but not compared."""
    if isinstance(lib, dict):
        assert isinstance(http, dict), f"{path}: {type(http).__name__} vs dict"
        unexpected = sorted(set(http) - set(lib) - set(extra))
        assert not unexpected, f"{path}: keys {unexpected} in the HTTP answer but not in the library's"
        for k, v in lib.items():
            assert k in http, f"{path}/{k} missing from the HTTP answer"
            if k in VOLATILE or "time" in k:
                continue
            assert_same(http[k], v, f"{path}/{k}", rel, abs_, extra)
    elif isinstance(lib, list):
        assert isinstance(http, list) and len(http) == len(lib), f"{path}: lists differ in length"
        for i, (a, b) in enumerate(zip(http, lib)):
            assert_same(a, b, f"{path}/{i}", rel, abs_, extra)
    elif isinstance(lib, float) and not isinstance(lib, bool):
        if math.isnan(lib):
            assert http is None or (isinstance(http, float) and math.isnan(http)), f"{path}: {http} vs nan"
        else:
            assert isinstance(http, (int, float)), f"{path}: {http!r} vs {lib!r}"
            assert math.isclose(http, lib, rel_tol=rel, abs_tol=abs_), f"{path}: {http!r} vs {lib!r}"
    else:
        assert http == lib, f"{path}: {http!r} vs {lib!r}"


def usage_items(policy: Any) -> list[dict[str, Any]]:
    """The option usage of a deterministic policy as the service lists it, counted here from ``choice``."""
    counts: dict[int, int] = {}
    for c in policy.choice:
        if c >= 0:
            counts[int(c)] = counts.get(int(c), 0) + 1
    return [{"mode": policy.options[c][0], "t": policy.options[c][1], "decision_states": n}
            for c, n in sorted(counts.items())]


Step = Callable[[dict[str, str], float | None], dict[str, Any]]  # a controller driver's step(observation, u)


def stateful_step(client: TestClient | httpx.Client, cid: str) -> Step:
    """A driver's ``step`` on ``POST /v1/controllers/{cid}/step`` (the server keeps the state; ``u`` sent when
    given)."""
    def step(obs: dict[str, str], u: float | None) -> dict[str, Any]:
        r = client.post(f"/v1/controllers/{cid}/step", json={"observation": obs, **({} if u is None else {"u": u})})
        assert r.status_code == 200, r.text
        return r.json()
    return step


def stateless_step(client: TestClient | httpx.Client, cid: str, token: str) -> Step:
    """``stateful_step`` of a stateless controller: each step sends the last answer's token."""
    holder = {"token": token}

    def step(obs: dict[str, str], u: float | None) -> dict[str, Any]:
        body = {"observation": obs, "token": holder["token"], **({} if u is None else {"u": u})}
        r = client.post(f"/v1/controllers/{cid}/step", json=body)
        assert r.status_code == 200, r.text
        holder["token"] = r.json()["token"]
        return r.json()
    return step
