"""Embedded SQLite store (WAL mode) of jobs, stored models and idempotency keys; it survives a restart.

Several server processes (uvicorn workers) may share one file.  Each process registers itself as an *instance*
and beats a heartbeat.  Jobs are durable: a job is a row with its solver task; the instance that *owns* it runs
it.  When an instance dies (its pid is gone on this host, its pid was taken by a newer instance, or its heartbeat
is stale) its queued jobs are released (owner NULL) and its running jobs are re-queued with their attempt counted;
a job that has used its attempts ends ``failed`` with the last reason.  Any live instance claims released jobs
(``claim_queued``, one atomic ``BEGIN IMMEDIATE`` transaction), so queued work survives a crash and runs after a
restart, and a job runs at most once at a time: a result is recorded only by the job's current owner while it is
``running``, and a ``succeeded`` result is never overwritten.

Schema changes are versioned migrations (``PRAGMA user_version``), applied in order at start-up.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Migration:
    """One step of the schema, written once for each store's dialect: the one list both stores apply in order
    (SQLite counts them in ``PRAGMA user_version``, PostgreSQL in its ``schema_version`` table), so both always
    stand at the same version.  PostgreSQL's types: DOUBLE PRECISION for Unix times (its REAL is 4 bytes)."""

    why: str
    sqlite: str
    postgres: str


_CONTROLLERS = """
CREATE TABLE IF NOT EXISTS controllers (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,              -- who created it (the bearer token's tenant; '' when anonymous)
    source TEXT NOT NULL,              -- JSON of the solver task's model source
    definition TEXT NOT NULL,          -- JSON: T, weights | budget, randomization, seed
    info TEXT NOT NULL,                -- JSON of the controller's description (answered by GET)
    model_id TEXT NOT NULL,
    state TEXT NOT NULL,               -- JSON of the option state of the stateful episode
    version INTEGER NOT NULL,          -- bumped by every stateful write (conditional update)
    created DOUBLE PRECISION NOT NULL,
    updated DOUBLE PRECISION NOT NULL
)
"""

MIGRATIONS: tuple[Migration, ...] = (
    Migration("the first schema",
              sqlite="""
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    request TEXT NOT NULL,             -- JSON of the request
    result TEXT,                       -- JSON of the response body, once succeeded
    error TEXT,                        -- JSON problem document, once failed
    reason TEXT,                       -- short reason of a terminal state
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    owner TEXT NOT NULL,
    created REAL NOT NULL,
    started REAL,
    finished REAL
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs(status);
CREATE TABLE IF NOT EXISTS instances (
    id TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    heartbeat REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS models (
    id TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    summary TEXT NOT NULL,
    created REAL NOT NULL
);
""",
              postgres="SELECT 1"),
    Migration("durable jobs (the solver task, attempts, a nullable owner), tenants, idempotency keys",
              sqlite="""
CREATE TABLE jobs_v2 (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,              -- queued | running | succeeded | failed | cancelled | timed_out | rejected
    progress REAL NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    request TEXT NOT NULL,
    task TEXT,                         -- JSON of the solver task (to run it again after a crash)
    result TEXT,
    error TEXT,
    reason TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    owner TEXT,                        -- instance running or about to run it; NULL: free to be claimed
    tenant TEXT NOT NULL DEFAULT '',
    attempts INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL DEFAULT 3,
    created REAL NOT NULL,
    started REAL,
    finished REAL
);
INSERT INTO jobs_v2(id, kind, status, progress, message, request, result, error, reason, cancel_requested, owner,
                    created, started, finished)
    SELECT id, kind, status, progress, message, request, result, error, reason, cancel_requested, owner, created,
           started, finished FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_v2 RENAME TO jobs;
CREATE INDEX jobs_status ON jobs(status, owner);
CREATE TABLE idempotency (
    tenant TEXT NOT NULL,
    key TEXT NOT NULL,
    route TEXT NOT NULL,
    body_hash TEXT NOT NULL,
    job_id TEXT,                       -- the job it created (async), or
    status_code INTEGER,               -- the answer it got (sync)
    response TEXT,
    created REAL NOT NULL,
    PRIMARY KEY (tenant, key)
);
""",
              postgres="""
CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    progress DOUBLE PRECISION NOT NULL DEFAULT 0,
    message TEXT NOT NULL DEFAULT '',
    request TEXT NOT NULL,
    task TEXT,
    result TEXT,
    error TEXT,
    reason TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    owner TEXT,
    tenant TEXT NOT NULL DEFAULT '',
    attempts INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL DEFAULT 3,
    created DOUBLE PRECISION NOT NULL,
    started DOUBLE PRECISION,
    finished DOUBLE PRECISION
);
CREATE INDEX jobs_status ON jobs(status, owner);
CREATE TABLE instances (
    id TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    heartbeat DOUBLE PRECISION NOT NULL
);
CREATE TABLE models (
    id TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    summary TEXT NOT NULL,
    created DOUBLE PRECISION NOT NULL
);
CREATE TABLE idempotency (
    tenant TEXT NOT NULL,
    key TEXT NOT NULL,
    route TEXT NOT NULL,
    body_hash TEXT NOT NULL,
    job_id TEXT,
    status_code INTEGER,
    response TEXT,
    created DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (tenant, key)
);
"""),
    Migration("every stored object has an owner; idempotency keys per tenant *and route*, claimed by their "
              "unique index",
              sqlite="""
CREATE TABLE idempotency_v3 (
    tenant TEXT NOT NULL,
    route TEXT NOT NULL,
    key TEXT NOT NULL,
    body_hash TEXT NOT NULL,
    state TEXT NOT NULL,               -- pending (a synchronous request holds it) | done
    owner TEXT,                        -- the instance holding a pending claim (released if it dies)
    job_id TEXT,                       -- the job it created, or
    status_code INTEGER,               -- the answer it got
    response TEXT,
    created REAL NOT NULL,
    PRIMARY KEY (tenant, route, key)
);
INSERT INTO idempotency_v3(tenant, route, key, body_hash, state, job_id, status_code, response, created)
    SELECT tenant, route, key, body_hash, 'done', job_id, status_code, response, created FROM idempotency;
DROP TABLE idempotency;
ALTER TABLE idempotency_v3 RENAME TO idempotency;
CREATE TABLE models_v3 (
    tenant TEXT NOT NULL,
    id TEXT NOT NULL,
    spec TEXT NOT NULL,
    summary TEXT NOT NULL,
    created REAL NOT NULL,
    PRIMARY KEY (tenant, id)
);
INSERT INTO models_v3(tenant, id, spec, summary, created) SELECT '', id, spec, summary, created FROM models;
DROP TABLE models;
ALTER TABLE models_v3 RENAME TO models;
CREATE TABLE service_keys (
    name TEXT PRIMARY KEY,
    value TEXT NOT NULL,
    created REAL NOT NULL
);
""",
              postgres="""
ALTER TABLE idempotency ADD COLUMN state TEXT NOT NULL DEFAULT 'done';
ALTER TABLE idempotency ADD COLUMN owner TEXT;
ALTER TABLE idempotency DROP CONSTRAINT idempotency_pkey;
ALTER TABLE idempotency ADD PRIMARY KEY (tenant, route, key);
ALTER TABLE models ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
ALTER TABLE models DROP CONSTRAINT models_pkey;
ALTER TABLE models ADD PRIMARY KEY (tenant, id);
CREATE TABLE service_keys (
    name TEXT PRIMARY KEY,
    value TEXT NOT NULL,
    created DOUBLE PRECISION NOT NULL
);
"""),
    Migration("the controllers table (created on first use before it had a migration: IF NOT EXISTS)",
              sqlite=_CONTROLLERS, postgres=_CONTROLLERS),
)

ACTIVE = ("queued", "running")


@dataclass(frozen=True)
class IdempotencyKey:
    """An ``Idempotency-Key`` as the store keeps it: unique per tenant and route; ``digest`` is the request's
    ``body_hash`` (the same key with another body is refused by the service)."""

    tenant: str
    route: str
    key: str
    digest: str


class ClaimLost(Exception):
    """A pending idempotency claim was taken away (its instance was taken for dead) before the request ended."""
FINISHED = ("succeeded", "failed", "cancelled", "timed_out", "rejected")


def body_hash(route: str, body: Any) -> str:
    """Hash of a request (route and canonical JSON body), for idempotency keys."""
    text = json.dumps([route, body], sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """Thread-safe access to the SQLite file (one connection per thread, WAL journal).

    ``PostgresStore`` (service/store_pg.py) runs the same statements on PostgreSQL: it overrides the connection,
    the transaction, the migrations and ``skip_locked`` only.
    """

    skip_locked = ""  # SQLite: BEGIN IMMEDIATE already serialises writers

    def __init__(self, path: Path, heartbeat_s: float = 2.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.heartbeat_s = heartbeat_s
        self.instance = uuid.uuid4().hex
        self.host = socket.gethostname()
        self._local = threading.local()
        self.migrate()

    # ---------------------------------------------------------------- plumbing
    def _conn(self) -> sqlite3.Connection:
        c = getattr(self._local, "conn", None)
        if c is None:
            c = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
            c.row_factory = sqlite3.Row
            c.execute("PRAGMA journal_mode=WAL")
            c.execute("PRAGMA synchronous=NORMAL")
            c.execute("PRAGMA busy_timeout=30000")
            self._local.conn = c
        return c

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        c = self._conn()
        c.execute("BEGIN IMMEDIATE")
        try:
            yield c
        except BaseException:
            c.execute("ROLLBACK")
            raise
        c.execute("COMMIT")

    def migrate(self) -> int:
        """Apply the migrations this file has not seen yet; return the schema version."""
        with self._tx() as c:
            version = int(c.execute("PRAGMA user_version").fetchone()[0])
            for i, script in enumerate(MIGRATIONS[version:], start=version + 1):
                for statement in [x for x in script.sqlite.split(";\n") if x.strip()]:
                    c.execute(statement)
                c.execute(f"PRAGMA user_version = {i}")
        return len(MIGRATIONS)

    def schema_version(self) -> int:
        return int(self._conn().execute("PRAGMA user_version").fetchone()[0])

    def journal_mode(self) -> str:
        return str(self._conn().execute("PRAGMA journal_mode").fetchone()[0])

    # -------------------------------------------------------------- instances
    def register(self) -> None:
        """Say this process is alive, then release the jobs of every dead instance."""
        with self._tx() as c:
            c.execute("INSERT INTO instances(id, host, pid, heartbeat) VALUES (?, ?, ?, ?) ON CONFLICT (id) DO "
                      "UPDATE SET host = excluded.host, pid = excluded.pid, heartbeat = excluded.heartbeat",
                      (self.instance, self.host, os.getpid(), time.time()))
        self.reap()

    def heartbeat(self) -> None:
        with self._tx() as c:
            c.execute("UPDATE instances SET heartbeat = ? WHERE id = ?", (time.time(), self.instance))

    def unregister(self) -> None:
        """Clean shutdown: release what this process still owns (it runs after the next start), forget us."""
        self._release(self.instance, "interrupted")
        with self._tx() as c:
            c.execute("DELETE FROM instances WHERE id = ?", (self.instance,))

    def reap(self) -> int:
        """Release the queued and re-queue the running jobs of dead instances; return how many jobs moved."""
        now = time.time()
        stale = max(5.0, 5 * self.heartbeat_s)
        rows = self._conn().execute("SELECT id, host, pid, heartbeat FROM instances").fetchall()
        dead = []
        for r in rows:
            if r["id"] == self.instance:
                continue
            same_host = r["host"] == self.host
            if (same_host and (r["pid"] == os.getpid() or not _pid_alive(r["pid"]))) or now - r["heartbeat"] > stale:
                dead.append(r["id"])
        owners = {r["owner"] for r in self._conn().execute(
            "SELECT DISTINCT owner FROM jobs WHERE status IN ('queued', 'running') AND owner IS NOT NULL").fetchall()}
        owners |= {r["owner"] for r in self._conn().execute(
            "SELECT DISTINCT owner FROM idempotency WHERE state='pending' AND owner IS NOT NULL").fetchall()}
        known = {r["id"] for r in rows}
        dead += [o for o in owners if o not in known and o != self.instance]
        n = sum(self._release(d, "interrupted") for d in dead)
        if dead:
            with self._tx() as c:
                c.executemany("DELETE FROM instances WHERE id = ?", [(d,) for d in dead])
        return n

    def _release(self, owner: str, reason: str) -> int:
        """The jobs of ``owner``: queued ones become free, running ones are re-queued (their attempt counted when
        it started) or, with no attempt left, ``failed`` with ``reason``."""
        problem = json.dumps({"type": f"https://attnplan.dev/problems/{reason}", "title": "Job did not finish",
                              "status": 503, "detail": f"the job's attempts ran out; the last one ended: {reason}"})
        with self._tx() as c:
            n = c.execute("UPDATE jobs SET status='failed', reason=?, error=?, finished=?, message=? "
                          "WHERE owner=? AND status='running' AND attempts >= max_attempts",
                          (reason, problem, time.time(), reason, owner)).rowcount
            n += c.execute("UPDATE jobs SET status='queued', owner=NULL, progress=0, message=? "
                           "WHERE owner=? AND status IN ('queued', 'running')",
                           (f"re-queued: {reason}", owner)).rowcount
            # the pending idempotency claims of the requests it was answering: a retry may run them again
            c.execute("DELETE FROM idempotency WHERE state='pending' AND owner=?", (owner,))
            return n

    def requeue(self, jid: str, reason: str) -> bool:
        """After a crash of its solver process: run the job again (any instance) if it has attempts left;
        else mark it ``failed`` with ``reason``.  True if it was re-queued."""
        with self._tx() as c:
            r = c.execute("SELECT attempts, max_attempts FROM jobs WHERE id=? AND owner=? AND status='running'",
                          (jid, self.instance)).fetchone()
            if r is None:
                return False
            if r["attempts"] < r["max_attempts"]:
                cur = c.execute("UPDATE jobs SET status='queued', owner=NULL, progress=0, message=? WHERE id=? "
                                "AND owner=? AND status='running'", (f"re-queued: {reason}", jid, self.instance))
                return bool(cur.rowcount == 1)
        return False

    def release_job(self, jid: str) -> None:
        """Give back a claimed job that this instance could not start (free for any instance)."""
        with self._tx() as c:
            c.execute("UPDATE jobs SET owner=NULL WHERE id=? AND owner=? AND status='queued'", (jid, self.instance))

    def claim_queued(self, limit: int) -> list[dict[str, Any]]:
        """Take up to ``limit`` free queued jobs (oldest first) for this instance; atomic across processes."""
        if limit <= 0:
            return []
        with self._tx() as c:
            ids = [r["id"] for r in c.execute(
                "SELECT id FROM jobs WHERE status='queued' AND owner IS NULL AND cancel_requested=0 "
                f"ORDER BY created LIMIT ?{self.skip_locked}", (limit,)).fetchall()]
            for jid in ids:
                c.execute("UPDATE jobs SET owner=? WHERE id=? AND owner IS NULL", (self.instance, jid))
        return [j for j in (self.get_job(jid) for jid in ids) if j is not None]

    def purge(self, older_than_s: float) -> int:
        with self._tx() as c:
            q = ",".join("?" * len(FINISHED))
            cur = c.execute(f"DELETE FROM jobs WHERE status IN ({q}) AND finished < ?",
                            (*FINISHED, time.time() - older_than_s))
            c.execute("DELETE FROM idempotency WHERE created < ?", (time.time() - older_than_s,))
            return cur.rowcount

    # ------------------------------------------------------------------- jobs
    def create_job(self, kind: str, request: dict[str, Any], task: dict[str, Any] | None = None,
                   tenant: str = "", max_attempts: int = 3) -> str:
        """A queued job owned by this instance (which submits it to its solver processes at once)."""
        jid, _ = self.submit_job(kind, request, task, tenant, max_attempts)
        assert jid is not None  # no key: nothing to lose
        return jid

    def delete_job(self, jid: str) -> None:
        """Undo a job nobody heard of (and the idempotency key it completed)."""
        with self._tx() as c:
            c.execute("DELETE FROM idempotency WHERE job_id = ?", (jid,))
            c.execute("DELETE FROM jobs WHERE id = ?", (jid,))

    def get_job(self, jid: str) -> dict[str, Any] | None:
        r = self._conn().execute("SELECT * FROM jobs WHERE id = ?", (jid,)).fetchone()
        if r is None:
            return None
        d = dict(r)
        for k in ("request", "task", "result", "error"):
            d[k] = json.loads(d[k]) if d[k] is not None else None
        d["cancel_requested"] = bool(d["cancel_requested"])
        return d

    def mark_running(self, jid: str) -> bool:
        """queued -> running (one more attempt); False if the job was cancelled or released meanwhile."""
        with self._tx() as c:
            cur = c.execute("UPDATE jobs SET status='running', started=?, attempts=attempts+1 WHERE id=? "
                            "AND status='queued' AND owner=? AND cancel_requested=0", (time.time(), jid,
                                                                                       self.instance))
            return cur.rowcount == 1

    def set_progress(self, jid: str, fraction: float, message: str) -> None:
        with self._tx() as c:
            c.execute("UPDATE jobs SET progress=?, message=? WHERE id=? AND status='running'",
                      (max(0.0, min(1.0, float(fraction))), message[:500], jid))

    def finish(self, jid: str, status: str, result: dict[str, Any] | None = None,
               error: dict[str, Any] | None = None, reason: str | None = None) -> None:
        with self._tx() as c:
            # Only the current owner records an outcome, and only once: a re-queued job's late result from an
            # instance that lost it is dropped (the job runs again; solves are deterministic).
            c.execute("UPDATE jobs SET status=?, result=?, error=?, reason=?, finished=?, "
                      "progress=CASE WHEN ?='succeeded' THEN 1.0 ELSE progress END "
                      "WHERE id=? AND status IN ('queued','running') AND owner=?",
                      (status, json.dumps(result) if result is not None else None,
                       json.dumps(error) if error is not None else None, reason, time.time(), status, jid,
                       self.instance))

    def request_cancel(self, jid: str) -> str | None:
        """Ask a job to stop. A queued job is cancelled at once; a running one when its owner notices.

        Returns the job's status after the request, or None if there is no such job.
        """
        with self._tx() as c:
            r = c.execute("SELECT status FROM jobs WHERE id=?", (jid,)).fetchone()
            if r is None:
                return None
            if r["status"] == "queued":
                c.execute("UPDATE jobs SET status='cancelled', reason='cancelled', cancel_requested=1, finished=? "
                          "WHERE id=?", (time.time(), jid))
                return "cancelled"
            if r["status"] == "running":
                c.execute("UPDATE jobs SET cancel_requested=1 WHERE id=?", (jid,))
            return str(r["status"])

    def cancel_requested(self, jid: str) -> bool:
        r = self._conn().execute("SELECT cancel_requested, status FROM jobs WHERE id=?", (jid,)).fetchone()
        return r is None or bool(r["cancel_requested"]) or r["status"] not in ACTIVE

    # -------------------------------------------------------------- idempotency
    # A key is claimed by the unique index (tenant, route, key) and nothing else: ``INSERT ... ON CONFLICT DO
    # NOTHING`` either makes this request its owner or finds the row of the request that got there first.  A job
    # and its key are written in one transaction (``submit_job``), so concurrent requests with one key make one
    # job.  A synchronous request holds a *pending* claim while it runs; it ends ``done`` with the answer, or is
    # deleted when the request fails (errors are not recorded) or when its instance dies (``_release``).
    @staticmethod
    def _key_row(r: Any) -> dict[str, Any] | None:
        if r is None:
            return None
        d = dict(r)
        d["response"] = json.loads(d["response"]) if d["response"] is not None else None
        return d

    def get_key(self, key: IdempotencyKey) -> dict[str, Any] | None:
        return self._key_row(self._conn().execute(
            "SELECT * FROM idempotency WHERE tenant=? AND route=? AND key=?",
            (key.tenant, key.route, key.key)).fetchone())

    def claim_key(self, key: IdempotencyKey) -> dict[str, Any] | None:
        """Claim ``key`` for a synchronous request (a pending row owned by this instance): None if this request
        now holds it, else the row that holds it already (pending or done)."""
        with self._tx() as c:
            cur = c.execute("INSERT INTO idempotency(tenant, route, key, body_hash, state, owner, created) "
                            "VALUES (?, ?, ?, ?, 'pending', ?, ?) ON CONFLICT (tenant, route, key) DO NOTHING",
                            (key.tenant, key.route, key.key, key.digest, self.instance, time.time()))
            if cur.rowcount == 1:
                return None
            return self._key_row(c.execute("SELECT * FROM idempotency WHERE tenant=? AND route=? AND key=?",
                                           (key.tenant, key.route, key.key)).fetchone())

    def complete_key(self, key: IdempotencyKey, status_code: int, response: Any) -> bool:
        """Record the answer of the pending claim this instance holds; False if it lost the claim meanwhile."""
        with self._tx() as c:
            cur = c.execute("UPDATE idempotency SET state='done', owner=NULL, status_code=?, response=? "
                            "WHERE tenant=? AND route=? AND key=? AND state='pending' AND owner=?",
                            (status_code, json.dumps(response), key.tenant, key.route, key.key, self.instance))
            return cur.rowcount == 1

    def release_key(self, key: IdempotencyKey) -> None:
        """Forget the pending claim this instance holds (the request failed: a retry may succeed)."""
        with self._tx() as c:
            c.execute("DELETE FROM idempotency WHERE tenant=? AND route=? AND key=? AND state='pending' "
                      "AND owner=?", (key.tenant, key.route, key.key, self.instance))

    def submit_job(self, kind: str, request: dict[str, Any], task: dict[str, Any] | None = None,
                   tenant: str = "", max_attempts: int = 3, key: IdempotencyKey | None = None,
                   held: bool = False) -> tuple[str | None, dict[str, Any] | None]:
        """A queued job owned by this instance, and its idempotency key in the same transaction: ``(job id,
        None)``; or ``(None, row)`` when another request claimed the key first (no job is made).  ``held``: this
        request holds the key's pending claim (a synchronous request that became a job), which the job completes;
        if the claim was lost meanwhile (its instance was taken for dead) no job is made either."""
        jid = uuid.uuid4().hex
        now = time.time()
        with self._tx() as c:
            if key is not None and held:
                cur = c.execute("UPDATE idempotency SET state='done', owner=NULL, job_id=? WHERE tenant=? AND "
                                "route=? AND key=? AND state='pending' AND owner=?",
                                (jid, key.tenant, key.route, key.key, self.instance))
                if cur.rowcount != 1:
                    raise ClaimLost(f"the claim of Idempotency-Key {key.key!r} was lost")
            elif key is not None:
                cur = c.execute("INSERT INTO idempotency(tenant, route, key, body_hash, state, job_id, created) "
                                "VALUES (?, ?, ?, ?, 'done', ?, ?) ON CONFLICT (tenant, route, key) DO NOTHING",
                                (key.tenant, key.route, key.key, key.digest, jid, now))
                if cur.rowcount != 1:
                    return None, self._key_row(c.execute(
                        "SELECT * FROM idempotency WHERE tenant=? AND route=? AND key=?",
                        (key.tenant, key.route, key.key)).fetchone())
            c.execute("INSERT INTO jobs(id, kind, status, request, task, owner, tenant, max_attempts, created) "
                      "VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?)",
                      (jid, kind, json.dumps(request), json.dumps(task) if task is not None else None, self.instance,
                       tenant, max_attempts, now))
        return jid, None

    def count_active(self, tenant: str | None = None) -> int:
        if tenant is None:
            return int(self._conn().execute(
                "SELECT COUNT(*) AS n FROM jobs WHERE status IN ('queued','running')").fetchone()["n"])
        return int(self._conn().execute(
            "SELECT COUNT(*) AS n FROM jobs WHERE status IN ('queued','running') AND tenant=?",
            (tenant,)).fetchone()["n"])

    # ----------------------------------------------------------------- models
    def put_model(self, tenant: str, mid: str, spec: dict[str, Any], summary: dict[str, Any]) -> bool:
        """Store a tenant's model; True if it was new for this tenant (another tenant's copy is another row)."""
        with self._tx() as c:
            cur = c.execute("INSERT INTO models(tenant, id, spec, summary, created) VALUES (?, ?, ?, ?, ?) "
                            "ON CONFLICT (tenant, id) DO NOTHING",
                            (tenant, mid, json.dumps(spec), json.dumps(summary), time.time()))
            return cur.rowcount == 1

    def get_model(self, tenant: str, mid: str) -> dict[str, Any] | None:
        """A tenant's stored model (None for another tenant's: it does not exist for this one)."""
        r = self._conn().execute("SELECT * FROM models WHERE tenant=? AND id=?", (tenant, mid)).fetchone()
        if r is None:
            return None
        return {"id": r["id"], "spec": json.loads(r["spec"]), "summary": json.loads(r["summary"]),
                "created": r["created"]}

    # ------------------------------------------------------------------ keys
    def service_key(self, name: str) -> str:
        """A random secret shared by every process on this store (made once: the first writer wins)."""
        with self._tx() as c:
            c.execute("INSERT INTO service_keys(name, value, created) VALUES (?, ?, ?) ON CONFLICT (name) "
                      "DO NOTHING", (name, secrets.token_urlsafe(32), time.time()))
            return str(c.execute("SELECT value FROM service_keys WHERE name=?", (name,)).fetchone()["value"])

    def close(self) -> None:
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()
            self._local.conn = None
