"""Idempotency keys are claimed by the store's unique index, in the transaction that makes the job: 50 requests
with one key, sent at once over 50 connections, make one job row and one execution, on SQLite (one server) and
on PostgreSQL (two replicas); every one of them answers that job.  Synchronous requests with one key run once
and the others answer the first one's answer."""

from __future__ import annotations

import collections
import os
import signal
import sqlite3
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.store import IdempotencyKey, Store

from . import pg
from .support import free_port, start_uvicorn, wait_job, wait_ready

N = 50


@contextmanager
def servers(tmp: Path, n: int, **env: str) -> Iterator[list[str]]:
    """``n`` real server processes on 127.0.0.1 sharing one store; their base URLs."""
    ports = [free_port() for _ in range(n)]
    procs = [start_uvicorn(p, tmp / f"r{i}" if n > 1 else tmp, **env) for i, p in enumerate(ports)]
    try:
        urls = [f"http://127.0.0.1:{p}" for p in ports]
        for u in urls:
            with httpx.Client(base_url=u, timeout=30) as c:
                wait_ready(c)
        yield urls
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(10)


def at_once(urls: list[str], path: str, headers: dict[str, str]) -> list[httpx.Response]:
    """``N`` POSTs of ``path``, each over its own connection (its own client), spread over the servers."""
    def one(i: int) -> httpx.Response:
        with httpx.Client(base_url=urls[i % len(urls)], timeout=90) as c:
            return c.post(path, headers=headers)

    with ThreadPoolExecutor(N) as ex:
        return list(ex.map(one, range(N)))


def journal_counts(journal: Path) -> collections.Counter[str]:
    return collections.Counter(journal.read_text().split()) if journal.exists() else collections.Counter()


def check_one_job(urls: list[str], responses: list[httpx.Response], journal: Path) -> str:
    assert [r.status_code for r in responses] == [202] * N, [r.text for r in responses if r.status_code != 202]
    ids = {r.json()["id"] for r in responses}
    assert len(ids) == 1, ids  # every request answers the one job
    with httpx.Client(base_url=urls[0], timeout=30) as c:
        assert wait_job(c, f"/v1/jobs/{ids.pop()}")["status"] == "succeeded"
    assert journal_counts(journal) == {"k": 1}  # one execution
    return str(responses[0].json()["id"])


def test_concurrent_async_submits_make_one_job_on_sqlite(tmp_path) -> None:
    journal = tmp_path / "journal.txt"
    with servers(tmp_path, 1) as urls:
        responses = at_once(urls, f"/v1/_test/sleep?mode=async&seconds=0.3&journal={journal}&tag=k",
                            {"Idempotency-Key": "race-1"})
        check_one_job(urls, responses, journal)
    db = sqlite3.connect(tmp_path / "attnplan.sqlite3")
    assert db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 1
    assert db.execute("SELECT COUNT(*) FROM idempotency").fetchone()[0] == 1


def test_concurrent_sync_requests_run_once_and_share_the_answer(tmp_path) -> None:
    journal = tmp_path / "journal.txt"
    with servers(tmp_path, 1) as urls:
        responses = at_once(urls, f"/v1/_test/sleep?seconds=0.5&journal={journal}&tag=k",
                            {"Idempotency-Key": "race-2"})
        assert [r.status_code for r in responses] == [200] * N, [r.text for r in responses if r.status_code != 200]
        assert {r.text for r in responses} == {responses[0].text}
        assert sum(r.headers.get("idempotent-replayed") == "true" for r in responses) == N - 1
        assert journal_counts(journal) == {"k": 1}
        # a failed request leaves no record: the key is free for a retry that succeeds
        with httpx.Client(base_url=urls[0], timeout=30) as c:
            bad = c.post("/v1/_test/sleep?seconds=0.1&crash_marker=always", headers={"Idempotency-Key": "k3"})
            assert bad.status_code == 503, bad.text
    db = sqlite3.connect(tmp_path / "attnplan.sqlite3")
    assert db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 0
    assert db.execute("SELECT key, state FROM idempotency").fetchall() == [("race-2", "done")]


def test_the_store_claims_a_key_once_across_connections(tmp_path) -> None:
    """The store alone, 50 threads each with its own Store (connection): one job, 49 answers of the winner."""
    path = tmp_path / "s.sqlite3"
    Store(path)
    key = IdempotencyKey("t", "/v1/solve", "k", "digest")

    def one(_: int) -> tuple[str | None, dict[str, Any] | None]:
        return Store(path).submit_job("solve", {}, {"op": "solve"}, "t", key=key)

    with ThreadPoolExecutor(N) as ex:
        results = list(ex.map(one, range(N)))
    made = [jid for jid, _ in results if jid is not None]
    assert len(made) == 1
    assert {seen["job_id"] for _, seen in results if seen is not None} == set(made)
    assert Store(path)._conn().execute("SELECT COUNT(*) AS n FROM jobs").fetchone()["n"] == 1


def test_a_pending_claim_of_a_dead_instance_is_released(tmp_path) -> None:
    path = tmp_path / "s.sqlite3"
    a = Store(path)
    a.register()
    key = IdempotencyKey("t", "/v1/solve", "k", "digest")
    assert a.claim_key(key) is None
    b = Store(path)
    assert b.claim_key(key)["state"] == "pending"  # held by a
    b.register()  # a newer instance with a's pid: a is taken for dead, and its claim goes (a retry may run)
    assert b.claim_key(key) is None
    assert not a.complete_key(key, 200, {})  # a lost it


PG_REASON = pg.why_not()


@pytest.mark.skipif(PG_REASON is not None, reason=f"PostgreSQL tests skipped: {PG_REASON}")
def test_concurrent_async_submits_make_one_job_on_two_postgres_replicas(tmp_path) -> None:
    journal = tmp_path / "journal.txt"
    with pg.postgres_server() as server:
        url = pg.fresh_database(server, "idempotency")
        with servers(tmp_path, 2, ATTNPLAN_DATABASE_URL=url) as urls:
            responses = at_once(urls, f"/v1/_test/sleep?mode=async&seconds=0.3&journal={journal}&tag=k",
                                {"Idempotency-Key": "race-pg"})
            check_one_job(urls, responses, journal)
            sync = at_once(urls, f"/v1/_test/sleep?seconds=0.5&journal={journal}&tag=s",
                           {"Idempotency-Key": "race-pg-sync"})
            assert [r.status_code for r in sync] == [200] * N, [r.text for r in sync if r.status_code != 200]
            assert journal_counts(journal) == {"k": 1, "s": 1}
        import psycopg

        with psycopg.connect(url) as c:
            assert c.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 1
            assert c.execute("SELECT COUNT(*) FROM idempotency").fetchone()[0] == 2



def test_a_job_request_meets_a_running_synchronous_one_with_its_key(tmp_path) -> None:
    """The same key and body, first synchronous (still running), then ?mode=async: a 409 while the first holds
    the key, then the first one's answer."""
    with servers(tmp_path, 1) as urls, httpx.Client(base_url=urls[0], timeout=60) as c, \
            ThreadPoolExecutor(1) as pool:
        key = {"Idempotency-Key": "mixed"}
        first = pool.submit(c.post, "/v1/_test/sleep?seconds=1.5", headers=key)
        deadline = time.monotonic() + 30
        db = sqlite3.connect(tmp_path / "attnplan.sqlite3")
        while db.execute("SELECT COUNT(*) FROM idempotency WHERE state='pending'").fetchone()[0] == 0:
            assert time.monotonic() < deadline, "the first request never held its key"
            time.sleep(0.02)
        busy = c.post("/v1/_test/sleep?seconds=1.5&mode=async", headers=key)
        assert busy.status_code == 409 and "idempotency-key-in-use" in busy.json()["type"], busy.text
        assert first.result().status_code == 200
        again = c.post("/v1/_test/sleep?seconds=1.5&mode=async", headers=key)
        assert again.status_code == 200 and again.json() == first.result().json()
