"""The landmark map in parts: writes of a map delta and the two reads (all, or since ``v``).

A delta is ``LandmarkMap.take_delta()``. Rows are stamped with the session version that wrote
them; a merged-away landmark keeps a tombstone (NULL state) so readers catching up see the
deletion; a full delta replaces every row and moves ``sessions.map_base`` (readers older than
that reload everything).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Connection, bindparam, delete, select, update

from .engine import upsert
from .records import NotFound, decode_state, encode_state
from .tables import map_frames, map_landmarks, sessions

__all__ = ["read_map_changes", "read_map_parts", "write_map_delta"]

_SET_HEADER = (
    update(sessions).where(sessions.c.id == bindparam("sid")).values(map_header=bindparam("header"))
)
_HEAD = select(sessions.c.version, sessions.c.map_header, sessions.c.map_base).where(
    sessions.c.id == bindparam("sid")
)
_FRAMES_SINCE = (
    select(map_frames.c.state)
    .where(map_frames.c.session_id == bindparam("sid"), map_frames.c.version > bindparam("since"))
    .order_by(map_frames.c.idx)
)
_LANDMARKS_SINCE = (
    select(map_landmarks.c.landmark_id, map_landmarks.c.state)
    .where(
        map_landmarks.c.session_id == bindparam("sid"),
        map_landmarks.c.version > bindparam("since"),
    )
    .order_by(map_landmarks.c.landmark_id)
)


def write_map_delta(
    conn: Connection, session_id: str, delta: dict[str, Any], version: int, header: bool = True
) -> bytes:
    """Applies ``delta`` inside the caller's transaction, stamped with ``version``.

    Returns:
        The encoded header; written to the session row unless ``header=False`` (the caller
        writes it with its own update of that row).
    """
    if delta.get("full"):
        conn.execute(delete(map_frames).where(map_frames.c.session_id == session_id))
        conn.execute(delete(map_landmarks).where(map_landmarks.c.session_id == session_id))
        conn.execute(update(sessions).where(sessions.c.id == session_id).values(map_base=version))
    tombstones = [
        {"session_id": session_id, "landmark_id": int(lid), "version": version, "state": None}
        for lid in delta["deleted_landmarks"]
    ]
    frame_rows = [
        {"session_id": session_id, "idx": int(f["index"]), "version": version,
         "state": encode_state(f)}
        for f in delta["frames"]
    ]  # fmt: skip
    landmark_rows = [
        {"session_id": session_id, "landmark_id": int(lm["id"]), "version": version,
         "state": encode_state(lm)}
        for lm in delta["landmarks"]
    ]  # fmt: skip
    upsert(conn, map_landmarks, tombstones)
    upsert(conn, map_frames, frame_rows)
    upsert(conn, map_landmarks, landmark_rows)
    encoded = encode_state(delta["header"])
    if header:
        conn.execute(_SET_HEADER, {"sid": session_id, "header": encoded})
    return encoded


def read_map_parts(
    conn: Connection, session_id: str
) -> tuple[int, dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    """(version, header, frame records, landmark records); call in one snapshot."""
    row = conn.execute(
        select(sessions.c.version, sessions.c.map_header).where(sessions.c.id == session_id)
    ).first()
    if row is None:
        raise NotFound(session_id)
    frames = conn.execute(
        select(map_frames.c.state)
        .where(map_frames.c.session_id == session_id)
        .order_by(map_frames.c.idx)
    ).scalars()
    landmarks = conn.execute(
        select(map_landmarks.c.state)
        .where(map_landmarks.c.session_id == session_id, map_landmarks.c.state.is_not(None))
        .order_by(map_landmarks.c.landmark_id)
    ).scalars()
    return (
        row.version,
        decode_state(row.map_header),
        [decode_state(s) for s in frames],
        [decode_state(s) for s in landmarks],
    )


def read_map_changes(
    conn: Connection, session_id: str, since: int
) -> tuple[int, dict[str, Any]] | None:
    """(version, delta of the rows written after ``since``), or None when a full rewrite
    happened after ``since`` (or ``since`` is newer than the store); call in one snapshot."""
    row = conn.execute(_HEAD, {"sid": session_id}).first()
    if row is None:
        raise NotFound(session_id)
    if row.map_base > since or row.version < since:
        return None
    params = {"sid": session_id, "since": since}
    frames = conn.execute(_FRAMES_SINCE, params).scalars()
    landmarks = conn.execute(_LANDMARKS_SINCE, params).all()
    delta = {
        "header": decode_state(row.map_header),
        "frames": [decode_state(s) for s in frames],
        "landmarks": [decode_state(r.state) for r in landmarks if r.state is not None],
        "deleted_landmarks": [r.landmark_id for r in landmarks if r.state is None],
        "full": False,
    }
    return row.version, delta
