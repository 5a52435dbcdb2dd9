"""Incremental map persistence: deltas applied in order reproduce the map exactly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mapping.benchmark.simulate import SimulatedDetector
from mapping.contracts.kitti import read_poses, read_tracking_labels
from mapping.landmark_map import LandmarkMap
from mapping.map.config import AssociationOptions, LabelOptions, MapConfig
from mapping.map.delta import FramePart, LandmarkPart, MapDelta, decode_part, encode_part
from mapping.map.observations import N_COLUMNS
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def _poses(m: LandmarkMap, delta: MapDelta) -> dict[int, np.ndarray]:
    """The poses of a delta's frames, as its receiver has them (each frame's own input)."""
    return {f.index: m.state.frames.T_world_cam(f.index) for f in delta.frames}


class PartStore:
    """What the service stores, as opaque bytes by key: the header, the counters, frame
    parts, landmark parts and their observation rows (kept whole here, not in runs), and
    each frame's pose (taken with the frame, apart from the map's parts)."""

    def __init__(self):
        self.header: bytes | None = None
        self.counters = (0, 0)
        self.frames: dict[int, bytes] = {}
        self.poses: dict[int, np.ndarray] = {}
        self.landmarks: dict[int, tuple[bytes, bytes]] = {}
        self.sizes: list[int] = []

    def apply(self, delta: MapDelta, poses: dict[int, np.ndarray]) -> None:
        if delta.full:
            self.frames.clear()
            self.landmarks.clear()
        if delta.header is not None:
            self.header = delta.header
        self.counters = (delta.revision, delta.next_id)
        for lid in delta.deleted_landmarks:
            self.landmarks.pop(lid, None)
        for f in delta.frames:
            self.frames[f.index] = f.record
            self.poses[f.index] = poses[f.index]
        for lm in delta.landmarks:
            rows = lm.rows()
            if lm.obs_from:  # continues the rows stored: keep the first ``obs_from`` of them
                rows = self.landmarks[lm.id][1][: lm.obs_from * 8 * N_COLUMNS] + rows
            self.landmarks[lm.id] = (lm.fused, rows)
        self.sizes.append(len(delta.frames) + len(delta.landmarks))

    def parts(self) -> MapDelta:
        return MapDelta(
            revision=self.counters[0],
            next_id=self.counters[1],
            header=self.header,
            frames=tuple(FramePart(i, r) for i, r in self.frames.items()),
            landmarks=tuple(
                LandmarkPart.from_stored(lid, fused, rows)
                for lid, (fused, rows) in self.landmarks.items()
            ),
            full=True,
        )

    def load(self) -> LandmarkMap:
        return LandmarkMap.from_parts(self.parts(), self.poses)


def _stored(delta: MapDelta) -> MapDelta:
    """The delta as a store gives it back: its landmark parts read again from their bytes."""
    parts = tuple(LandmarkPart.from_stored(lm.id, lm.fused, lm.rows()) for lm in delta.landmarks)
    assert parts == delta.landmarks
    return dataclasses.replace(delta, landmarks=parts)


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


def _give(store: PartStore, follower: LandmarkMap, m: LandmarkMap, delta: MapDelta) -> None:
    """``delta`` to the store and (as the store gives it back) to the follower."""
    poses = _poses(m, delta)
    store.apply(delta, poses)
    follower.apply_delta(_stored(delta), poses)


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
    _give(store, follower, m, m.take_delta())
    deleted = 0
    for step, k in enumerate(order):
        m.add_frame(*frames[k])
        if step % 17 == 5:
            delta = m.take_delta()
            m.add_frame(*frames[k])  # identical retry: nothing more to store
            retry = m.take_delta()
            assert retry.frames == retry.landmarks == retry.deleted_landmarks == ()
            assert (retry.revision, retry.next_id) == (delta.revision, delta.next_id)
            _give(store, follower, m, delta)
        if step % 29 == 7:
            m.add_frame(frames[k][0], frames[k][1], [])  # replaced
        delta = m.take_delta()
        assert delta.header is None and not delta.full  # the first delta had it
        deleted += len(delta.deleted_landmarks)
        _give(store, follower, m, delta)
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
    first = m.take_delta()
    header = decode_part(first.header)
    assert header == {"format": "selfsup3d.landmark_map", "version": 2,
                      "camera": kitti_camera.as_dict(), "config": MapConfig().as_dict()}  # fmt: skip
    for k, T, dets in _sequence(kitti_tracking_dir, kitti_camera, 30):
        m.add_frame(k, T, dets)
    store = PartStore()
    store.frames[999] = b"stale"
    full = m.take_delta(full=True)
    assert full.full and full.header == first.header  # a full delta has the header again
    store.apply(full, _poses(m, full))
    assert store.load().to_state() == m.to_state()
    empty = m.take_delta()
    assert empty.frames == empty.landmarks == empty.deleted_landmarks == ()
    assert empty.header is None and (empty.revision, empty.next_id) == (m.revision, m.state.next_id)
    with pytest.raises(ValueError, match="no header"):
        LandmarkMap.from_parts(MapDelta(0, 0), {})
    with pytest.raises(ValueError, match="format"):
        LandmarkMap.from_parts(dataclasses.replace(full, header=encode_part({"format": "x"})), {})
    with pytest.raises(ValueError, match="frame 0: no pose"):
        LandmarkMap.from_parts(full, {})
    other = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(frame_window=3)))
    with pytest.raises(ValueError, match="config"):
        other.apply_delta(m.take_delta(full=True), store.poses)
    # A map rebuilt from its parts: the store holds its header, its deltas leave it out.
    rebuilt = store.load()
    assert rebuilt.take_delta().header is None
    # One from a saved state may go to a store that never saw it: its first delta has it.
    assert LandmarkMap.from_state(m.to_state()).take_delta().header == first.header


def test_frame_parts_hold_no_pose(kitti_camera):
    """A frame part is the frame's record without its pose; a map is loaded with the poses
    given apart (the given one counts, over one a legacy record holds)."""
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(3):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS))
    delta = m.take_delta()
    records = [decode_part(f.record) for f in delta.frames]
    assert [r["index"] for r in records] == [0, 1, 2]
    assert not any({"T", "T_world_cam"} & set(r) for r in records)
    poses = {k: ego_pose(k).ravel().tolist() for k in range(3)}  # as a frame row holds them
    assert LandmarkMap.from_parts(delta, poses).to_state() == m.to_state()
    # A record that kept its own pose (as a store of map state version 1 held some).
    own = dataclasses.replace(delta, frames=tuple(
        FramePart(f.index, encode_part({**decode_part(f.record),
                                        "T": ego_pose(f.index)[:3].ravel().tolist()}))
        for f in delta.frames))  # fmt: skip
    assert LandmarkMap.from_parts(own, {}).to_state() == m.to_state()
    assert LandmarkMap.from_parts(own, poses).to_state() == m.to_state()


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
    full = m.take_delta(full=True)
    store.apply(full, _poses(m, full))
    state = m.to_state()
    m = LandmarkMap.from_state({**state, "config": MapConfig().as_dict()})
    changed = m.take_delta()  # another config: the delta has its header
    assert decode_part(changed.header)["config"] == MapConfig().as_dict()
    store.apply(changed, {})
    m.add_frame(3, ego_pose(3), observe(kitti_camera, ego_pose(3), STATIC_CARS[:1]))
    delta = m.take_delta()
    assert len(m) == 2 and len(delta.deleted_landmarks) == 1  # one merge per add
    rewritten = [f.index for f in delta.frames]
    assert len(rewritten) == 2 and rewritten[0] < 3 == rewritten[1]  # an old frame renamed
    store.apply(delta, _poses(m, delta))
    _check_consistent(m)
    assert store.load().to_state() == m.to_state()


def test_a_landmark_part_carries_only_its_new_rows(kitti_camera):
    """A landmark seen in frame after frame sends each delta its new row, not all of them;
    a receiver without its earlier rows refuses such a part."""
    m = LandmarkMap(kitti_camera, MapConfig())
    follower = LandmarkMap(kitti_camera, MapConfig())
    follower.apply_delta(m.take_delta(full=True), {})
    for k in range(12):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS))
        delta = _stored(m.take_delta())
        if k >= 1:
            assert [lm.obs_from for lm in delta.landmarks] == [k] * len(STATIC_CARS)
            assert all(lm.obs.shape == (1, N_COLUMNS) for lm in delta.landmarks)
            assert all(decode_part(lm.fused)["obs_rows"] == k + 1 for lm in delta.landmarks)
        follower.apply_delta(delta, {k: ego_pose(k)})
    assert follower.to_state() == m.to_state()
    stranger = LandmarkMap(kitti_camera, MapConfig())
    with pytest.raises(ValueError, match="continue from row 11"):
        stranger.apply_delta(delta, {11: ego_pose(11)})
    with pytest.raises(ValueError, match="corrupt"):
        LandmarkPart.from_stored(0, delta.landmarks[0].fused, b"\0" * 12)


def test_rows_saved_narrower_are_written_again_whole(kitti_camera):
    """A landmark whose rows were saved before the box columns (25 wide) loads with NaN
    boxes, and its next part carries all its rows in the current width: none of the stored
    narrower rows is continued by wider ones."""
    m = LandmarkMap(kitti_camera, MapConfig())
    for k in range(4):
        m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), STATIC_CARS[:1]))
    (part,) = m.take_delta(full=True).landmarks
    fields = {k: v for k, v in decode_part(part.fused).items() if k != "obs_columns"}
    narrow = LandmarkPart.from_stored(part.id, encode_part(fields), part.obs[:, :25].tobytes())
    assert narrow.obs.shape == (4, N_COLUMNS) and np.isnan(narrow.obs[:, 25:]).all()
    old = m.take_delta(full=True)
    old = dataclasses.replace(old, landmarks=(narrow,))
    loaded = LandmarkMap.from_parts(old, {k: ego_pose(k) for k in range(4)})
    loaded.add_frame(4, ego_pose(4), observe(kitti_camera, ego_pose(4), STATIC_CARS[:1]))
    (again,) = loaded.take_delta().landmarks
    assert again.obs_from == 0 and len(again.obs) == 5
