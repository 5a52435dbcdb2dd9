"""The map's counters move out of its header into columns of the session row.

Every commit rewrote the whole header (format, camera and every setting) for the sake of its
two counters, the map's revision and its next landmark id. The header (``map_header``) now
holds the format, camera and settings alone and is written when they change (the map's first
delta, a full one), stamped with the version that wrote it (``map_header_version``); the
revision is ``map_revision`` (there already) and the next landmark id ``map_next_id``, both
written with every commit. This revision moves each stored header's counters into the columns
(its revision wins over ``map_revision``: it is the one its map was loaded with) and stamps
the header with ``map_base`` (every reader at or after it holds a map of this camera and these
settings); downgrading puts the counters back into the headers.

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

_BATCH = 500  # session rows rewritten per statement round
_COUNTERS = ("revision", "next_id")


# The map-part encoding as of this revision (mapping.map.delta.encode_part): a revision keeps
# its own copy, so that later changes to the code cannot change it.
def _encode(state: dict) -> bytes:
    return zlib.compress(json.dumps(state, separators=(",", ":")).encode(), level=1)


def _decode(blob: bytes) -> dict:
    state: dict = json.loads(zlib.decompress(blob))  # encoded from a dict
    return state


_sessions = sa.table(
    "sessions",
    sa.column("id"),
    sa.column("map_header"),
    sa.column("map_base"),
    sa.column("map_revision"),
    sa.column("map_next_id"),
    sa.column("map_header_version"),
)


def _rewrite_sessions(change: Callable[[dict, int, int, int], dict | None]) -> None:
    """Sets the columns ``change(header, map_base, map_revision, map_next_id)`` returns on
    every session row with a header (None: leave it), in keyset-paged batches; a header that
    does not decode is left as it is."""
    bind = op.get_bind()
    s = _sessions
    query = (
        sa.select(s.c.id, s.c.map_header, s.c.map_base, s.c.map_revision, s.c.map_next_id)
        .where(s.c.map_header.is_not(None))
        .order_by(s.c.id)
        .limit(_BATCH)
    )
    after: str | None = None
    while True:
        page = query if after is None else query.where(s.c.id > after)
        rows = bind.execute(page).all()
        if not rows:
            return
        by_columns: dict[tuple[str, ...], list[dict]] = {}
        for session_id, header, base, map_revision, next_id in rows:
            try:
                decoded = _decode(header)
            except (zlib.error, ValueError):  # not a map header (none the service writes)
                continue
            values = change(decoded, base, map_revision, next_id)
            if values is not None:
                by_columns.setdefault(tuple(sorted(values)), []).append(
                    {"sid": session_id, **{f"new_{k}": v for k, v in values.items()}}
                )
        for columns, updates in by_columns.items():
            write = (
                sa.update(s)
                .where(s.c.id == sa.bindparam("sid"))
                .values({c: sa.bindparam(f"new_{c}") for c in columns})
            )
            bind.execute(write, updates)
        after = rows[-1][0]


def _counters_out(header: dict, base: int, map_revision: int, next_id: int) -> dict | None:
    values: dict = {"map_header_version": base}
    if any(k in header for k in _COUNTERS):
        values["map_header"] = _encode({k: v for k, v in header.items() if k not in _COUNTERS})
        values["map_revision"] = int(header.get("revision", map_revision))
        values["map_next_id"] = int(header.get("next_id", next_id))
    return values


def _counters_in(header: dict, base: int, map_revision: int, next_id: int) -> dict | None:
    return {"map_header": _encode({**header, "revision": map_revision, "next_id": next_id})}


def upgrade() -> None:
    op.add_column(
        "sessions", sa.Column("map_next_id", sa.Integer, nullable=False, server_default="0")
    )
    op.add_column(
        "sessions",
        sa.Column("map_header_version", sa.Integer, nullable=False, server_default="0"),
    )
    _rewrite_sessions(_counters_out)
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 8")


def downgrade() -> None:
    _rewrite_sessions(_counters_in)
    # ALTER TABLE … DROP COLUMN (SQLite 3.35 or later), not a copy of the table: dropping
    # the old sessions table would cascade to every row that names it.
    op.drop_column("sessions", "map_header_version")
    op.drop_column("sessions", "map_next_id")
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 7")
