"""The landmark map in parts: writes of a map delta and the two reads (all, or since ``v``).

A delta is ``LandmarkMap.take_delta()``. Rows are stamped with the session version that wrote
them; a merged-away landmark keeps a tombstone (NULL state) so readers catching up see the
deletion; a full delta replaces every row and moves ``sessions.map_base`` (readers older than
that reload everything).

A frame's pose is stored once, in its ``frames`` row (``T_world_cam``): the map's frame records
are written without it and get it back from that row when they are read. That way round
because the pose is read with its frame (``GET …/frames/{index}``, re-runs, the dataset)
without decoding map parts, while a map frame record is written again whenever a merge renames
one of its landmark ids (most of a delta's frame records): without the pose those rewrites are
smaller, and a map load (cold or catching up) finds each pose by the ``frames`` primary key in
the same snapshot. The frame row and its first map record are committed together, so every
stored map frame has its row.

A landmark's part holds its fused values and ``"obs_rows"``, the number of its observation
rows; the rows are in ``map_observations``, in runs keyed by their first row. A delta's
landmark record that continues the stored rows (``"obs_from": k``, see
``mapping.map.landmark_record.to_record``) appends one run at row ``k``; one with all its rows (new, or its rows
removed or reordered by a replaced frame or a merge) replaces its runs. So a frame costs
the rows it added, not every row of every landmark it observed: a car followed for 3,000
frames cost each frame about 670 KB of encoding and writing before. Reads join the runs back
into whole records (all of them for a load; for a reader catching up, the runs written
after its version, which continue the rows it holds).
"""

from __future__ import annotations

import base64
import json
from collections import defaultdict
from typing import Any

from sqlalchemy import Connection, Select, and_, bindparam, delete, select, update

from mapping.map.observations import LEGACY_COLUMNS

from .engine import upsert
from .records import NotFound, decode_state, encode_state
from .tables import frames, map_frames, map_landmarks, map_observations, sessions

__all__ = ["read_map_changes", "read_map_parts", "write_map_delta"]

_SET_HEADER = (
    update(sessions).where(sessions.c.id == bindparam("sid")).values(map_header=bindparam("header"))
)
_HEAD = select(sessions.c.version, sessions.c.map_header, sessions.c.map_base).where(
    sessions.c.id == bindparam("sid")
)
# Map frame records with the pose of their frame row (NULL only for a legacy record whose
# row is missing: it kept its own pose, see migration 0005).
_FRAME_PARTS = select(map_frames.c.state, frames.c.T_world_cam).select_from(
    map_frames.outerjoin(
        frames,
        and_(frames.c.session_id == map_frames.c.session_id, frames.c.idx == map_frames.c.idx),
    )
)
_FRAMES_SINCE = _FRAME_PARTS.where(
    map_frames.c.session_id == bindparam("sid"), map_frames.c.version > bindparam("since")
).order_by(map_frames.c.idx)
_ALL_FRAMES = _FRAME_PARTS.where(map_frames.c.session_id == bindparam("sid")).order_by(
    map_frames.c.idx
)
_POSE_KEYS = ("T_world_cam", "T")  # "T": map states of version 1
# A session's observation runs, per landmark in row order (all, or those written since).
_RUNS = (
    select(map_observations.c.landmark_id, map_observations.c.rows)
    .where(map_observations.c.session_id == bindparam("sid"))
    .order_by(map_observations.c.landmark_id, map_observations.c.first_row)
)
_RUNS_SINCE = _RUNS.where(map_observations.c.version > bindparam("since"))


def _landmark_part(record: dict[str, Any]) -> tuple[dict[str, Any], int, bytes]:
    """(the part as stored, the first row of its new run, the run's bytes) of a delta's
    landmark record (one without observation rows is stored as it is)."""
    if "obs" not in record:
        return record, 0, b""
    part = {k: v for k, v in record.items() if k not in ("obs", "obs_from")}
    first = int(record.get("obs_from", 0))
    rows = base64.b64decode(record["obs"])
    part["obs_rows"] = first + len(rows) // (8 * int(part.get("obs_columns", LEGACY_COLUMNS)))
    return part, first, rows


def _landmark_record(part: dict[str, Any], rows: bytes) -> dict[str, Any]:
    """A stored part with the observation rows read for it: the whole record when ``rows``
    are all of them, else one that continues the rows a reader holds (``"obs_from"``)."""
    total = part.pop("obs_rows", None)
    if total is None:  # a part of a delta with its rows inside (none the store writes now)
        return part
    width = int(part.get("obs_columns", LEGACY_COLUMNS))
    first = total - len(rows) // (8 * width)
    if first < 0 or len(rows) % (8 * width):
        raise ValueError(f"landmark {part.get('id')}: its stored observation rows are corrupt")
    record = {**part, "obs": base64.b64encode(rows).decode("ascii")}
    if first:
        record["obs_from"] = first
    return record


def _runs(conn: Connection, query: Select[Any, Any], params: dict[str, Any]) -> dict[int, bytes]:
    """Observation bytes per landmark, its runs joined in row order."""
    runs: dict[int, list[bytes]] = defaultdict(list)
    for lid, rows in conn.execute(query, params):
        runs[lid].append(rows)
    return {lid: b"".join(parts) for lid, parts in runs.items()}


def _frame_part(record: dict[str, Any]) -> bytes:
    """A map frame record as stored: without its pose (the frames row holds it)."""
    return encode_state({k: v for k, v in record.items() if k not in _POSE_KEYS})


def _frame_record(state: bytes, T_world_cam: str | None) -> dict[str, Any]:
    """A stored map frame record with its pose: the top 3×4 of the frame row's 4×4."""
    record = decode_state(state)
    if T_world_cam is not None:
        record.pop("T", None)
        record["T_world_cam"] = json.loads(T_world_cam)[:12]
    return record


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
    full = bool(delta.get("full"))
    if full:
        for table in (map_frames, map_landmarks, map_observations):
            conn.execute(delete(table).where(table.c.session_id == session_id))
        conn.execute(update(sessions).where(sessions.c.id == session_id).values(map_base=version))
    tombstones = [
        {"session_id": session_id, "landmark_id": int(lid), "version": version, "state": None}
        for lid in delta["deleted_landmarks"]
    ]
    frame_rows = [
        {"session_id": session_id, "idx": int(f["index"]), "version": version,
         "state": _frame_part(f)}
        for f in delta["frames"]
    ]  # fmt: skip
    landmark_rows, runs = [], []
    rewritten = [int(lid) for lid in delta["deleted_landmarks"]]  # their runs go
    for record in delta["landmarks"]:
        part, first, rows = _landmark_part(record)
        lid = int(record["id"])
        landmark_rows.append(
            {"session_id": session_id, "landmark_id": lid, "version": version,
             "state": encode_state(part)}
        )  # fmt: skip
        if first == 0:
            rewritten.append(lid)
        if rows:
            runs.append({"session_id": session_id, "landmark_id": lid, "first_row": first,
                         "version": version, "rows": rows})  # fmt: skip
    if rewritten and not full:
        conn.execute(
            delete(map_observations).where(
                map_observations.c.session_id == session_id,
                map_observations.c.landmark_id.in_(rewritten),
            )
        )
    upsert(conn, map_landmarks, tombstones)
    upsert(conn, map_frames, frame_rows)
    upsert(conn, map_landmarks, landmark_rows)
    upsert(conn, map_observations, runs)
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
    frame_rows = conn.execute(_ALL_FRAMES, {"sid": session_id}).all()
    landmarks = conn.execute(
        select(map_landmarks.c.landmark_id, map_landmarks.c.state)
        .where(map_landmarks.c.session_id == session_id, map_landmarks.c.state.is_not(None))
        .order_by(map_landmarks.c.landmark_id)
    ).all()
    runs = _runs(conn, _RUNS, {"sid": session_id})
    return (
        row.version,
        decode_state(row.map_header),
        [_frame_record(*r) for r in frame_rows],
        [_landmark_record(decode_state(s), runs.get(lid, b"")) for lid, s in landmarks],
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
    frame_rows = conn.execute(_FRAMES_SINCE, params).all()
    landmarks = conn.execute(_LANDMARKS_SINCE, params).all()
    runs = _runs(conn, _RUNS_SINCE, params)
    delta = {
        "header": decode_state(row.map_header),
        "frames": [_frame_record(*r) for r in frame_rows],
        "landmarks": [
            _landmark_record(decode_state(r.state), runs.get(r.landmark_id, b""))
            for r in landmarks
            if r.state is not None
        ],
        "deleted_landmarks": [r.landmark_id for r in landmarks if r.state is None],
        "full": False,
    }
    return row.version, delta
