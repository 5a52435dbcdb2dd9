"""The map's header and counters in the store (revision 0008): the header is written when it
changes, the counters with every commit in their own columns; stores written by the code
before (the counters inside a header rewritten at every commit) load and carry on, on both
engines."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
from sqlalchemy import inspect, select, text

from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from mapping.map.delta import decode_part
from service.sessions import FrameInput, SessionService
from service.store import HEAD, Store, decode_state
from service.store.tables import sessions
from tests.mapping.drives import STATIC_CARS, ego_pose, observe
from tests.service.test_store import _assert_alike, _versions

DATA = Path(__file__).parent / "data"


def _frame(camera, k: int) -> FrameInput:
    """A car 15 m ahead, driving with the camera (world frame), and the parked cars."""
    T = ego_pose(k)
    cars = [(9, np.array([0.5, 1.6, 15.0 + k]), 0.0), *STATIC_CARS]
    return FrameInput(k, 0.1 * k, T.ravel().tolist(), None, observe(camera, T, cars))


def _direct(camera, frames: range, config: MapConfig | None = None) -> LandmarkMap:
    m = LandmarkMap(camera, config or MapConfig())
    for k in frames:
        m.add_frame(k, ego_pose(k), _frame(camera, k).detections)
    return m


def _session_row(store: Store, sid: str):
    with store.engine.connect() as conn:
        return conn.execute(
            select(sessions.c.version, sessions.c.map_header, sessions.c.map_header_version,
                   sessions.c.map_revision, sessions.c.map_next_id)
            .where(sessions.c.id == sid)
        ).one()  # fmt: skip


def test_the_header_is_written_once_and_the_counters_with_every_commit(
    tmp_path, kitti_camera, database_url
):
    service = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = service.create("t", "drive", kitti_camera).id
    created = _session_row(service.store, sid)
    assert decode_part(created.map_header) == {
        "format": "selfsup3d.landmark_map", "version": 2, "camera": kitti_camera.as_dict(),
        "config": MapConfig().as_dict(),
    }  # fmt: skip
    for k in range(6):
        service.add_frame("t", sid, _frame(kitti_camera, k))
    row = _session_row(service.store, sid)
    direct = _direct(kitti_camera, range(6))
    assert (row.map_header, row.map_header_version) == (created.map_header, 0)
    assert (row.version, row.map_revision, row.map_next_id) == (
        6, direct.revision, direct.state.next_id)  # fmt: skip
    # A reader that holds the header catches up without it; a cold load has it.
    changes = service.store.load_map_changes(sid, 3)
    assert changes is not None and changes[1].header is None
    assert changes[1].revision == direct.revision
    service._maps.clear()
    assert service._maps.get(sid)[1].to_state() == direct.to_state()
    service.store.close()


def test_a_store_written_before_the_counters_moved_loads_and_carries_on(tmp_path, kitti_camera):
    """tests/service/data/store_0007.sqlite was written by the service at store revision 0007
    (commit 85f7aef): session "drive" of tenant t, frames 0–7 of a lead car driving 15 m
    ahead of the camera and STATIC_CARS (:func:`_frame`), sent alternately through two
    services on one store; an empty session "empty". Its headers hold the counters, rewritten
    at every commit."""
    db = tmp_path / "selfsup3d.sqlite"
    shutil.copy(DATA / "store_0007.sqlite", db)
    with sqlite3.connect(db) as conn:
        old_headers = {name: decode_state(h) for name, h in
                       conn.execute("SELECT name, map_header FROM sessions")}  # fmt: skip
    assert _versions(db) == (7, "0007")
    assert (old_headers["drive"]["revision"], old_headers["empty"]["revision"]) == (8, 0)
    store = Store(tmp_path, fsync=False)
    assert _versions(db) == (8, HEAD)
    service = SessionService(store, registry=None)
    ids = {s.name: s.id for s in store.list_sessions("t")}
    reference = _direct(kitti_camera, range(8))
    for name, old in old_headers.items():
        row = _session_row(store, ids[name])
        assert (row.map_revision, row.map_next_id) == (old["revision"], old["next_id"])
        assert decode_part(row.map_header) == {
            k: v for k, v in old.items() if k not in ("revision", "next_id")
        }  # fmt: skip
    assert old_headers["drive"]["next_id"] == reference.state.next_id
    _, parts, poses = store.load_map_parts(ids["drive"])
    stored = LandmarkMap.from_parts(parts, poses)
    # Computed by the code of that time (maybe on another machine): alike to the last bits.
    _assert_alike(stored.to_state(), reference.to_state())
    for k in range(8):
        _assert_alike(
            [d.as_dict() for d in stored.labels_for_frame(k)],
            [d.as_dict() for d in reference.labels_for_frame(k)],
        )
    # The upgraded store carries on: new frames append to the old rows, a reader catches up.
    other = SessionService(Store(tmp_path, fsync=False), registry=None)
    assert other._maps.get(ids["drive"])[1].revision == 8
    for k in range(8, 12):
        frame = _frame(kitti_camera, k)
        service.add_frame("t", ids["drive"], frame)
        reference.add_frame(k, ego_pose(k), frame.detections)
        service.add_frame("t", ids["empty"], frame)
    for worker in (service, other):
        _assert_alike(worker._maps.get(ids["drive"])[1].to_state(), reference.to_state())
    service._maps.clear()
    _assert_alike(service._maps.get(ids["drive"])[1].to_state(), reference.to_state())
    assert (
        service._maps.get(ids["empty"])[1].to_state()
        == _direct(kitti_camera, range(8, 12)).to_state()
    )
    store.close()
    other.store.close()


def test_revision_8_downgrades_to_the_counters_in_the_header_and_back(
    tmp_path, kitti_camera, database_url
):
    """0008 on both engines: downgraded, each header holds the counters again (as the code
    before wrote it) and the columns are gone; upgraded again, the map reads back the same."""
    from alembic import command

    from service.store.migrate import _config

    service = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = service.create("t", "drive", kitti_camera).id
    for k in range(5):
        service.add_frame("t", sid, _frame(kitti_camera, k))
    reference = service._maps.get(sid)[1].to_state()
    store = service.store
    with store._write() as conn:
        command.downgrade(_config(conn), "0007")
    with store.engine.connect() as conn:
        columns = {c["name"] for c in inspect(conn).get_columns("sessions")}
        header = decode_state(conn.execute(text("SELECT map_header FROM sessions")).scalar())
    assert not {"map_next_id", "map_header_version"} & columns
    assert (header["revision"], header["next_id"]) == (reference["revision"], reference["next_id"])
    store.close()
    upgraded = Store(tmp_path, database_url=database_url)
    row = _session_row(upgraded, sid)
    assert (row.map_revision, row.map_next_id) == (reference["revision"], reference["next_id"])
    assert "revision" not in decode_part(row.map_header)
    _, parts, poses = upgraded.load_map_parts(sid)
    assert LandmarkMap.from_parts(parts, poses).to_state() == reference
    upgraded.close()
