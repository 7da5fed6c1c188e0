"""A real local Ray cluster for the tests and benchmarks, inside a network namespace that has only loopback.

Ray talks over the machine's interface address and listens on every interface by default, so nothing of it runs
in the machine's own network namespace: ``run_inside`` re-executes a Python command under
``unshare --net --pid --fork --mount-proc --kill-child`` with ``lo`` up (no other interface exists there, so no
packet can leave the machine), and everything Ray starts lives in that PID namespace and dies with it.  Inside,
``LocalCluster`` starts a head (``ray start --head``) and worker nodes (``ray start --address``), one CPU each,
with Ray's token authentication on (a fresh random token in a file only root reads, ``RAY_AUTH_MODE=token``);
each worker node runs in a PID namespace of its own, so killing one kills exactly that node's processes.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
UNSHARE = ["unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child"]


def ray_missing() -> str | None:
    """Why Ray cannot be used here, or None."""
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        return f"Ray is not installed (pip install 'attnplan[ray]'): {exc}"
    return None


def netns_missing() -> str | None:
    """Why the loopback-only namespace cannot be made here, or None."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (util-linux, iproute2) is not installed"
    try:
        p = subprocess.run([*UNSHARE, "sh", "-c", "ip link set lo up && ip -o link | wc -l"], capture_output=True,
                           text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if p.returncode != 0:
        return f"unshare --net --pid is not permitted here (needs root or user namespaces): {p.stderr.strip()}"
    if p.stdout.strip() != "1":
        return f"the new network namespace has {p.stdout.strip()} links, expected only lo"
    return None


def run_inside(args: list[str], timeout: float, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``python args...`` inside a fresh network + PID namespace with only ``lo`` (up); bounded by ``timeout``
    (on expiry the namespace and everything in it is killed)."""
    cmd = [*UNSHARE, "sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable, *args]
    full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=full_env)


RESULT_MARK = "attnplan-scenario-result: "  # the line run_scenario reads among Ray's log lines


def run_scenario(module: str, timeout: float, prefix: str) -> Any:
    """Run ``python -m module scenario TMPDIR`` inside the loopback-only namespace (``run_inside``) and return the
    JSON of its last ``RESULT_MARK`` line (Ray's own processes log to the same stdout, even after it); skipped, with
    the reason printed, where Ray or the namespace is missing."""
    import json
    import tempfile

    import pytest

    reason = ray_missing() or netns_missing()
    if reason:
        print(f"SKIPPED: {reason}")
        pytest.skip(reason)
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        p = run_inside(["-m", module, "scenario", tmp], timeout=timeout)
    assert p.returncode == 0, f"scenario failed:\n{p.stdout[-3000:]}\n{p.stderr[-6000:]}"
    marked = [line[len(RESULT_MARK):] for line in p.stdout.splitlines() if line.startswith(RESULT_MARK)]
    assert marked, f"the scenario printed no {RESULT_MARK!r} line:\n{p.stdout[-3000:]}"
    return json.loads(marked[-1])


class LocalCluster:
    """Head and worker nodes started with Ray's CLI (call inside ``run_inside``: it needs the namespace)."""

    def __init__(self, tmp: Path, cpus_per_node: int = 1, object_store_mb: int = 256) -> None:
        self.tmp = Path(tmp)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.cpus = cpus_per_node
        self.object_store = object_store_mb * 1024 * 1024
        token = self.tmp / "auth_token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token),
                    "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": str(REPO),
                    # Ray runs its workers at nice 15 by default (the raylet first, on a dedicated node): on a
                    # shared machine that starves them, so they run at the priority of the local executor.
                    "RAY_worker_niceness": "0"}
        os.environ.update({k: self.env[k] for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN_PATH", "RAY_USAGE_STATS_ENABLED")})
        self.address = ""
        self.nodes: list[subprocess.Popen[bytes]] = []
        self.ray = str(Path(sys.executable).with_name("ray"))

    def _common(self) -> list[str]:
        return ["--node-ip-address=127.0.0.1", f"--num-cpus={self.cpus}", f"--object-store-memory={self.object_store}",
                "--disable-usage-stats"]

    def start_head(self, timeout: float = 180.0) -> str:
        temp = self.tmp / "ray"
        p = subprocess.run([self.ray, "start", "--head", "--port=0", "--include-dashboard=false",
                            f"--temp-dir={temp}", *self._common()], env=self.env, capture_output=True, text=True,
                           timeout=timeout)
        if p.returncode != 0:
            raise RuntimeError(f"ray start --head failed: {p.stdout[-2000:]} {p.stderr[-2000:]}")
        self.address = (temp / "ray_current_cluster").read_text().strip()
        return self.address

    def add_node(self) -> subprocess.Popen[bytes]:
        """A worker node in a PID namespace of its own (``kill_node`` kills all of its processes)."""
        log = open(self.tmp / f"node{len(self.nodes)}.log", "wb")  # noqa: SIM115 - kept open for the node's life
        p = subprocess.Popen(["unshare", "--pid", "--fork", "--mount-proc", "--kill-child", self.ray, "start",
                              f"--address={self.address}", "--block", *self._common()], env=self.env,
                             stdout=log, stderr=subprocess.STDOUT)
        self.nodes.append(p)
        return p

    @staticmethod
    def kill_node(p: subprocess.Popen[bytes]) -> None:
        p.send_signal(signal.SIGKILL)  # --kill-child: the node's PID namespace dies with it
        p.wait(30)

    @staticmethod
    def alive_nodes() -> int:
        import ray

        return sum(1 for n in ray.nodes() if n["Alive"])

    def wait_nodes(self, n: int, timeout: float = 180.0) -> float:
        import ray

        t0 = time.monotonic()
        while self.alive_nodes() < n or ray.cluster_resources().get("CPU", 0) < n * self.cpus:
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{self.alive_nodes()} of {n} nodes alive after {timeout} s")
            time.sleep(0.2)
        return time.monotonic() - t0

    def stop(self) -> None:
        for p in self.nodes:
            if p.poll() is None:
                self.kill_node(p)
        # Only this namespace's Ray processes are visible here: ``ray stop`` cannot touch anything else.
        subprocess.run([self.ray, "stop", "--force"], env=self.env, capture_output=True, timeout=60)


def strip_timings(x: Any) -> Any:
    """A result without its timings (everything else must agree to the last bit between executors)."""
    if isinstance(x, dict):
        return {k: strip_timings(v) for k, v in x.items()
                if k not in ("timings", "solve_time", "run_s", "time_per_vertex", "time_warm", "time_cold")}
    if isinstance(x, list):
        return [strip_timings(v) for v in x]
    return x


def scenario_main(scenario: Any, module: str) -> None:
    """The ``__main__`` of a scenario module: ``python -m module scenario TMPDIR`` prints ``scenario(TMPDIR)`` as
    JSON (what ``run_scenario`` reads)."""
    import json

    if len(sys.argv) == 3 and sys.argv[1] == "scenario":
        print(RESULT_MARK + json.dumps(scenario(Path(sys.argv[2]))), flush=True)
    else:
        sys.exit(f"usage: python -m {module} scenario TMPDIR")
