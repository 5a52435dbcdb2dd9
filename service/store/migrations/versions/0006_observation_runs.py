"""A landmark's observation rows move out of its map part into ``map_observations``.

Every frame that observes a landmark rewrote its whole part, every observation row included:
a car followed for 3,000 frames cost its 3,000th frame about 670 KB of encoding and writing.
Its part (``map_landmarks.state``) now holds the fused values and ``"obs_rows"``, the number
of its rows; the rows themselves are in runs keyed by their first row, and a frame appends
only its new ones (see :mod:`service.store.maps`). This revision moves each stored part's
rows into one run, stamped with the part's version; downgrading folds them back.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import base64
import json
import zlib
from collections.abc import Iterator, Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

_BATCH = 200  # landmark parts rewritten per statement round
_LEGACY_COLUMNS = 25  # a part without "obs_columns" (written before the box columns)


# The map-part encoding as of this revision (service.store.records.encode_state): a
# revision keeps its own copy, so that later changes to the store's code cannot change it.
def _encode(state: dict) -> bytes:
    return zlib.compress(json.dumps(state, separators=(",", ":")).encode(), level=1)


def _decode(blob: bytes) -> dict:
    state: dict = json.loads(zlib.decompress(blob))  # encoded from a dict
    return state


_parts = sa.table(
    "map_landmarks",
    sa.column("session_id"),
    sa.column("landmark_id"),
    sa.column("version"),
    sa.column("state"),
)
_runs = sa.table(
    "map_observations",
    sa.column("session_id"),
    sa.column("landmark_id"),
    sa.column("first_row"),
    sa.column("version"),
    sa.column("rows"),
)
_WRITE_PART = (
    sa.update(_parts)
    .where(_parts.c.session_id == sa.bindparam("sid"), _parts.c.landmark_id == sa.bindparam("lid"))
    .values(state=sa.bindparam("new_state"))
)


def _each_part_page() -> Iterator[Sequence[sa.Row[Any, Any, Any, Any]]]:
    """Pages of (session_id, landmark_id, version, state) of the live parts, keyset-paged."""
    bind = op.get_bind()
    query = (
        sa.select(_parts.c.session_id, _parts.c.landmark_id, _parts.c.version, _parts.c.state)
        .where(_parts.c.state.is_not(None))
        .order_by(_parts.c.session_id, _parts.c.landmark_id)
        .limit(_BATCH)
    )
    after = None
    while True:
        page = query
        if after is not None:
            page = query.where(sa.tuple_(_parts.c.session_id, _parts.c.landmark_id) > after)
        rows = bind.execute(page).all()
        if not rows:
            return
        yield rows
        after = (rows[-1][0], rows[-1][1])


def upgrade() -> None:
    op.create_table(
        "map_observations",
        sa.Column(
            "session_id",
            sa.Text,
            sa.ForeignKey("sessions.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("landmark_id", sa.Integer, primary_key=True),
        sa.Column("first_row", sa.Integer, primary_key=True),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("rows", sa.LargeBinary, nullable=False),
        sqlite_with_rowid=False,
    )
    op.create_index("map_observations_version", "map_observations", ["session_id", "version"])
    bind = op.get_bind()
    for page in _each_part_page():
        parts, runs = [], []
        for session_id, lid, version, state in page:
            record = _decode(state)
            if "obs" not in record:
                continue
            raw = base64.b64decode(record.pop("obs"))
            width = int(record.get("obs_columns", _LEGACY_COLUMNS))
            record["obs_rows"] = len(raw) // (8 * width)
            parts.append({"sid": session_id, "lid": lid, "new_state": _encode(record)})
            if raw:
                runs.append({"session_id": session_id, "landmark_id": lid, "first_row": 0,
                             "version": version, "rows": raw})  # fmt: skip
        if runs:
            bind.execute(sa.insert(_runs), runs)
        if parts:
            bind.execute(_WRITE_PART, parts)
    if bind.dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 6")


def downgrade() -> None:
    bind = op.get_bind()
    for page in _each_part_page():
        parts = []
        for session_id, lid, _version, state in page:
            record = _decode(state)
            if "obs_rows" not in record:
                continue
            raw = b"".join(
                bind.execute(
                    sa.select(_runs.c.rows)
                    .where(_runs.c.session_id == session_id, _runs.c.landmark_id == lid)
                    .order_by(_runs.c.first_row)
                ).scalars()
            )
            del record["obs_rows"]
            record["obs"] = base64.b64encode(raw).decode("ascii")
            parts.append({"sid": session_id, "lid": lid, "new_state": _encode(record)})
        if parts:
            bind.execute(_WRITE_PART, parts)
    op.drop_index("map_observations_version", "map_observations")
    op.drop_table("map_observations")
    if bind.dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 5")
