"""MapConfig: every field typed and bounded; and the map's cost bounded whatever the settings."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mapping import association as assoc
from mapping.detections import Detection
from mapping.geometry import make_transform
from mapping.landmark import Landmark
from mapping.landmark_map import LandmarkMap
from mapping.map_config import MapConfig, option_specs


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("iou_min", "x", "expected a number"),
        ("min_depth", "1", "expected a number"),
        ("max_cost", float("inf"), "finite"),
        ("score_threshold", None, "expected a number"),
        ("orb_features", -5, "expected ≥ 1"),
        ("orb_features", 2.5, "expected an integer"),
        ("min_observations", True, "expected an integer"),
        ("motion_heading", 1, "expected true or false"),
        ("classes", "Car", "expected a list of names"),
        ("classes", ["Car", ""], "names of 1 to 64"),
        ("classes", ["Car"] * 65, "at most 64"),
        ("weighting", "mean", "expected one of"),
        ("hash_cell", 0.0001, "expected ≥ 1"),
        ("max_range", 1e9, "expected ≤ 1000"),
        ("frame_window", 0, "expected ≥ 1"),
        ("passthrough_backed_score", 1.5, "expected ≤ 1"),
    ],
)
def test_a_bad_setting_is_refused_naming_its_field(field, value, why):
    with pytest.raises(ValueError, match=f"^{field}: .*{why}"):
        MapConfig.from_dict({field: value})


def test_numbers_are_normalised_and_the_config_round_trips():
    config = MapConfig.from_dict({"hash_cell": 10, "classes": ["Car", "Van"]})
    assert isinstance(config.hash_cell, float) and config.classes == ("Car", "Van")
    assert MapConfig.from_dict(config.as_dict()) == config
    assert MapConfig.from_dict({"passthrough_backed_score": None}).passthrough_backed_score is None


def test_every_field_has_a_spec_its_default_passes():
    specs = option_specs()
    assert len(specs) == len(MapConfig().as_dict())
    for name, _, default, spec in specs:
        assert spec.help, name
        MapConfig.from_dict({name: default})  # the default is within its own bounds


def test_spatial_hash_query_with_a_tiny_cell_ends():
    # A 0.1 mm cell over a 110 m ball is ~10^19 cells: the count overflowed int64 and the loop
    # ran for ever. Now the query scans the occupied cells instead.
    h = assoc.SpatialHash(1e-4)
    for i in range(50):
        h.insert(i, np.array([i * 3.0, 0.0, 0.0]))
    start = time.perf_counter()
    found = h.query(np.zeros(3), 110.0)
    assert time.perf_counter() - start < 5.0
    assert found == list(range(37))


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
