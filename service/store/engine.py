"""One SQLAlchemy Engine per store: SQLite (WAL) under the data directory, or PostgreSQL.

The dialect is configuration: :func:`database_url` picks it, :func:`make_engine` sets each up
so that the same Core statements have the same guarantees on both.

* **SQLite** (pysqlite): the driver's own transaction handling is switched off and BEGIN is
  emitted by an event hook (the SQLAlchemy docs' recipe for pysqlite "Serializable isolation
  / Savepoints / Transactional DDL"), so savepoints and DDL are transactional. Writes go
  through :data:`WRITE` (``BEGIN IMMEDIATE``: the writer lock is taken at the start, a busy
  writer waits ``timeout_s``); reads of several statements are deferred transactions (one
  WAL snapshot each), reads of one statement run without BEGIN (:func:`single_reads`).
  ``synchronous=FULL`` with fsync (a commit is on disk when it returns), ``NORMAL`` without
  (safe against process crashes); foreign keys on.
* **PostgreSQL** (psycopg 3): READ COMMITTED; per-session order comes from ``SELECT … FOR
  UPDATE`` of the session row inside the commit transaction, reads that must be one snapshot
  run REPEATABLE READ (:func:`snapshot`). ``lock_timeout`` = ``timeout_s``;
  ``synchronous_commit=off`` without fsync (the same crash/power-loss trade as SQLite's
  ``NORMAL``).
"""

from __future__ import annotations

import functools
import sqlite3
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pydantic import SecretStr
from sqlalchemy import Connection, Engine, Table, create_engine, event, func, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import URL, make_url

__all__ = [
    "WRITE",
    "database_url",
    "insert_ignore",
    "lock_blobs",
    "make_engine",
    "redacted",
    "single_reads",
    "snapshot",
    "upsert",
]

# Execution option of write transactions (SQLite: BEGIN IMMEDIATE; ignored elsewhere).
WRITE = {"selfsup3d_write": True}
# Connections per process: the service's worker threads each may hold one.
_POOL_SIZE, _MAX_OVERFLOW = 5, 35
# Each dialect's own Insert: the one with ``excluded`` and ``on_conflict_do_*``.
_INSERTS: dict[str, Callable[[Table], sqlite.Insert | postgresql.Insert]] = {
    "sqlite": sqlite.insert,
    "postgresql": postgresql.insert,
}
_SNAPSHOT: dict[str, dict[str, Any]] = {"postgresql": {"isolation_level": "REPEATABLE READ"}}
# Reads of one statement need no transaction around it (one round trip, no BEGIN/ROLLBACK).
_SINGLE_READ: dict[str, dict[str, Any]] = {
    "postgresql": {"isolation_level": "AUTOCOMMIT"},
    "sqlite": {"selfsup3d_autocommit": True},
}


def database_url(data_dir: Path, url: str | SecretStr | None) -> URL:
    """The store's database: ``url`` if given (``postgresql://…`` → the psycopg 3 driver),
    else the SQLite file ``data_dir/selfsup3d.sqlite``.

    Raises:
        ValueError: a URL of another engine or driver (the message hides the password).
    """
    if isinstance(url, SecretStr):
        url = url.get_secret_value()
    if not url:
        return URL.create("sqlite", database=str(Path(data_dir) / "selfsup3d.sqlite"))
    parsed = make_url(url)
    if parsed.drivername in ("postgresql", "postgresql+psycopg"):
        return parsed.set(drivername="postgresql+psycopg")
    raise ValueError(
        f"database_url: expected postgresql://…, got {redacted(parsed)} "
        "(leave it unset for the embedded SQLite store)"
    )


def redacted(url: URL | str) -> str:
    """The URL with its password masked (for logs and errors)."""
    return make_url(url).render_as_string(hide_password=True)


def make_engine(url: URL, timeout_s: float, fsync: bool) -> Engine:
    """The process's Engine for ``url`` (see the module docstring for each dialect)."""
    pool = {"pool_size": _POOL_SIZE, "max_overflow": _MAX_OVERFLOW, "pool_timeout": timeout_s}
    if url.get_backend_name() == "postgresql":
        options = f"-c lock_timeout={int(timeout_s * 1000)}"
        if not fsync:
            options += " -c synchronous_commit=off"
        args = {"options": options, "connect_timeout": max(1, int(timeout_s))}
        return create_engine(url, connect_args=args, **pool)
    engine = create_engine(
        url, connect_args={"timeout": timeout_s, "check_same_thread": False}, **pool
    )
    pragmas = (
        f"PRAGMA synchronous={'FULL' if fsync else 'NORMAL'}",
        "PRAGMA foreign_keys=ON",
    )

    @event.listens_for(engine, "connect")
    def _connect(dbapi_connection: Any, _record: Any) -> None:  # the driver's, untyped
        dbapi_connection.isolation_level = None  # no implicit BEGIN/COMMIT by pysqlite
        cursor = dbapi_connection.cursor()
        _wal_mode(cursor, timeout_s)
        for pragma in pragmas:
            cursor.execute(pragma)
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        options = conn.get_execution_options()
        if options.get("selfsup3d_write"):
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        elif not options.get("selfsup3d_autocommit"):
            conn.exec_driver_sql("BEGIN")

    return engine


def _wal_mode(cursor: Any, timeout_s: float) -> None:
    """Puts the SQLite file in WAL mode (persistent: once it is, only a read of the mode).

    Switching the mode takes the file's exclusive lock without SQLite's busy handler, so a
    process that opens a new store while another is creating it (replicas or ``--workers``
    starting together) sees "database is locked" at once: retried here until ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if cursor.execute("PRAGMA journal_mode").fetchone()[0] != "wal":
                cursor.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(0.01)


def single_reads(engine: Engine) -> Engine:
    """``engine`` for reads of one statement each (SQLite: no BEGIN; PostgreSQL: autocommit)."""
    return engine.execution_options(**_SINGLE_READ.get(engine.dialect.name, {}))


def snapshot(engine: Engine) -> Engine:
    """``engine`` for reads of several statements that must see one snapshot."""
    return engine.execution_options(**_SNAPSHOT.get(engine.dialect.name, {}))


def upsert(conn: Connection, table: Table, rows: list[dict[str, Any]]) -> None:
    """Inserts ``rows`` or, where the primary key exists, replaces their other columns."""
    if rows:
        conn.execute(_upsert(conn.dialect.name, table, tuple(rows[0])), rows)


@functools.cache
def _upsert(
    dialect: str, table: Table, columns: tuple[str, ...]
) -> sqlite.Insert | postgresql.Insert:
    """The upsert statement, built once (building ``excluded`` costs milliseconds)."""
    stmt = _INSERTS[dialect](table)
    keys = [c.name for c in table.primary_key.columns]
    values = {c: stmt.excluded[c] for c in columns if c not in keys}
    return stmt.on_conflict_do_update(index_elements=keys, set_=values)


def insert_ignore(conn: Connection, table: Table, row: dict[str, Any]) -> None:
    """Inserts ``row`` unless its primary key exists."""
    conn.execute(_INSERTS[conn.dialect.name](table).on_conflict_do_nothing(), row)


def lock_blobs(conn: Connection, shas: Iterable[str], exclusive: bool) -> None:
    """Orders blob deletion against frame commits that name the same blob, until the end of
    the transaction: a deletion takes ``exclusive``, a commit shared locks (PostgreSQL
    advisory locks, in sorted order; on SQLite the writer lock already orders them)."""
    if conn.dialect.name != "postgresql":
        return
    lock = func.pg_advisory_xact_lock if exclusive else func.pg_advisory_xact_lock_shared
    for sha in sorted(set(shas)):
        conn.execute(select(lock(int(sha[:15], 16))))
