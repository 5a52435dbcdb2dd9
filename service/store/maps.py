"""The landmark map in parts: writes of a map delta and the two reads (all, or since ``v``).

A delta is ``LandmarkMap.take_delta()``, a :class:`~mapping.map.delta.MapDelta`. Its parts are
the map's own bytes, and the store keeps them as they are, by key, without looking inside:
each frame's record in ``map_frames`` (by index), each landmark's fused fields in
``map_landmarks`` (by landmark id) and its observation rows in ``map_observations``, in runs
keyed by their first row; the header (format, camera, settings) and the counters (revision,
next landmark id) in the session row. Reads give the same parts back, as a ``MapDelta``, for
the map to rebuild (``LandmarkMap.from_parts``) or catch up (``LandmarkMap.apply_delta``).

Rows are stamped with the session version that wrote them; a merged-away landmark keeps a
tombstone (NULL state) so readers catching up see the deletion; a full delta replaces every
row and moves ``sessions.map_base`` (readers older than that reload everything). The header
is written only by a delta that carries it (the map's first, a full one), stamped in
``sessions.map_header_version``: a reader catching up gets it only when it was written after
the reader's version. The counters are written with every commit, in their own columns.

A frame's pose is stored once, in its ``frames`` row (``T_world_cam``): the map's frame parts
have none, and the reads give each frame part's pose from that row, apart. That way round
because the pose is read with its frame (``GET …/frames/{index}``, re-runs, the dataset)
without decoding map parts, while a map frame part is written again whenever a merge renames
one of its landmark ids (most of a delta's frame parts): without the pose those rewrites are
smaller, and a map load (cold or catching up) finds each pose by the ``frames`` primary key in
the same snapshot. The frame row and its first map part are committed together, so every
stored map frame has its row.

A landmark part that continues the stored rows (``obs_from`` = ``k``) appends one run at row
``k``; one with all its rows (new, or its rows removed or reordered by a replaced frame or a
merge) replaces its runs. So a frame costs the rows it added, not every row of every landmark
it observed: a car followed for 3,000 frames cost each frame about 670 KB of encoding and
writing before. Reads join the runs back (all of them for a load; for a reader catching up,
the runs written after its version, which continue the rows it holds).
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

from sqlalchemy import Connection, Select, and_, bindparam, delete, select

from mapping.map.delta import FramePart, LandmarkPart, MapDelta

from .engine import upsert
from .records import NotFound
from .tables import frames, map_frames, map_landmarks, map_observations, sessions

__all__ = ["Poses", "map_columns", "read_map_changes", "read_map_parts", "write_map_delta"]

# A frame's pose as the reads give it: the 16 numbers of its frame row, row-major (4, 4).
Poses = dict[int, list[float]]

_HEAD = select(
    sessions.c.version,
    sessions.c.map_header,
    sessions.c.map_header_version,
    sessions.c.map_base,
    sessions.c.map_revision,
    sessions.c.map_next_id,
).where(sessions.c.id == bindparam("sid"))
# Map frame parts with the pose of their frame row (NULL only for a legacy part whose row is
# missing: it kept its own pose, see migration 0005).
_FRAME_PARTS = select(map_frames.c.idx, map_frames.c.state, frames.c.T_world_cam).select_from(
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
_ALL_LANDMARKS = (
    select(map_landmarks.c.landmark_id, map_landmarks.c.state)
    .where(map_landmarks.c.session_id == bindparam("sid"), map_landmarks.c.state.is_not(None))
    .order_by(map_landmarks.c.landmark_id)
)
_LANDMARKS_SINCE = (
    select(map_landmarks.c.landmark_id, map_landmarks.c.state)
    .where(
        map_landmarks.c.session_id == bindparam("sid"),
        map_landmarks.c.version > bindparam("since"),
    )
    .order_by(map_landmarks.c.landmark_id)
)
# A session's observation runs, per landmark in row order (all, or those written since).
_RUNS = (
    select(map_observations.c.landmark_id, map_observations.c.rows)
    .where(map_observations.c.session_id == bindparam("sid"))
    .order_by(map_observations.c.landmark_id, map_observations.c.first_row)
)
_RUNS_SINCE = _RUNS.where(map_observations.c.version > bindparam("since"))


def map_columns(delta: MapDelta, version: int) -> dict[str, Any]:
    """The session row's map columns that ``delta`` sets when ``version`` commits it: the
    counters; the header and its version when it carries one; ``map_base`` when full."""
    columns: dict[str, Any] = {"map_revision": delta.revision, "map_next_id": delta.next_id}
    if delta.header is not None:
        columns.update(map_header=delta.header, map_header_version=version)
    if delta.full:
        columns["map_base"] = version
    return columns


def write_map_delta(conn: Connection, session_id: str, delta: MapDelta, version: int) -> None:
    """Writes ``delta``'s frame and landmark parts inside the caller's transaction, stamped
    with ``version``; the caller writes :func:`map_columns` with its own write of the
    session row."""
    if delta.full:
        for table in (map_frames, map_landmarks, map_observations):
            conn.execute(delete(table).where(table.c.session_id == session_id))
    tombstones = [
        {"session_id": session_id, "landmark_id": lid, "version": version, "state": None}
        for lid in delta.deleted_landmarks
    ]
    frame_rows = [
        {"session_id": session_id, "idx": f.index, "version": version, "state": f.record}
        for f in delta.frames
    ]
    landmark_rows, runs = [], []
    rewritten = list(delta.deleted_landmarks)  # their runs go
    for part in delta.landmarks:
        landmark_rows.append(
            {"session_id": session_id, "landmark_id": part.id, "version": version,
             "state": part.fused}
        )  # fmt: skip
        if part.obs_from == 0:
            rewritten.append(part.id)
        if len(part.obs):
            runs.append({"session_id": session_id, "landmark_id": part.id,
                         "first_row": part.obs_from, "version": version,
                         "rows": part.rows()})  # fmt: skip
    if rewritten and not delta.full:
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


def _runs(conn: Connection, query: Select[Any, Any], params: dict[str, Any]) -> dict[int, bytes]:
    """Observation bytes per landmark, its runs joined in row order."""
    runs: dict[int, list[bytes]] = defaultdict(list)
    for lid, rows in conn.execute(query, params):
        runs[lid].append(rows)
    return {lid: b"".join(parts) for lid, parts in runs.items()}


def _frames(rows: Any) -> tuple[tuple[FramePart, ...], Poses]:
    """The frame parts of (idx, state, T_world_cam) rows, and the poses of their frames."""
    parts, poses = [], {}
    for idx, state, T_world_cam in rows:
        parts.append(FramePart(idx, bytes(state)))
        if T_world_cam is not None:
            poses[idx] = json.loads(T_world_cam)
    return tuple(parts), poses


def read_map_parts(conn: Connection, session_id: str) -> tuple[int, MapDelta, Poses]:
    """(version, every part as one full delta, the poses of its frames); call in one
    snapshot."""
    row = conn.execute(_HEAD, {"sid": session_id}).first()
    if row is None:
        raise NotFound(session_id)
    params = {"sid": session_id}
    frame_parts, poses = _frames(conn.execute(_ALL_FRAMES, params))
    landmarks = conn.execute(_ALL_LANDMARKS, params).all()
    runs = _runs(conn, _RUNS, params)
    parts = MapDelta(
        revision=row.map_revision,
        next_id=row.map_next_id,
        header=None if row.map_header is None else bytes(row.map_header),
        frames=frame_parts,
        landmarks=tuple(
            LandmarkPart.from_stored(lid, state, runs.get(lid, b"")) for lid, state in landmarks
        ),
        full=True,
    )
    return row.version, parts, poses


def read_map_changes(
    conn: Connection, session_id: str, since: int
) -> tuple[int, MapDelta, Poses] | None:
    """(version, delta of the rows written after ``since``, the poses of its frames), or None
    when a full rewrite happened after ``since`` (or ``since`` is newer than the store); call
    in one snapshot."""
    row = conn.execute(_HEAD, {"sid": session_id}).first()
    if row is None:
        raise NotFound(session_id)
    if row.map_base > since or row.version < since:
        return None
    params = {"sid": session_id, "since": since}
    frame_parts, poses = _frames(conn.execute(_FRAMES_SINCE, params))
    landmarks = conn.execute(_LANDMARKS_SINCE, params).all()
    runs = _runs(conn, _RUNS_SINCE, params)
    header = row.map_header if row.map_header_version > since else None
    delta = MapDelta(
        revision=row.map_revision,
        next_id=row.map_next_id,
        header=None if header is None else bytes(header),
        frames=frame_parts,
        landmarks=tuple(
            LandmarkPart.from_stored(lid, state, runs.get(lid, b""))
            for lid, state in landmarks
            if state is not None
        ),
        deleted_landmarks=tuple(lid for lid, state in landmarks if state is None),
    )
    return row.version, delta, poses
