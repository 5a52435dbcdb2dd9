"""A session an earlier version stored, with the map options in their old flat form (before
MapConfig had groups), keeps working on both engines: its frames, its labels and the map
a second service catches up on are those of the same session created today."""

from __future__ import annotations

import dataclasses

import pytest
from pydantic import ValidationError

from mapping.landmark_map import LandmarkMap
from mapping.map.config import FLAT_NAMES, MapConfig
from mapping.map.delta import decode_part, encode_part
from service.schemas import SessionOptions
from service.sessions import FrameInput, SessionService
from service.store import Store
from tests.mapping.drives import STATIC_CARS, ego_pose, observe

# Non-default settings in three groups, by their old names.
FLAT = {"min_observations": 3, "motion_z": 2.5, "gate_perp_abs": 1.0}


def _flat(config: MapConfig) -> dict:
    """``config`` as the flat MapConfig wrote it."""
    grouped = config.as_dict()
    return {old: grouped[group][name] for old, (group, name) in FLAT_NAMES.items()}


def test_a_session_stored_with_flat_map_options_runs_as_a_grouped_one(
    tmp_path, kitti_camera, database_url
):
    store = Store(tmp_path, database_url=database_url, fsync=False)
    a, b = SessionService(store, registry=None), SessionService(store, registry=None)
    config = MapConfig.from_dict(FLAT)
    assert config.labels.min_observations == 3 and config.motion.z == 2.5
    # As the earlier version stored it: flat options, and a flat config in the map header.
    initial = LandmarkMap(kitti_camera, config).take_delta(full=True)
    header = {**decode_part(initial.header), "config": _flat(config)}
    initial = dataclasses.replace(initial, header=encode_part(header))
    old = store.create_session(
        "old", "t", "old", "stream", "open", kitti_camera.as_dict(),
        {"score_threshold": 0.3, "nms_iou": 0.5, "map": _flat(config)}, initial,
    ).id  # fmt: skip
    grouped_map = {
        "labels": {"min_observations": 3},
        "motion": {"z": 2.5},
        "association": {"gate_perp_abs": 1.0},
    }
    new = a.create("t", "new", kitti_camera, SessionOptions.model_validate({"map": grouped_map}))
    assert new.options["map"] == config.as_dict()
    for k in range(12):
        T = ego_pose(k)
        frame = FrameInput(
            k, 0.1 * k, T.ravel().tolist(), None, observe(kitti_camera, T, STATIC_CARS)
        )
        # Alternately through two services: each catches up with the other's deltas.
        answers = [(a if k % 2 else b).add_frame("t", sid, frame) for sid in (old, new.id)]
        assert answers[0].labels == answers[1].labels
    assert a._maps.get(old)[1].config == config
    for k in (0, 6, 11):
        assert a.labels("t", old, k)[2] == b.labels("t", new.id, k)[2]
        assert len(a.labels("t", old, k)[2]) == len(STATIC_CARS)
    assert (
        a._maps.get(old)[1].to_state()["landmarks"]
        == b._maps.get(new.id)[1].to_state()["landmarks"]
    )


def test_flat_options_given_twice_are_refused():
    with pytest.raises(ValidationError, match=r"motion\.z: given twice"):
        SessionOptions.model_validate({"map": {"motion_z": 2.0, "motion": {"z": 3.0}}})


def test_stored_flat_options_read_as_the_typed_options():
    stored = {"score_threshold": 0.3, "nms_iou": 0.5, "map": FLAT}
    options = SessionOptions.from_store(stored)
    assert options.map_config() == MapConfig.from_dict(FLAT)
    assert SessionOptions.from_store({}) == SessionOptions()  # the oldest: defaults
