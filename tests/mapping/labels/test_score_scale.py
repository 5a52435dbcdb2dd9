"""The label policy's score thresholds follow the drive's own score scale (mapping.labels.score_scale)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapping.benchmark.simulate import HARSH, SimulatedDetector
from mapping.contracts.kitti import read_poses, read_tracking_labels
from mapping.labels import score_scale
from mapping.landmark_map import LandmarkMap
from mapping.map.config import CalibrationOptions, LabelOptions, MapConfig
from tests.mapping.drives import STATIC_CARS, ego_pose, observe


def _drive(camera, config, score, frames=12):
    m = LandmarkMap(camera, config)
    for k in range(frames):
        m.add_frame(k, ego_pose(k), observe(camera, ego_pose(k), STATIC_CARS, score=score))
    return m


def test_estimate_is_the_upper_quartile_over_the_reference_never_above_one():
    # Scores that suit the thresholds: no change.
    assert score_scale.estimate(np.array([0.9, 0.95, 0.99]), 3, 0.85) == 1.0
    # The upper quartile of the best scores, not their median: the hard cars do not pull it.
    lows = np.array([0.2, 0.3, 0.5, 0.6, 0.6])
    assert score_scale.estimate(lows, 3, 0.85) == pytest.approx(0.6 / 0.85)
    for n in (3, 4, 7, 100):  # np.percentile's upper quartile, by one partition
        scores = np.random.default_rng(n).uniform(0.2, 0.8, n)
        top = np.percentile(scores, 75)
        assert score_scale.estimate(scores, 3, 0.85) == pytest.approx(top / 0.85, rel=1e-12)
    # Too few established landmarks, or off: as configured.
    assert score_scale.estimate(lows[:2], 3, 0.85) == 1.0
    assert score_scale.estimate(lows, 0, 0.85) == 1.0


def test_best_scores_set_and_remove_keep_one_dense_array():
    best, want = score_scale.BestScores(), {}
    rng = np.random.default_rng(0)
    for step in range(2000):  # past the first growth of the array, with holes filled
        lid = int(rng.integers(0, 150))
        if rng.uniform() < 0.3:
            best.remove(lid)
            want.pop(lid, None)
        else:
            best.set(lid, float(step))
            want[lid] = float(step)
        assert len(best) == len(want)
    assert best.as_dict() == want
    assert sorted(best.values()) == sorted(want.values())
    best.clear()
    assert len(best) == 0 and len(best.values()) == 0


def test_the_map_keeps_its_established_landmarks_in_step(kitti_camera):
    """The best scores the scale is measured on are those of the landmarks with
    ``min_observations`` inliers now, after every frame, replaced frame and reload."""
    m = _drive(kitti_camera, MapConfig(), 0.54)

    def established(m):
        n = m.config.labels.min_observations
        return {i: lm.best_score for i, lm in m.state.landmarks.items() if lm.n_inliers >= n}

    assert (
        m._calibration.established.as_dict() == established(m)
        and len(m._calibration.established) == 3
    )
    for k in range(12):  # every frame replaced by one without detections: none left
        m.add_frame(k, ego_pose(k), [])
    assert m._calibration.established.as_dict() == established(m) == {}
    again = LandmarkMap.from_state(
        json.loads(json.dumps(_drive(kitti_camera, MapConfig(), 0.54).to_state()))
    )
    assert (
        again._calibration.established.as_dict() == established(again)
        and len(again._calibration.established) == 3
    )


def test_a_detector_with_lower_scores_labels_the_same_cars(kitti_camera):
    """Three parked cars seen at score 0.54 (a detector whose scores run at 0.6× another's):
    with the thresholds as given (confirm 0.7) the map labels nothing once the cars are
    established; scaled to the drive, it labels them where the 0.9 detector does."""
    reference = [d.location for d in _drive(kitti_camera, MapConfig(), 0.9).labels_for_frame(6)]
    assert len(reference) == 3

    off = MapConfig(calibration=CalibrationOptions(score_scale_landmarks=0))
    assert _drive(kitti_camera, off, 0.54).labels_for_frame(6) == []

    m = _drive(kitti_camera, MapConfig(), 0.54)
    assert m.score_scale() == pytest.approx(0.54 / 0.85)
    labels = m.labels_for_frame(6)
    np.testing.assert_allclose([d.location for d in labels], reference, atol=1e-9)
    assert all(d.extra["score_scale"] == m.score_scale() for d in labels)
    # A function of the map's state: a reloaded map has the same scale.
    again = LandmarkMap.from_state(json.loads(json.dumps(m.to_state())))
    assert again.score_scale() == m.score_scale()


def test_young_landmarks_pass_through_at_the_scaled_score_unless_turned_off(kitti_camera):
    """A car that appears in the last two frames (a young landmark) at score 0.54, on a drive
    whose established cars score 0.54: its detection passes through at the scaled
    ``passthrough_score``; one above 1 turns pass-through off at any scale."""
    late = (9, np.array([1.0, 1.6, 30.0]), 0.5)

    def labels(config):
        m = LandmarkMap(kitti_camera, config)
        for k in range(12):
            cars = [*STATIC_CARS, late] if k >= 10 else STATIC_CARS
            m.add_frame(k, ego_pose(k), observe(kitti_camera, ego_pose(k), cars, score=0.54))
        assert m.score_scale() < 1.0
        return {d.extra["landmark_id"]: d.extra["n_inliers"] for d in m.labels_for_frame(11)}

    young = [n for n in labels(MapConfig()).values() if n < 5]
    assert young == [2]
    off = labels(MapConfig(labels=LabelOptions(passthrough_score=1.5)))
    assert [n for n in off.values() if n < 5] == []


def test_established_landmarks_stay_in_step_on_a_real_drive(kitti_tracking_dir, kitti_camera):
    """KITTI tracking 0000 under the harsh simulated detector (merges, deletions, a frame
    replaced): the map's established set equals the one recomputed from its landmarks."""
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    gt = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    detector = SimulatedDetector(kitti_camera, HARSH, seed=1)
    dets = [detector.detect(gt.get(k, [])) for k in range(len(poses))]
    m = LandmarkMap(kitti_camera, MapConfig())
    n = m.config.labels.min_observations
    for k, T in enumerate(poses):
        m.add_frame(k, T, dets[k])
        if k == 130:
            m.add_frame(120, poses[120], dets[121])  # a replaced frame
        expected = {i: lm.best_score for i, lm in m.state.landmarks.items() if lm.n_inliers >= n}
        assert m._calibration.established.as_dict() == expected, k
    assert len(m._calibration.established) >= 5
