"""Durable jobs: after kill -9 of the server, its queued and running jobs run after the restart (the running one
as its second attempt), a finished result is kept; never lost, never left running."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import httpx

from .support import TINY, free_port, sleep_job, start_uvicorn, wait_job, wait_ready


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(10)


def test_kill_and_restart(tmp_path) -> None:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    proc = start_uvicorn(port, tmp_path)
    try:
        with httpx.Client(base_url=base, timeout=30) as c:
            wait_ready(c)
            stored = c.post("/v1/models", json={"model": TINY}).json()["id"]
            done = c.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
            assert wait_job(c, done.headers["location"])["status"] == "succeeded"
            running = sleep_job(c, 4)
            queued = c.post("/v1/solve?mode=async", json={"model": TINY, "T": 2})
            assert c.get(queued.headers["location"]).json()["status"] == "queued"  # one solver process, busy
        os.kill(proc.pid, signal.SIGKILL)  # the server only: its solver processes must notice and exit
        proc.wait(10)
        time.sleep(0.2)
        proc2 = start_uvicorn(port, tmp_path)
        try:
            with httpx.Client(base_url=base, timeout=30) as c:
                deadline = time.monotonic() + 60
                while True:
                    try:
                        if c.get("/healthz").status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    assert time.monotonic() < deadline, "restarted server did not come up"
                    time.sleep(0.1)
                job = wait_job(c, running, timeout=60)
                assert (job["status"], job["attempts"]) == ("succeeded", 2), job
                job = wait_job(c, queued.headers["location"], timeout=60)
                assert (job["status"], job["attempts"]) == ("succeeded", 1), job
                assert job["result"]["objectives"]["G"] > 0
                job = c.get(done.headers["location"]).json()
                assert job["status"] == "succeeded" and job["result"]["status"] == "optimal"
                assert c.get(f"/v1/models/{stored}").status_code == 200
                wait_ready(c)
                again = c.post("/v1/solve?mode=async", json={"model": TINY, "T": 1})
                assert wait_job(c, again.headers["location"])["status"] == "succeeded"
        finally:
            proc2.terminate()
            proc2.wait(15)
    finally:
        _kill_group(proc)


def test_orphaned_solver_processes_exit(tmp_path) -> None:
    """After kill -9 of the server, its solver processes do not keep running (no orphans)."""
    port = free_port()
    proc = start_uvicorn(port, tmp_path)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
            wait_ready(c)
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert children, "expected solver processes"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        alive = children
        while alive and time.monotonic() < deadline:
            alive = [p for p in children if os.path.exists(f"/proc/{p}") and
                     "zombie" not in open(f"/proc/{p}/status").read().lower()]
            time.sleep(0.1)
        assert not alive, f"solver processes {alive} outlived the server"
    finally:
        _kill_group(proc)
