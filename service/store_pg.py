"""The PostgreSQL store: the same schema, statements and semantics as the SQLite ``Store``, for several server
replicas (on one host or many) sharing models and jobs.

Selected by ``ATTNPLAN_DATABASE_URL=postgresql://...``.  Only the plumbing differs: a psycopg connection per
thread, ``BEGIN``/``COMMIT`` transactions, ``?`` placeholders written as ``%s``, versioned migrations in a
``schema_version`` table under an advisory lock (replicas starting together migrate once), and
``FOR UPDATE SKIP LOCKED`` when replicas race to claim queued jobs: a queued job row is locked by the one replica
that claims it and skipped by the others, so each job is claimed once (PostgreSQL's own queue primitive; a queue
library such as procrastinate or pgqueuer would bring its own job table and worker model, while here the job row
is the service's own record with its result, attempts and tenant).
"""

from __future__ import annotations

import socket
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from .store import MIGRATIONS, Store

_MIGRATION_LOCK = 0x617474_6E706C  # pg_advisory_xact_lock key ("attnpl")


class _Connection:
    """A psycopg connection that takes the SQLite store's statements (``?`` placeholders)."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def execute(self, sql: str, params: tuple[Any, ...] | list[Any] = ()) -> Any:
        return self.conn.execute(sql.replace("?", "%s"), tuple(params))

    def executemany(self, sql: str, seq: list[tuple[Any, ...]]) -> None:
        with self.conn.cursor() as cur:
            cur.executemany(sql.replace("?", "%s"), seq)

    def close(self) -> None:
        self.conn.close()


class PostgresStore(Store):
    """``Store`` on PostgreSQL (``url``: a libpq connection string, ``postgresql://user@host:port/db``)."""

    skip_locked = " FOR UPDATE SKIP LOCKED"

    def __init__(self, url: str, heartbeat_s: float = 2.0) -> None:
        try:
            import psycopg  # noqa: F401 - fail here, with the reason, rather than at the first query
        except ImportError as exc:
            raise RuntimeError("ATTNPLAN_DATABASE_URL names PostgreSQL but psycopg is not installed: "
                               "pip install 'attnplan[postgres]'") from exc
        self.url = url
        self.heartbeat_s = heartbeat_s
        self.instance = uuid.uuid4().hex
        self.host = socket.gethostname()
        self._local = threading.local()
        self.migrate()

    def _conn(self) -> Any:
        c = getattr(self._local, "conn", None)
        if c is None or c.conn.closed:
            import psycopg
            from psycopg.rows import dict_row

            c = _Connection(psycopg.connect(self.url, autocommit=True, row_factory=dict_row, connect_timeout=10))
            self._local.conn = c
        return c

    @contextmanager
    def _tx(self) -> Iterator[Any]:
        c = self._conn()
        with c.conn.transaction():
            yield c

    def migrate(self) -> int:
        with self._tx() as c:
            c.execute("SELECT pg_advisory_xact_lock(?)", (_MIGRATION_LOCK,))
            c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            row = c.execute("SELECT MAX(version) AS v FROM schema_version").fetchone()
            version = int(row["v"] or 0)
            for i, script in enumerate(MIGRATIONS[version:], start=version + 1):
                for statement in [x for x in script.postgres.split(";\n") if x.strip()]:
                    c.execute(statement)
                c.execute("INSERT INTO schema_version(version) VALUES (?)", (i,))
        return len(MIGRATIONS)

    def schema_version(self) -> int:
        return int(self._conn().execute("SELECT MAX(version) AS v FROM schema_version").fetchone()["v"] or 0)

    def journal_mode(self) -> str:
        return "postgresql"


def open_store(database_url: str | None, sqlite_path: Any, heartbeat_s: float) -> Store:
    """The store the settings name: PostgreSQL for a ``postgresql://`` URL, else the embedded SQLite file."""
    if database_url:
        if not database_url.startswith(("postgresql://", "postgres://")):
            raise RuntimeError(f"ATTNPLAN_DATABASE_URL must be a postgresql:// URL, got {database_url.split(':')[0]!r}")
        return PostgresStore(database_url, heartbeat_s=heartbeat_s)
    return Store(sqlite_path, heartbeat_s=heartbeat_s)
