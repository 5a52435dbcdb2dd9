"""A frame's pose is stored once, in ``frames.T_world_cam`` (the column was ``pose``).

The map's frame records (``map_frames.state``) no longer carry the pose (``"T"``, map state
version 1): it is dropped from every record whose frame row holds it, and the store fills it
in from that row when it reads the map (:mod:`service.store.maps`). A record without a frame
row (none the service writes; a hand-made version-0 store could hold one) keeps its own.

Revision ID: 0005
Revises: 0004
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

_BATCH = 500  # map frame records rewritten per statement round


# The map-part encoding as of this revision (service.store.records.encode_state): a
# revision keeps its own copy, so that later changes to the store's code cannot change it.
def _encode(state: dict) -> bytes:
    return zlib.compress(json.dumps(state, separators=(",", ":")).encode(), level=1)


def _decode(blob: bytes) -> dict:
    state: dict = json.loads(zlib.decompress(blob))  # encoded from a dict
    return state


def _rewrite_map_frames(change: Callable[[dict, list], dict | None]) -> None:
    """Applies ``change(record, T_world_cam 16 numbers) -> record | None`` to every map frame
    record that has a frame row (None: leave it), in keyset-paged batches."""
    bind = op.get_bind()
    map_frames = sa.table(
        "map_frames", sa.column("session_id"), sa.column("idx"), sa.column("state")
    )
    frames = sa.table("frames", sa.column("session_id"), sa.column("idx"), sa.column("T_world_cam"))
    query = (
        sa.select(map_frames.c.session_id, map_frames.c.idx, map_frames.c.state,
                  frames.c.T_world_cam)
        .select_from(map_frames.join(frames, sa.and_(
            frames.c.session_id == map_frames.c.session_id, frames.c.idx == map_frames.c.idx)))
        .order_by(map_frames.c.session_id, map_frames.c.idx)
        .limit(_BATCH)
    )  # fmt: skip
    write = (
        sa.update(map_frames)
        .where(
            map_frames.c.session_id == sa.bindparam("sid"), map_frames.c.idx == sa.bindparam("i")
        )
        .values(state=sa.bindparam("new_state"))
    )
    after: tuple[str, int] | None = None
    while True:
        page = query
        if after is not None:
            page = query.where(sa.tuple_(map_frames.c.session_id, map_frames.c.idx) > after)
        rows = bind.execute(page).all()
        if not rows:
            return
        updates = []
        for session_id, idx, state, pose in rows:
            record = change(_decode(state), json.loads(pose))
            if record is not None:
                updates.append({"sid": session_id, "i": idx, "new_state": _encode(record)})
        if updates:
            bind.execute(write, updates)
        after = (rows[-1][0], rows[-1][1])


def _drop_pose(record: dict, pose: list) -> dict | None:
    if "T" not in record and "T_world_cam" not in record:
        return None
    return {k: v for k, v in record.items() if k not in ("T", "T_world_cam")}


def _put_pose_back(record: dict, pose: list) -> dict | None:
    if "T" in record:
        return None
    return {**{k: v for k, v in record.items() if k != "T_world_cam"}, "T": pose[:12]}


def upgrade() -> None:
    op.alter_column("frames", "pose", new_column_name="T_world_cam")
    _rewrite_map_frames(_drop_pose)
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 5")


def downgrade() -> None:
    _rewrite_map_frames(_put_pose_back)
    op.alter_column("frames", "T_world_cam", new_column_name="pose")
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 4")
