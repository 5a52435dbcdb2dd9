"""Incremental map persistence through the session service: two workers on one store, on both
engines (SQLite and PostgreSQL)."""

from __future__ import annotations

import json

import numpy as np
from sqlalchemy import inspect, select

from mapping.landmark_map import LandmarkMap
from service.sessions import FrameInput, SessionService
from service.store import Store, decode_state
from service.store.tables import frames, map_frames
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def _frame(camera, k: int) -> FrameInput:
    T = ego_pose(k)
    return FrameInput(k, 0.1 * k, T.ravel().tolist(), None, observe(camera, T, STATIC_CARS))


def test_two_workers_catch_up_from_the_rows_written_since(
    tmp_path, kitti_camera, monkeypatch, database_url
):
    a = SessionService(
        Store(tmp_path, database_url=database_url), registry=None
    )  # precomputed detections: no model
    b = SessionService(
        Store(tmp_path, database_url=database_url), registry=None
    )  # "another process" on the same files
    sid = a.create("t", "drive", kitti_camera).id
    reference = LandmarkMap(kitti_camera)
    full_loads = []
    load = b.store.load_map_parts
    monkeypatch.setattr(b.store, "load_map_parts", lambda s: full_loads.append(s) or load(s))
    order = [3, 0, 1, 7, 2, 5, 4, 6, 9, 8, 11, 10]  # out of order, alternating workers
    for n, k in enumerate(order):
        worker = (a, b)[n % 2]
        result = worker.add_frame("t", sid, _frame(kitti_camera, k))
        f = _frame(kitti_camera, k)
        reference.add_frame(k, np.asarray(f.T_world_cam).reshape(4, 4), f.detections)
        assert result.revision == reference.revision
        assert [d.as_dict() for d in result.labels] == [
            d.as_dict() for d in reference.labels_for_frame(k)
        ]
    assert full_loads == [sid]  # one cold load; every later miss was an incremental catch-up
    _, b_map = b._maps.get(sid)
    _, a_map = a._maps.get(sid)
    assert b_map.to_state() == a_map.to_state() == reference.to_state()
    # A retry is answered from the store on either worker.
    again = b.add_frame("t", sid, _frame(kitti_camera, order[0]))
    assert again.replayed and again.revision == reference.revision
    # A fresh process rebuilds the same map from the rows.
    _, cold = SessionService(Store(tmp_path, database_url=database_url), registry=None)._maps.get(
        sid
    )
    assert cold.to_state() == reference.to_state()


def test_a_commit_that_loses_the_race_is_redone_on_fresh_state(
    tmp_path, kitti_camera, database_url
):
    """Another worker commits between this one's map update and its commit: VersionConflict,
    the labels computed meanwhile are dropped, the frame is redone on the new map."""
    a = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    b = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = a.create("t", "drive", kitti_camera).id
    a.add_frame("t", sid, _frame(kitti_camera, 0))
    real_commit, calls = a.store.commit_frames, []

    def racing_commit(*args, **kwargs):
        calls.append(args[1])  # the version the map update was computed from
        if len(calls) == 1:
            b.add_frame("t", sid, _frame(kitti_camera, 2))  # wins the race
        return real_commit(*args, **kwargs)

    a.store.commit_frames = racing_commit
    result = a.add_frame("t", sid, _frame(kitti_camera, 1))
    assert calls == [1, 2] and not result.replayed
    reference = LandmarkMap(kitti_camera)
    for k in (0, 2, 1):
        f = _frame(kitti_camera, k)
        reference.add_frame(k, np.asarray(f.T_world_cam).reshape(4, 4), f.detections)
    assert result.revision == reference.revision
    assert [d.as_dict() for d in result.labels] == [
        d.as_dict() for d in reference.labels_for_frame(1)
    ]
    assert a.metrics.conflicts._value.get() == 1
    assert a._maps.get(sid)[1].to_state() == reference.to_state()


def test_the_pose_is_stored_once_in_the_frame_row(tmp_path, kitti_camera, database_url):
    """The frames row holds T_world_cam; the map's frame rows hold no pose, and a map read
    back from the rows (a cold load, a catch-up) has every pose and the same labels."""
    a = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    b = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    sid = a.create("t", "drive", kitti_camera).id
    reference = LandmarkMap(kitti_camera)
    for k in range(8):
        f = _frame(kitti_camera, k)
        a.add_frame("t", sid, f)
        reference.add_frame(k, ego_pose(k), f.detections)
        if k == 3:
            b._maps.get(sid)  # b holds the map at frame 3 and catches up from the rows below
    with a.store.engine.connect() as conn:
        columns = {c["name"] for c in inspect(conn).get_columns("frames")}
        poses = dict(conn.execute(select(frames.c.idx, frames.c.T_world_cam)).all())
        records = [decode_state(s) for s in conn.execute(select(map_frames.c.state)).scalars()]
    assert "T_world_cam" in columns and "pose" not in columns
    assert {k: json.loads(v) for k, v in poses.items()} == {
        k: ego_pose(k).ravel().tolist() for k in range(8)
    }
    assert len(records) == 8 and not any({"T", "T_world_cam"} & set(r) for r in records)
    assert a.store.get_frame(sid, 5).T_world_cam == ego_pose(5).ravel().tolist()
    cold_service = SessionService(Store(tmp_path, database_url=database_url), registry=None)
    for _, landmark_map in (cold_service._maps.get(sid), b._maps.get(sid)):  # cold; caught up
        assert landmark_map.to_state() == reference.to_state()
        for k in range(8):
            assert np.array_equal(landmark_map.state.frames.T_world_cam(k), ego_pose(k))
            assert [d.as_dict() for d in landmark_map.labels_for_frame(k)] == [
                d.as_dict() for d in reference.labels_for_frame(k)
            ]
