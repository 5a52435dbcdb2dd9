"""The landmark map's saved state: its frame records name the pose ``T_world_cam``, and
states saved before (version 1, the pose under ``"T"``) still load to the same map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.landmark_map import LandmarkMap
from mapping.map.delta import FramePart, LandmarkPart, MapDelta, decode_part, encode_part
from mapping.map.state import STATE_VERSION
from tests.mapping.drives import ego_pose, run


def _as_version_1(state: dict) -> dict:
    """``state`` as the code of map state version 1 wrote it."""
    frames = [
        {("T" if k == "T_world_cam" else k): v for k, v in f.items()} for f in state["frames"]
    ]
    return {**state, "version": 1, "frames": frames}


def test_frame_records_name_the_pose_T_world_cam(kitti_camera):
    m, _ = run(kitti_camera, range(6))
    state = json.loads(json.dumps(m.to_state()))
    assert state["version"] == STATE_VERSION == 2
    for f in state["frames"]:
        assert "T" not in f
        T_world_cam = np.vstack([np.reshape(f["T_world_cam"], (3, 4)), [0, 0, 0, 1]])
        assert np.array_equal(T_world_cam, ego_pose(f["index"]))
    parts = m.take_delta(full=True).frames
    assert not any({"T", "T_world_cam"} & set(decode_part(f.record)) for f in parts)


def test_a_version_1_state_loads_to_the_same_map(kitti_camera, tmp_path):
    m, _ = run(kitti_camera, range(10))
    path = tmp_path / "map_state.json"  # a state file as the earlier code saved it
    path.write_text(json.dumps(_as_version_1(m.to_state())), encoding="utf-8")
    old = LandmarkMap.from_state(json.loads(path.read_text(encoding="utf-8")))
    assert old.to_state() == m.to_state()  # saved again: the current version
    for k in range(10):
        assert [d.as_dict() for d in old.labels_for_frame(k)] == [
            d.as_dict() for d in m.labels_for_frame(k)
        ]
    # Parts of version 1 (as a store of that version held them: each frame record with its
    # pose, "T"; each landmark record with its rows) rebuild the same map too.
    v1 = _as_version_1(m.to_state())
    header = {k: v for k, v in v1.items() if k not in ("frames", "landmarks")}
    parts = MapDelta(
        revision=v1["revision"],
        next_id=v1["next_id"],
        header=encode_part(header),
        frames=tuple(FramePart(f["index"], encode_part(f)) for f in v1["frames"]),
        landmarks=tuple(
            LandmarkPart.from_stored(lm["id"], encode_part(lm), b"") for lm in v1["landmarks"]
        ),
        full=True,
    )
    assert LandmarkMap.from_parts(parts, {}).to_state() == m.to_state()


def test_an_unknown_state_version_is_refused(kitti_camera):
    m, _ = run(kitti_camera, range(2))
    with pytest.raises(ValueError, match=r"version 2 \(or older\), got .* version 3"):
        LandmarkMap.from_state({**m.to_state(), "version": 3})
