"""Schema migrations at open: Alembic revisions in ``migrations/versions``, run in code.

The revisions: ``0001`` is the layout of ``PRAGMA user_version`` 1 (a version-0 SQLite
database, with the whole map state in ``sessions.map_state``, is split into map parts);
``0002`` adds the run-time model tables and the ``frames_image`` index; ``0003`` the
``blobs`` table (blob bytes in the database); ``0004`` the ``jobs`` queue; ``0005`` renames
``frames.pose`` to ``T_world_cam`` and drops the pose from the map's frame records (stored
once, in the frame row); ``0006`` moves each landmark's observation rows out of its map
part into ``map_observations`` (appended in runs); ``0007`` adds ``corrections`` (a
person's corrections of the labels); ``0008`` moves the map's counters out of its header
into columns of the session row (the header is written when it changes). On SQLite each
revision also sets ``PRAGMA user_version`` to its number, so code from before Alembic
refuses a database it does not know.

A database without an ``alembic_version`` table is detected by what it holds: no tables —
new, upgraded from the start; SQLite ``user_version`` 0 — the legacy layout, upgraded from
the start (``0001`` migrates it); 1 — stamped ``0001`` and upgraded. A revision this code
does not have (a newer service wrote it), or a ``user_version`` above the known ones, is
refused with :class:`SchemaTooNew`. Everything runs in the caller's write transaction (on
PostgreSQL under an advisory lock), so processes opening the store at once migrate it once.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, func, inspect, select

__all__ = ["HEAD", "SCHEMA_VERSION", "SchemaTooNew", "upgrade_schema"]

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
HEAD = "0008"
# PRAGMA user_version of a SQLite store at HEAD (the revision's number).
SCHEMA_VERSION = 8
_LEGACY_STAMP = {1: "0001"}  # user_version of a pre-Alembic store → its revision
_MIGRATION_LOCK = -17  # advisory lock key (blob locks use non-negative keys)


class SchemaTooNew(RuntimeError):
    """The database was written by a newer service than this one."""


def _config(conn: Connection) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["connection"] = conn  # migrations/env.py runs on it
    return cfg


def _pre_alembic_version(conn: Connection) -> int | None:
    """``PRAGMA user_version`` of a store made before Alembic; None for an empty database."""
    if "sessions" not in inspect(conn).get_table_names():
        return None
    if conn.dialect.name != "sqlite":
        return 0
    return int(conn.exec_driver_sql("PRAGMA user_version").scalar_one())


def upgrade_schema(conn: Connection) -> None:
    """Brings the database to :data:`HEAD` inside the caller's (write) transaction.

    Raises:
        SchemaTooNew: the database is at a revision this code does not know.
    """
    if conn.dialect.name == "postgresql":
        conn.execute(select(func.pg_advisory_xact_lock(_MIGRATION_LOCK)))
    cfg = _config(conn)
    script = ScriptDirectory.from_config(cfg)
    assert script.get_current_head() == HEAD, "HEAD must name the newest revision"
    current = set(MigrationContext.configure(conn).get_current_heads())
    if current == {HEAD}:
        return
    unknown = current - {r.revision for r in script.walk_revisions()}
    if unknown:
        raise SchemaTooNew(
            f"store schema revision {', '.join(sorted(unknown))} is newer than this service "
            f"knows (head {HEAD}); upgrade the service"
        )
    if not current:
        legacy = _pre_alembic_version(conn)
        if legacy is not None and legacy > max(_LEGACY_STAMP):
            raise SchemaTooNew(
                f"store schema version {legacy} is newer than this service knows "
                f"(head {HEAD}); upgrade the service"
            )
        if legacy in _LEGACY_STAMP:
            command.stamp(cfg, _LEGACY_STAMP[legacy])
    command.upgrade(cfg, "head")
