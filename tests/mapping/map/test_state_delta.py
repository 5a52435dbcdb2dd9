"""Incremental map persistence: deltas applied in order reproduce the map exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.benchmark.simulate import SimulatedDetector
from mapping.contracts.kitti import read_poses, read_tracking_labels
from mapping.landmark_map import LandmarkMap
from mapping.map.config import AssociationOptions, LabelOptions, MapConfig
from mapping.map.landmark_record import decode_array, encode_array
from mapping.map.observations import N_COLUMNS
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


class PartStore:
    """What the service stores: header, frame rows and landmark rows, upserted by key."""

    def __init__(self):
        self.header: dict | None = None
        self.frames: dict[int, str] = {}
        self.landmarks: dict[int, str] = {}
        self.sizes: list[int] = []

    def apply(self, delta: dict) -> None:
        delta = json.loads(json.dumps(delta))  # what a store gets back: plain JSON
        if delta["full"]:
            self.frames.clear()
            self.landmarks.clear()
        self.header = delta["header"]
        for lid in delta["deleted_landmarks"]:
            self.landmarks.pop(lid, None)
        for f in delta["frames"]:
            self.frames[f["index"]] = json.dumps(f)
        for lm in delta["landmarks"]:
            start = lm.pop("obs_from", 0)
            if start:  # continues the rows stored: keep the first ``start`` of them
                held = json.loads(self.landmarks[lm["id"]])
                rows = decode_array(held["obs"], "<f8", N_COLUMNS)[:start]
                new = decode_array(lm["obs"], "<f8", N_COLUMNS)
                lm["obs"] = encode_array(np.vstack([rows, new]), "<f8")
            self.landmarks[lm["id"]] = json.dumps(lm)
        self.sizes.append(len(delta["frames"]) + len(delta["landmarks"]))

    def load(self) -> LandmarkMap:
        return LandmarkMap.from_parts(
            self.header,
            [json.loads(v) for v in self.frames.values()],
            [json.loads(v) for v in self.landmarks.values()],
        )


def _sequence(kitti_tracking_dir, kitti_camera, n: int):
    gt = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    det = SimulatedDetector(kitti_camera, seed=0)
    return [(k, poses[k], det.detect(gt.get(k, []))) for k in range(n)]


def _check_consistent(m: LandmarkMap) -> None:
    """Every frame names only landmarks that hold one of its observations."""
    for index in m.frame_indices():
        for lid in m.assignments(index):
            if lid is not None:
                assert m.state.landmarks[lid].observed_in(index), (index, lid)


def test_deltas_in_order_reproduce_the_map(kitti_tracking_dir, kitti_camera, rng):
    frames = _sequence(kitti_tracking_dir, kitti_camera, 120)
    order = list(range(len(frames)))
    # Out of order in blocks, plus re-adds: identical (no-op) and replaced (empty) frames.
    for a in range(0, len(order), 10):
        block = order[a : a + 10]
        rng.shuffle(block)
        order[a : a + 10] = block
    m = LandmarkMap(kitti_camera, MapConfig())
    store, follower = PartStore(), LandmarkMap(kitti_camera, MapConfig())
    store.apply(m.take_delta())
    deleted = 0
    for step, k in enumerate(order):
        m.add_frame(*frames[k])
        if step % 17 == 5:
            delta = m.take_delta()
            m.add_frame(*frames[k])  # identical retry: nothing more to store
            retry = m.take_delta()
            assert retry["frames"] == retry["landmarks"] == retry["deleted_landmarks"] == []
            store.apply(delta)
            follower.apply_delta(json.loads(json.dumps(delta)))
        if step % 29 == 7:
            m.add_frame(frames[k][0], frames[k][1], [])  # replaced
        delta = m.take_delta()
        deleted += len(delta["deleted_landmarks"])
        store.apply(delta)
        follower.apply_delta(json.loads(json.dumps(delta)))
        if step % 40 == 39:
            assert store.load().to_state() == m.to_state()
    assert deleted > 0  # replacements emptied landmarks
    _check_consistent(m)
    rebuilt = store.load()
    assert rebuilt.to_state() == m.to_state() == follower.to_state()
    assert rebuilt.landmarks_json() == m.landmarks_json()
    for k in (3, 50, 119):
        assert [d.as_dict() for d in rebuilt.labels_for_frame(k)] == [
            d.as_dict() for d in m.labels_for_frame(k)
        ]
    # The rebuilt map carries on exactly like the original (association and fusion).
    extra = _sequence(kitti_tracking_dir, kitti_camera, 140)[120:]
    for k, T, dets in extra:
        assert m.add_frame(k, T, dets) == rebuilt.add_frame(k, T, dets)
    assert rebuilt.take_delta() == m.take_delta()
    # Per-frame deltas stay small: the added frame and a handful of landmarks.
    assert max(store.sizes[1:]) <= 8 and len(m.to_state()["landmarks"]) > 20


def test_full_delta_and_headers(kitti_tracking_dir, kitti_camera):
    m = LandmarkMap(kitti_camera, MapConfig())
    for k, T, dets in _sequence(kitti_tracking_dir, kitti_camera, 30):
        m.add_frame(k, T, dets)
    store = PartStore()
    store.frames[999] = "stale"
    store.apply(m.take_delta(full=True))
    assert store.load().to_state() == m.to_state()
    empty = m.take_delta()
    assert empty["frames"] == empty["landmarks"] == empty["deleted_landmarks"] == []
    assert empty["header"]["revision"] == m.revision
    with pytest.raises(ValueError, match="format"):
        LandmarkMap.from_parts({"format": "other"}, [], [])
    other = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(frame_window=3)))
    with pytest.raises(ValueError, match="config"):
        other.apply_delta(m.take_delta())


def test_a_merge_rewrites_old_frames_in_the_delta(kitti_camera):
    # Duplicates first (association and merging off), then a normal map merges them.
    split = MapConfig(
        association=AssociationOptions(
            max_cost=-1.0, merge_distance_abs=-1.0, merge_distance_rel=0.0
        )
    )
    m = LandmarkMap(kitti_camera, split)
    for k in range(3):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS[:1]))
    assert len(m) == 3
    store = PartStore()
    store.apply(m.take_delta(full=True))
    state = m.to_state()
    m = LandmarkMap.from_state({**state, "config": MapConfig().as_dict()})
    store.header = m.take_delta()["header"]
    m.add_frame(3, ego_pose(3), observe(kitti_camera, ego_pose(3), STATIC_CARS[:1]))
    delta = m.take_delta()
    assert len(m) == 2 and len(delta["deleted_landmarks"]) == 1  # one merge per add
    rewritten = sorted(f["index"] for f in delta["frames"])
    assert len(rewritten) == 2 and rewritten[0] < 3 == rewritten[1]  # an old frame renamed
    store.apply(delta)
    _check_consistent(m)
    assert store.load().to_state() == m.to_state()


def test_a_landmark_record_carries_only_its_new_rows(kitti_camera):
    """A landmark seen in frame after frame sends each delta its new row, not all of them;
    a receiver without its earlier rows refuses such a record."""
    m = LandmarkMap(kitti_camera, MapConfig())
    follower = LandmarkMap(kitti_camera, MapConfig())
    follower.apply_delta(m.take_delta(full=True))
    for k in range(12):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS))
        delta = json.loads(json.dumps(m.take_delta()))
        if k >= 1:
            assert [lm["obs_from"] for lm in delta["landmarks"]] == [k] * len(STATIC_CARS)
            assert all(len(decode_array(lm["obs"], "<f8", N_COLUMNS)) == 1
                       for lm in delta["landmarks"])  # fmt: skip
        follower.apply_delta(delta)
    assert follower.to_state() == m.to_state()
    stranger = LandmarkMap(kitti_camera, MapConfig())
    with pytest.raises(ValueError, match="continue from row 11"):
        stranger.apply_delta(delta)
