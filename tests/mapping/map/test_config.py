"""MapConfig: every field typed and bounded; and the map's cost bounded whatever the settings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.contracts.detections import Detection
from mapping.geometry.transforms import make_transform
from mapping.landmark_map import LandmarkMap
from mapping.map.config import FLAT_NAMES, GROUPS, LabelOptions, MapConfig, option_specs
from mapping.map.landmark import Landmark


@pytest.mark.parametrize(
    ("path", "value", "why"),
    [
        ("association.iou_min", "x", "expected a number"),
        ("labels.min_depth", "1", "expected a number"),
        ("association.max_cost", float("inf"), "finite"),
        ("association.score_threshold", None, "expected a number"),
        ("association.orb_features", -5, "expected ≥ 1"),
        ("association.orb_features", 2.5, "expected an integer"),
        ("labels.min_observations", True, "expected an integer"),
        ("motion.heading", 1, "expected true or false"),
        ("association.classes", "Car", "expected a list of names"),
        ("association.classes", ["Car", ""], "names of 1 to 64"),
        ("association.classes", ["Car"] * 65, "at most 64"),
        ("fusion.weighting", "mean", "expected one of"),
        ("association.hash_cell", 0.0001, "expected ≥ 1"),
        ("association.max_range", 1e9, "expected ≤ 1000"),
        ("labels.frame_window", 0, "expected ≥ 1"),
        ("labels.passthrough_backed_score", 1.5, "expected ≤ 1"),
    ],
)
def test_a_bad_setting_is_refused_naming_its_field(path, value, why):
    group, name = path.split(".")
    with pytest.raises(ValueError, match=f"^{group}\\.{name}: .*{why}"):
        MapConfig.from_dict({group: {name: value}})
    flat = next(old for old, place in FLAT_NAMES.items() if place == (group, name))
    with pytest.raises(ValueError, match=f"^{group}\\.{name}: .*{why}"):
        MapConfig.from_dict({flat: value})  # the old flat name: the same message


def test_numbers_are_normalised_and_the_config_round_trips():
    config = MapConfig.from_dict({"association": {"hash_cell": 10, "classes": ["Car", "Van"]}})
    assert isinstance(config.association.hash_cell, float)
    assert config.association.classes == ("Car", "Van")
    assert MapConfig.from_dict(json.loads(json.dumps(config.as_dict()))) == config
    backed = MapConfig.from_dict({"labels": {"passthrough_backed_score": None}})
    assert backed.labels.passthrough_backed_score is None
    assert list(config.as_dict()) == list(GROUPS)  # every group, in order


def test_every_field_has_a_spec_its_default_passes():
    count = 0
    for group, kind in GROUPS.items():
        for name, _, default, spec in option_specs(kind):
            assert spec.help, name
            MapConfig.from_dict({group: {name: default}})  # the default is within its bounds
            count += 1
    assert count == len(FLAT_NAMES) == 74  # every field, each in one group, by its flat name too


def test_old_flat_configs_load_into_their_groups():
    # A flat config as written before the groups (map states, stored session options and
    # --config files hold it), every field at its default: the default config.
    flat = {old: MapConfig().as_dict()[group][name] for old, (group, name) in FLAT_NAMES.items()}
    assert len(flat) == 74 and "motion_z" in flat and "existence_labels" in flat
    assert MapConfig.from_dict(flat) == MapConfig()
    old = MapConfig.from_dict({"min_obs_motion": 6, "existence_labels": True, "hash_cell": 10})
    assert old.motion.min_observations == 6 and old.labels.min_observations == 5
    assert old.existence.enabled and old.association.hash_cell == 10.0
    # Both forms at once: each field once.
    both = MapConfig.from_dict({"motion_z": 2.0, "motion": {"window": 3}})
    assert (both.motion.z, both.motion.window) == (2.0, 3)
    with pytest.raises(ValueError, match=r"motion\.z: given twice"):
        MapConfig.from_dict({"motion_z": 2.0, "motion": {"z": 2.5}})
    with pytest.raises(ValueError, match=r"unknown fields \['labels.z', 'nope'\]"):
        MapConfig.from_dict({"nope": 1, "labels": {"z": 1}})
    with pytest.raises(ValueError, match="labels: expected an object"):
        MapConfig.from_dict({"labels": 3})


def test_updated_changes_only_what_it_is_given():
    base = MapConfig(labels=LabelOptions(min_observations=3))
    new = base.updated({"labels": {"nms_iou": 0.5}, "motion_z": 2.0})
    assert (new.labels.min_observations, new.labels.nms_iou, new.motion.z) == (3, 0.5, 2.0)
    assert base.labels.nms_iou == 0.7 and new.fusion is base.fusion  # groups are frozen
    with pytest.raises(ValueError, match="association: expected AssociationOptions"):
        MapConfig(association={"hash_cell": 10})  # type: ignore[arg-type]


def test_a_map_saved_with_a_flat_config_loads_and_takes_deltas(kitti_camera):
    m = LandmarkMap(kitti_camera, MapConfig(labels=LabelOptions(min_observations=3)))
    T = make_transform(np.eye(3), np.zeros(3))
    m.add_frame(0, T, _same_car(1))
    state = m.to_state()
    m.take_delta()
    flat = {old: m.config.as_dict()[g][n] for old, (g, n) in FLAT_NAMES.items()}
    old = LandmarkMap.from_state({**state, "config": flat})
    assert old.config == m.config
    m.add_frame(1, T, _same_car(1))
    delta = m.take_delta(full=True)  # with the header: its grouped config
    old.apply_delta(delta, {0: T, 1: T})  # applies to the map of the flat one
    assert old.to_state() == m.to_state()


def _same_car(n: int) -> list[Detection]:
    return [
        Detection(alpha=0.0, bbox=(600, 150, 680, 220), dims=(1.5, 1.6, 3.9),
                  location=(0.0, 1.6, 10.0), rotation_y=0.0, score=0.9)
        for _ in range(n)
    ]  # fmt: skip


def test_co_located_detections_cost_linear_not_quadratic(kitti_camera, monkeypatch):
    # N identical (fleet-side) detections in a frame: each landmark tried to merge with each
    # other one, N² frame intersections (1000 detections: 40 s a frame). Landmarks observed
    # in the frame being added share it and are skipped without an intersection.
    calls = []
    original = Landmark.shares_frames
    monkeypatch.setattr(Landmark, "shares_frames", lambda a, b: calls.append(1) or original(a, b))
    m = LandmarkMap(kitti_camera, MapConfig())
    T = make_transform(np.eye(3), np.zeros(3))
    for k in range(3):
        m.add_frame(k, T, _same_car(200))
    assert len(calls) <= 3 * 200  # was 19,900 in the first frame alone
