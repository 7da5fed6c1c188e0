"""The store's versioned migrations and its job ownership rules (no server needed)."""

from __future__ import annotations

import json
import sqlite3

from service.store import MIGRATIONS, Store


def test_a_first_schema_file_is_migrated_and_keeps_its_jobs(tmp_path) -> None:
    path = tmp_path / "old.sqlite3"
    c = sqlite3.connect(path)
    c.executescript(MIGRATIONS[0].sqlite)  # as the first version of the service wrote it (user_version 0)
    c.execute("INSERT INTO jobs(id, kind, status, request, result, owner, created, finished) "
              "VALUES ('j1', 'solve', 'succeeded', '{}', ?, 'old', 1.0, 2.0)", (json.dumps({"status": "optimal"}),))
    c.execute("INSERT INTO models(id, spec, summary, created) VALUES ('m1', '{}', '{}', 1.0)")
    c.commit()
    c.close()
    store = Store(path)
    assert store.schema_version() == len(MIGRATIONS) == 4
    assert store._conn().execute("SELECT COUNT(*) FROM controllers").fetchone()[0] == 0  # migration 4
    job = store.get_job("j1")
    assert job is not None and job["status"] == "succeeded" and job["result"] == {"status": "optimal"}
    assert job["attempts"] == 0 and job["task"] is None
    assert Store(path).schema_version() == 4  # opening again is a no-op
    assert store.get_model("", "m1") is not None  # a model stored before tenants: the anonymous tenant's
    assert store.get_model("alice", "m1") is None


def test_only_the_owner_records_an_outcome_and_only_once(tmp_path) -> None:
    a, b = Store(tmp_path / "s.sqlite3"), Store(tmp_path / "s.sqlite3")
    a.register()
    b.register()
    jid = a.create_job("solve", {}, {"op": "solve"})
    assert a.mark_running(jid)
    a._release(a.instance, "interrupted")  # as if a died: the job is free again
    assert a.get_job(jid)["status"] == "queued" and a.get_job(jid)["owner"] is None
    (claimed,) = b.claim_queued(5)
    assert claimed["id"] == jid and a.claim_queued(5) == []  # claimed once
    a.finish(jid, "succeeded", {"late": True})  # a's late answer is dropped
    assert b.get_job(jid)["status"] == "queued"
    assert b.mark_running(jid)
    b.finish(jid, "succeeded", {"ok": True})
    b.finish(jid, "failed", None, None, "crashed")  # a succeeded result is never overwritten
    job = b.get_job(jid)
    assert (job["status"], job["result"], job["attempts"]) == ("succeeded", {"ok": True}, 2)


def test_running_job_out_of_attempts_fails_with_the_reason(tmp_path) -> None:
    s = Store(tmp_path / "s.sqlite3")
    jid = s.create_job("solve", {}, {"op": "solve"}, max_attempts=1)
    assert s.mark_running(jid)
    assert not s.requeue(jid, "crashed")
    s._release(s.instance, "interrupted")
    job = s.get_job(jid)
    assert (job["status"], job["reason"]) == ("failed", "interrupted")
