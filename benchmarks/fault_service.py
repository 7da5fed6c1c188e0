"""Fault script for the service (bounded, loopback only): kill -9 of the server and of solver processes with jobs
in flight, then hostile inputs.  Writes a markdown report (default benchmarks/out/fault.md).

    .venv/bin/python benchmarks/fault_service.py [--cycles 6] [--jobs 6] [--fuzz 100] [--out benchmarks/out/fault.md]

Each job is the test hook's sleep task (ATTNPLAN_TEST_HOOKS=1) tagged with a unique tag; the solver process
appends the tag to a journal file when the task completes, so a tag written twice is a duplicate execution (a
task that ran to completion more than once).  Even cycles kill -9 a server (its solver processes die with it)
and start a new one on the same store; odd cycles kill -9 one solver process.  A job is *lost* if it does not
end ``succeeded``.  ``--store sqlite``: one server on the SQLite file; ``--store postgres``: two replicas on one
PostgreSQL database (a throw-away server started as the tests do, tests/service/pg.py), jobs submitted to both,
servers killed in turn.  ``--store both`` (default) runs the two and writes one report.  Then 50 requests with one
Idempotency-Key at once (each over its own connection), a second tenant against the first one's objects, and the
hostile inputs; ``--fuzz N``: schemathesis too (all checks, N examples an operation) with each tenant's token.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "fault-token-0123456789"  # the tenant "default"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
OTHER_TOKEN = "fault-other-tenant-0123456789"  # the tenant "other"
OTHER = {"Authorization": f"Bearer {OTHER_TOKEN}"}
RACERS = 50  # concurrent requests with one Idempotency-Key, each over its own connection


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(port: int, data: Path, database_url: str | None = None, **extra: str) -> subprocess.Popen[bytes]:
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("ATTNPLAN_")},
           **({"ATTNPLAN_DATABASE_URL": database_url} if database_url else {}),
           "ATTNPLAN_DATA_DIR": str(data), "ATTNPLAN_SOLVER_WORKERS": "2", "ATTNPLAN_WARM_PRESETS": "[]",
           "ATTNPLAN_HEARTBEAT_S": "0.5", "ATTNPLAN_TEST_HOOKS": "1", "ATTNPLAN_JOB_MAX_ATTEMPTS": "10",
           "ATTNPLAN_API_TOKEN": TOKEN, "ATTNPLAN_API_TOKENS": json.dumps({"other": OTHER_TOKEN}),
           "ATTNPLAN_DISPATCH_S": "0.2", **extra}
    return subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1", "--port",
                             str(port), "--log-level", "error"], cwd=ROOT, env=env, start_new_session=True)


def wait_ready(c: httpx.Client, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if c.get("/readyz").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit("the server did not become ready")


def kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(10)


def solver_pids(server_pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(server_pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


def hostile(c: httpx.Client) -> list[tuple[str, list[int]]]:
    """Hostile-input classes and the status codes they got."""
    tiny = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0], "agents": [[2, 2]]}
    raw = {"content-type": "application/json", **AUTH}
    classes: dict[str, list[httpx.Response]] = collections.defaultdict(list)
    for body in (b"{", b"", b"\xff\xfe\x00", b"[1,2", b"null", b"\"str\"", b"{\"T\": 1,}"):
        classes["unparsable or non-object body"].append(c.post("/v1/solve", content=body, headers=raw))
    for name in ("\\ud800", "a\\udfffb", "\\u0000", "\\ud83d"):
        for route in ("/v1/models", "/v1/solve"):
            body = ('{"model": {"kind": "capture", "name": "%s"}}' % name).encode()  # noqa: UP031
            classes["lone surrogates and NUL in strings"].append(c.post(route, content=body, headers=raw))
    for field, value in (("T", True), ("T", "4"), ("T", 4.5), ("weights", [True, 1]), ("tol", "x")):
        classes["type confusion (bool / string into numbers)"].append(
            c.post("/v1/solve", json={"model": tiny, field: value}, headers=AUTH))
    for body in ({}, {"model": tiny, "preset": "paper-4x4"}, {"model": None}, {"preset": None, "model_id": "x"}):
        classes["zero or several model sources"].append(c.post("/v1/solve", json=body, headers=AUTH))
    for spec in ({**tiny, "rows": -1}, {**tiny, "gamma": 1.5}, {"kind": "explicit"}, {"kind": "nope"},
                 {**tiny, "agents": [[9, 9]]}, {**tiny, "rows": 10**6, "cols": 10**6}):
        classes["invalid or huge models"].append(c.post("/v1/solve", json={"model": spec}, headers=AUTH))
    for q in ("T=1", "mode=later", "mode=", "mode=async&mode=sync", "mode=sync&mode=sync"):
        classes["bad query parameters"].append(c.post(f"/v1/solve?{q}", json={"model": tiny}, headers=AUTH))
    for body in (b'{"model": {"kind": "capture", "rows": 3, "rows": 4}}', b'{"preset": "paper-4x4", "T": 4, "T": 3}'):
        classes["duplicate keys"].append(c.post("/v1/solve", content=body, headers=raw))
    for body in ({"preset": "paper-4x4", "tol": 5e-324}, {"preset": "paper-4x4", "weights": [5e-324, 1]},
                 {"preset": "paper-4x4", "weights": [1e300, 1e300]}):
        classes["work the contract does not bound"].append(c.post("/v1/pareto", json=body, headers=AUTH))
    for body in ({"preset": "paper-4x4", "budget": None}, {"preset": "paper-4x4", "weights": None}):
        classes["null where the schema has none"].append(c.post("/v1/controllers", json=body, headers=AUTH))
    classes["oversized body"].append(c.post("/v1/solve", content=b"{" + b" " * 3_000_000 + b"}", headers=raw))
    for method, path in (("OPTIONS", "/v1/jobs/abc"), ("PUT", "/v1/solve"), ("GET", "/v1/solve"),
                         ("DELETE", "/v1/models/x"), ("GET", "/v1/jobs/../../etc/passwd"), ("GET", "/v1/jobs/ZZ")):
        classes["wrong methods and paths"].append(c.request(method, path, headers=AUTH))
    with httpx.Client(base_url=str(c.base_url), timeout=60) as bare:  # no default token
        for h in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic eDp5"}, {"Authorization": "Bearer"}):
            classes["missing or wrong token"].append(bare.post("/v1/solve", json={"model": tiny}, headers=h))
        classes["missing or wrong token"].append(bare.get("/openapi.json"))
    key = {"Idempotency-Key": "hostile-key", **AUTH}
    classes["idempotency key reused with another body"] += [
        c.post("/v1/solve?mode=async", json={"model": tiny, "T": 1}, headers=key),
        c.post("/v1/solve?mode=async", json={"model": tiny, "T": 2}, headers=key)]
    return [(name, [r.status_code for r in rs]) for name, rs in classes.items()]


def concurrent_idempotency(urls: list[str], journal: Path, tag: str, mode: str) -> dict[str, int]:
    """``RACERS`` requests with one key sent at once, each over its own connection, spread over the servers: the
    distinct answers (job ids, or bodies) and the executions the journal saw (both must be 1)."""
    path = f"/v1/_test/sleep?mode={mode}&seconds=0.3&journal={journal}&tag={tag}"

    def one(i: int) -> httpx.Response:
        with httpx.Client(base_url=urls[i % len(urls)], timeout=120, headers=AUTH) as c:
            return c.post(path, headers={"Idempotency-Key": tag})

    with ThreadPoolExecutor(RACERS) as ex:
        answers = list(ex.map(one, range(RACERS)))
    ok = [r for r in answers if r.status_code in (200, 202)]
    ids = {r.json()["id"] if mode == "async" else r.text for r in ok}
    if mode == "async":
        with httpx.Client(base_url=urls[0], timeout=60, headers=AUTH) as c:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and any(
                    c.get(f"/v1/jobs/{i}").json().get("status") in ("queued", "running") for i in ids):
                time.sleep(0.2)
    executions = collections.Counter(journal.read_text().split()).get(tag, 0) if journal.exists() else 0
    return {"requests": RACERS, "errors": RACERS - len(ok), "answers": len(ids), "executions": executions}


def _probe(c: httpx.Client, method: str, path: str, body: object, ids: dict[str, str]) -> str:
    """The other tenant's answer to one request naming ``ids`` (masked in the answer)."""
    b = json.loads(json.dumps(body).replace("{m}", ids["m"])) if body is not None else None
    r = c.request(method, path.format(**ids), json=b, headers=OTHER)
    text = r.text
    for v in ids.values():
        text = text.replace(v, "ID")
    return f"{r.status_code} {text}"


def cross_tenant(c: httpx.Client) -> tuple[int, list[str]]:
    """The tenant "other" against the default tenant's model, job and controller, on every route that takes an
    id: each answer must be exactly the answer for an id that was never stored (ids masked).  (checks, leaks)."""
    tiny = {"kind": "capture", "rows": 3, "cols": 3, "walls": [[1, 1]], "robot": [0, 0], "agents": [[2, 0]]}
    mid = c.post("/v1/models", json={"model": tiny}, headers=AUTH).json()["id"]
    job = c.post("/v1/solve?mode=async", json={"model_id": mid, "T": 1}, headers=AUTH).json()["id"]
    ctl = c.post("/v1/controllers", json={"model_id": mid, "T": 2}, headers=AUTH).json()
    cid, never_m, never_j, never_c = ctl["id"], "0" * 64, "0" * 32, "0" * 32
    obs = {v: "(0,0)" for v in ctl["sense_now"]}
    probes = [("GET", "/v1/models/{m}", None), ("GET", "/v1/jobs/{j}", None), ("DELETE", "/v1/jobs/{j}", None),
              ("GET", "/v1/controllers/{c}", None), ("POST", "/v1/controllers/{c}/step", {"observation": obs}),
              ("POST", "/v1/controllers/{c}/step", {"observation": obs, "token": ctl["token"]}),
              ("POST", "/v1/controllers/{c}/episodes", {}),
              ("POST", "/v1/solve", {"model_id": "{m}", "T": 1}), ("POST", "/v1/pareto", {"model_id": "{m}", "T": 1}),
              ("POST", "/v1/batch", {"items": [{"query": "solve", "model_id": "{m}", "T": 1}]}),
              ("POST", "/v1/controllers", {"model_id": "{m}", "T": 2})]
    leaks = []
    for method, path, body in probes:
        theirs = _probe(c, method, path, body, {"m": mid, "j": job, "c": cid})
        never = _probe(c, method, path, body, {"m": never_m, "j": never_j, "c": never_c})
        if theirs != never or theirs.startswith("2"):
            leaks.append(f"{method} {path}: {theirs[:80]} vs {never[:80]}")
    again = c.post("/v1/models", json={"model": tiny}, headers=OTHER)
    if again.status_code != 201:  # the same spec is a new model for another tenant
        leaks.append(f"POST /v1/models of the other tenant's spec: {again.status_code}")
    return len(probes) + 1, leaks


def run(store: str, cycles: int, n_jobs: int, rng: random.Random, database_url: str | None
        ) -> tuple[dict[str, object], list[tuple[str, list[int]]]]:
    """One fault run; (figures, hostile-input rows)."""
    work = Path(tempfile.mkdtemp(prefix=f"attnplan-fault-{store}-"))
    journal = work / "journal.txt"
    n_servers = 2 if database_url else 1
    ports = [free_port() for _ in range(n_servers)]
    procs = [start(p, work / f"data{i}", database_url) for i, p in enumerate(ports)]
    clients = [httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=60, headers=AUTH) for p in ports]
    jobs: dict[str, str] = {}  # tag -> location
    kills = {"server": 0, "solver process": 0}
    t0 = time.monotonic()
    try:
        for c in clients:
            wait_ready(c)
        for cycle in range(cycles):
            for i in range(n_jobs):
                tag = f"c{cycle}j{i}"
                seconds = round(rng.uniform(0.3, 1.5), 2)
                c = clients[i % n_servers]
                r = c.post(f"/v1/_test/sleep?mode=async&seconds={seconds}&journal={journal}&tag={tag}",
                           headers={"Idempotency-Key": tag})
                if r.status_code != 202:
                    raise SystemExit(f"submit {tag}: {r.status_code} {r.text}")
                jobs[tag] = r.headers["location"]
            time.sleep(rng.uniform(0.5, 1.5))
            k = (cycle // 2) % n_servers
            if cycle % 2 == 0:
                os.kill(procs[k].pid, signal.SIGKILL)  # a server; its solver processes die with it
                procs[k].wait(10)
                kills["server"] += 1
                procs[k] = start(ports[k], work / f"data{k}", database_url)
                wait_ready(clients[k])
            else:
                pids = solver_pids(procs[k].pid)
                if pids:
                    os.kill(rng.choice(pids), signal.SIGKILL)
                    kills["solver process"] += 1
        deadline = time.monotonic() + 300
        final: dict[str, dict[str, object]] = {}
        while time.monotonic() < deadline and len(final) < len(jobs):
            for tag, loc in jobs.items():
                if tag not in final:
                    j = clients[0].get(loc).json()
                    if j.get("status") not in ("queued", "running"):
                        final[tag] = j
            time.sleep(0.3)
        urls = [f"http://127.0.0.1:{p}" for p in ports]
        races = [concurrent_idempotency(urls, journal, f"race-{mode}", mode) for mode in ("async", "sync")]
        tenant_checks, leaks = cross_tenant(clients[-1])
        hostile_rows = hostile(clients[-1])
    finally:
        for c in clients:
            c.close()
        for p in procs:
            kill_group(p)
    done = collections.Counter(line.strip() for line in journal.read_text().splitlines()) if journal.exists() \
        else collections.Counter()
    statuses = collections.Counter(str(j.get("status")) for j in final.values())
    attempts = collections.Counter(int(j.get("attempts", 0)) for j in final.values())  # type: ignore[call-overload]
    figures: dict[str, object] = {
        "store": "SQLite, one server" if not database_url else "PostgreSQL, two replicas",
        "kills": f"{kills['server']} / {kills['solver process']}", "submitted": len(jobs),
        "succeeded": statuses.get("succeeded", 0), "lost": len(jobs) - statuses.get("succeeded", 0),
        "duplicated": sum(1 for n in done.values() if n > 1), "unfinished": len(jobs) - len(final),
        "attempts": ", ".join(f"{k}: {v}" for k, v in sorted(attempts.items())),
        "seconds": round(time.monotonic() - t0),
        "races": races, "race_bad": sum(r["errors"] + (r["answers"] != 1) + (r["executions"] != 1) for r in races),
        "tenant_checks": tenant_checks, "leaks": leaks}
    return figures, hostile_rows


# A model spec is an object in the document (its kind-specific content is validated by the solver, with a JSON
# pointer), so a schema-valid request may still be a 422 (as tests/service/test_openapi.py tells schemathesis).
FUZZ_CONFIG = """[checks.positive_data_acceptance]
expected-statuses = ["2xx", "401", "403", "404", "409", "422", "429"]
"""


def fuzz(examples: int, seed: int) -> list[dict[str, object]]:
    """schemathesis (every check, every phase) against one live server with two tenants, once with each tenant's
    token; small limits keep each case cheap (paper-4x4 is over the state limit: its cases are 422s)."""
    work = Path(tempfile.mkdtemp(prefix="attnplan-fuzz-"))
    (work / "schemathesis.toml").write_text(FUZZ_CONFIG)
    port = free_port()
    proc = start(port, work / "data", None, ATTNPLAN_MAX_T="3", ATTNPLAN_MAX_STATES="1000",
                 ATTNPLAN_MAX_EPISODES="500", ATTNPLAN_WARM_PRESETS="[]")
    out: list[dict[str, object]] = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60, headers=AUTH) as c:
            wait_ready(c)
        for i, (tenant, token) in enumerate((("default", TOKEN), ("other", OTHER_TOKEN))):
            r = subprocess.run([str(Path(sys.executable).parent / "schemathesis"), "--config-file",
                                str(work / "schemathesis.toml"), "run", str(ROOT / "openapi" / "openapi.json"),
                                "--url", f"http://127.0.0.1:{port}", "-H", f"Authorization: Bearer {token}",
                                "--checks", "all", "-n", str(examples), "--seed", str(seed + i)],
                               capture_output=True, text=True, timeout=1800, cwd=work)
            m = re.search(r"(\d+) generated, (\d+) passed", r.stdout)
            generated, passed = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
            out.append({"tenant": tenant, "seed": seed + i, "generated": generated, "passed": passed,
                        "failed": generated - passed if r.returncode == 0 else max(1, generated - passed),
                        "exit": r.returncode})
    finally:
        kill_group(proc)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=6)
    ap.add_argument("--jobs", type=int, default=6, help="jobs submitted per cycle")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--store", choices=["sqlite", "postgres", "both"], default="both")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out" / "fault.md")
    ap.add_argument("--fuzz", type=int, default=0, metavar="N",
                    help="also run schemathesis (all checks, N examples an operation) with each tenant's token")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    rows: list[dict[str, object]] = []
    hostile_rows: list[tuple[str, list[int]]] = []
    skipped = ""
    if args.store in ("sqlite", "both"):
        fig, hostile_rows = run("sqlite", args.cycles, args.jobs, rng, None)
        rows.append(fig)
    if args.store in ("postgres", "both"):
        sys.path.insert(0, str(ROOT))
        from tests.service import pg

        reason = pg.why_not()
        if reason is not None:
            skipped = f"PostgreSQL not run: {reason}"
        else:
            with pg.postgres_server() as url:
                fig, more = run("postgres", args.cycles, args.jobs, rng, pg.fresh_database(url, "fault"))
            rows.append(fig)
            hostile_rows = hostile_rows or more
    fuzzed = fuzz(args.fuzz, args.seed) if args.fuzz > 0 else []
    server_errors = sum(1 for _, codes in hostile_rows for s in codes if s >= 500)
    lines = [
        "# Service fault run", "",
        f"Command: `.venv/bin/python benchmarks/fault_service.py --cycles {args.cycles} --jobs {args.jobs} "
        f"--seed {args.seed} --store {args.store}{f' --fuzz {args.fuzz}' if args.fuzz else ''}` "
        "(two solver processes per server, loopback only).", "",
        "| store | kill -9 (server / solver process) | jobs submitted | succeeded | lost | duplicate executions | "
        "not finished in 300 s | attempts used: jobs | run s |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {f['store']} | {f['kills']} | {f['submitted']} | {f['succeeded']} | {f['lost']} | {f['duplicated']} | "
          f"{f['unfinished']} | {f['attempts']} | {f['seconds']} |" for f in rows],
        *([skipped, ""] if skipped else [""]),
        f"## Concurrent idempotency: {RACERS} requests with one Idempotency-Key at once, each over its own "
        "connection (spread over the replicas)", "",
        "| store | mode | requests | errors | distinct answers | executions |", "|---|---|---|---|---|---|",
        *[f"| {f['store']} | {mode} | {r['requests']} | {r['errors']} | {r['answers']} | {r['executions']} |"
          for f in rows for mode, r in zip(("async (202, one job)", "sync (200, one answer)"), f["races"])],  # type: ignore[call-overload]
        "", "## Cross-tenant: another tenant against a tenant's model, job and controller", "",
        "| store | checks | leaks (an answer that differs from that for an id never stored) |", "|---|---|---|",
        *[f"| {f['store']} | {f['tenant_checks']} | {len(f['leaks']) or 0}"  # type: ignore[arg-type]
          f"{': ' + '; '.join(f['leaks']) if f['leaks'] else ''} |" for f in rows],  # type: ignore[arg-type]
        "",
        "A duplicate execution is a task that ran to completion twice (its solver process finished, but its server "
        "died before recording the result, so it ran again).", "",
        *([f"## schemathesis: one server with two tenants, all checks, every phase, {args.fuzz} examples an "
           "operation, once with each tenant's token", "",
           "| tenant | seed | cases generated | passed | failed | exit code |", "|---|---|---|---|---|---|",
           *[f"| {f['tenant']} | {f['seed']} | {f['generated']} | {f['passed']} | {f['failed']} | {f['exit']} |"
             for f in fuzzed], ""] if fuzzed else []),
        f"## Hostile inputs: {sum(len(c) for _, c in hostile_rows)} requests in {len(hostile_rows)} classes, "
        f"{server_errors} x 5xx", "",
        "| class | status codes |", "|---|---|",
        *[f"| {name} | {', '.join(str(s) for s in codes)} |" for name, codes in hostile_rows], ""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    bad = sum(int(f["lost"]) + int(f["duplicated"]) + int(f["race_bad"]) + len(f["leaks"])  # type: ignore[call-overload, arg-type]
              for f in rows) + server_errors + sum(int(f["failed"]) for f in fuzzed)  # type: ignore[call-overload]
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
