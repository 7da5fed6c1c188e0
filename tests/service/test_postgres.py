"""The PostgreSQL store: same schema and semantics as SQLite; two server replicas share models and jobs; a job
runs once when replicas race for it; a replica killed mid-job -> the other one finishes it.  A real server is
started by the tests (tests/service/pg.py); only where PostgreSQL cannot be found do they skip, saying why."""

from __future__ import annotations

import collections
import os
import signal
import subprocess
import time
from collections.abc import Iterator

import httpx
import pytest

from service.store import MIGRATIONS, IdempotencyKey, Store
from service.store_pg import PostgresStore, open_store

from . import pg
from .support import TINY, free_port, start_uvicorn, wait_job, wait_ready

REASON = pg.why_not()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"PostgreSQL tests skipped: {REASON}")


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    with pg.postgres_server() as url:
        yield url


def test_same_schema_version_and_columns(server, tmp_path) -> None:
    url = pg.fresh_database(server, "schema")
    s = PostgresStore(url)
    assert s.schema_version() == len(MIGRATIONS)  # the one list, in PostgreSQL's dialect
    assert PostgresStore(url).schema_version() == len(MIGRATIONS)  # a second replica: no-op
    lite = Store(tmp_path / "s.sqlite3")
    pg_cols = {r["column_name"] for r in s._conn().execute(
        "SELECT column_name FROM information_schema.columns WHERE table_name = 'jobs'").fetchall()}
    lite_cols = {r["name"] for r in lite._conn().execute("PRAGMA table_info(jobs)").fetchall()}
    assert pg_cols == lite_cols


def test_ownership_rules_as_on_sqlite(server) -> None:
    url = pg.fresh_database(server, "ownership")
    a, b = PostgresStore(url), PostgresStore(url)
    a.register()
    b.register()
    jid = a.create_job("solve", {}, {"op": "solve"})
    assert a.mark_running(jid)
    a._release(a.instance, "interrupted")
    (claimed,) = b.claim_queued(5)
    assert claimed["id"] == jid and a.claim_queued(5) == []
    a.finish(jid, "succeeded", {"late": True})
    assert b.get_job(jid)["status"] == "queued"
    assert b.mark_running(jid)
    b.finish(jid, "succeeded", {"ok": True})
    b.finish(jid, "failed", None, None, "crashed")
    job = b.get_job(jid)
    assert (job["status"], job["result"], job["attempts"]) == ("succeeded", {"ok": True}, 2)
    assert a.put_model("t", "m", {"kind": "capture"}, {}) and not b.put_model("t", "m", {}, {})
    assert b.get_model("t", "m")["spec"] == {"kind": "capture"}
    assert b.get_model("u", "m") is None and b.put_model("u", "m", {}, {})  # another tenant's is another row
    key = IdempotencyKey("t", "/v1/solve", "k", "h")
    assert a.claim_key(key) is None and a.complete_key(key, 200, {"x": 1})
    assert b.claim_key(IdempotencyKey("t", "/v1/solve", "k", "other"))["response"] == {"x": 1}
    assert b.claim_key(IdempotencyKey("t", "/v1/pareto", "k", "other")) is None  # per route


def test_racing_claims_take_each_job_once(server) -> None:
    from concurrent.futures import ThreadPoolExecutor

    url = pg.fresh_database(server, "race")
    stores = [PostgresStore(url) for _ in range(4)]
    ids = [stores[0].create_job("solve", {}, {"op": "solve"}) for _ in range(40)]
    stores[0]._release(stores[0].instance, "interrupted")  # all free

    def grab(s: PostgresStore) -> list[str]:
        got: list[str] = []
        while True:
            batch = s.claim_queued(3)
            if not batch:
                return got
            got += [j["id"] for j in batch]

    with ThreadPoolExecutor(4) as ex:
        taken = [i for got in ex.map(grab, stores) for i in got]
    assert sorted(taken) == sorted(ids)  # every job claimed, none twice


def test_open_store_checks_the_url(tmp_path) -> None:
    with pytest.raises(RuntimeError, match="postgresql://"):
        open_store("mysql://x", tmp_path / "s", 1.0)
    assert isinstance(open_store(None, tmp_path / "s.sqlite3", 1.0), Store)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(10)


def test_two_replicas_share_jobs_and_survive_a_kill(server, tmp_path) -> None:
    url = pg.fresh_database(server, "replicas")
    journal = tmp_path / "journal.txt"
    env = {"ATTNPLAN_DATABASE_URL": url, "ATTNPLAN_DISPATCH_S": "0.2", "ATTNPLAN_JOB_MAX_ATTEMPTS": "5"}
    ports = [free_port(), free_port()]
    procs = [start_uvicorn(p, tmp_path / f"r{i}", **env) for i, p in enumerate(ports)]
    try:
        a, b = (httpx.Client(base_url=f"http://127.0.0.1:{p}", timeout=30) for p in ports)
        wait_ready(a)
        wait_ready(b)
        mid = a.post("/v1/models", json={"model": TINY}).json()["id"]
        assert b.get(f"/v1/models/{mid}").status_code == 200  # models are shared
        locations = []
        for i in range(8):
            c = a if i % 2 == 0 else b
            r = c.post(f"/v1/_test/sleep?mode=async&seconds=1.0&journal={journal}&tag=t{i}")
            assert r.status_code == 202
            locations.append(r.headers["location"])
        time.sleep(0.5)
        _kill_group(procs[0])  # replica a dies with its jobs running
        for loc in locations:  # b sees every job (a's included) and finishes them
            job = wait_job(b, loc, timeout=120)
            assert job["status"] == "succeeded", job
        counts = collections.Counter(journal.read_text().split())
        assert set(counts) == {f"t{i}" for i in range(8)}
        assert max(counts.values()) == 1, counts  # none ran to completion twice
        job = b.post("/v1/solve?mode=async", json={"model_id": mid, "T": 1})
        assert wait_job(b, job.headers["location"])["status"] == "succeeded"
    finally:
        for p in procs:
            _kill_group(p)
