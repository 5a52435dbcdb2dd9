"""mapping.benchmark.simulate: the benchmark's noise models, each seeded and doing what it documents."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.benchmark.decoys import Decoys
from mapping.benchmark.simulate import (
    CALIBRATED,
    HEADING_BIAS,
    NOISE_MODELS,
    OCCLUSION_RUNS,
    NamedNoise,
    NoiseModel,
    SimulatedDetector,
    TrajectoryNoise,
    drive_detections,
)
from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import (
    is_rigid,
    make_transform,
    rot_y,
    wrap_angle,
    yaw_from_rotation,
)


def car(camera, track: int, x: float, z: float, occluded: int = 0, ry: float = 0.3) -> Detection:
    """A ground-truth car at (x, 1.65, z) in the camera frame, with its projected 2D box."""
    dims, loc = (1.5, 1.6, 3.9), (x, 1.65, z)
    box, _ = project_boxes(camera, box_corners(np.array(dims), np.array(loc), ry)[None])
    return Detection(
        type="Car", occluded=occluded, alpha=float(wrap_angle(ry - math.atan2(x, z))),
        bbox=tuple(float(v) for v in box[0]), dims=dims, location=loc, rotation_y=ry,
        track_id=track,
    )  # fmt: skip


def run(camera, noise: NoiseModel, frames: list[list[Detection]], seed: int = 0):
    det = SimulatedDetector(camera, NoiseModel(**{**noise.__dict__, "fp_rate": 0.0}), seed=seed)
    return [det.detect(gts) for gts in frames]


def test_named_models_are_the_documented_ones():
    assert set(NOISE_MODELS) == {
        "default", "harsh", "calibrated", "occlusion-runs", "trajectory", "heading-bias",
        "low-scores", "decoys", "bursty",
    }  # fmt: skip
    assert NOISE_MODELS["default"] == NamedNoise(NoiseModel(), None, NOISE_MODELS["default"].help)
    assert NOISE_MODELS["trajectory"].trajectory is not None
    assert all(m.trajectory is None for k, m in NOISE_MODELS.items() if k != "trajectory")
    assert all(m.decoys is None for k, m in NOISE_MODELS.items() if k != "decoys")
    with pytest.raises(ValueError, match="score_model"):
        NoiseModel(score_model="oracle")
    with pytest.raises(ValueError, match="hide_frames"):
        NoiseModel(hide_frames=(0, 5))
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="score_factor"):
            NoiseModel(score_factor=bad)


def test_low_scores_are_the_default_models_times_the_factor(kitti_camera):
    """The same seed draws the same detections, false positives (repeating ones too) included;
    only the emitted scores are multiplied."""
    frames = [[car(kitti_camera, t, -6.0 + 4 * t, 12.0 + 6 * t, t % 3) for t in range(4)]] * 30
    base = NoiseModel(fp_rate=1.0, fp_repeat=0.6)
    low = NoiseModel(fp_rate=1.0, fp_repeat=0.6, score_factor=0.6)
    a, b = (
        SimulatedDetector(kitti_camera, base, seed=3),
        SimulatedDetector(kitti_camera, low, seed=3),
    )
    for f in frames:
        da, db = a.detect(f), b.detect(f)
        assert [d.with_(score=None) for d in da] == [d.with_(score=None) for d in db]
        np.testing.assert_allclose([0.6 * d.score for d in da], [d.score for d in db])
    assert NOISE_MODELS["low-scores"].detector.score_factor == 0.6


@pytest.mark.parametrize("name", sorted(NOISE_MODELS))
def test_every_model_is_seeded(kitti_camera, name):
    frames = [[car(kitti_camera, t, -6.0 + 4 * t, 12.0 + 6 * t, t % 3) for t in range(4)]] * 30
    noise = NOISE_MODELS[name].detector
    a, b = (noise.build(kitti_camera, 3) for _ in range(2))
    first = [a.detect(f) for f in frames]
    assert first == [b.detect(f) for f in frames]
    other = noise.build(kitti_camera, 4)
    assert first != [other.detect(f) for f in frames]


def test_calibrated_scores_match_the_detection_rate(kitti_camera):
    """A car found with probability p scores around p, and p falls with occlusion and
    distance: per (occlusion, distance) cell, mean score ≈ detection rate within 0.05."""
    cells = [(0, 15.0), (1, 15.0), (2, 15.0), (0, 45.0)]
    frames = [[car(kitti_camera, k, 0.0, z, o) for k, (o, z) in enumerate(cells)]] * 1500
    found = run(kitti_camera, CALIBRATED, frames)
    rates, means = [], []
    for k in range(len(cells)):
        scores = [d.score for dets in found for d in dets if d.extra["gt_track_id"] == k]
        rates.append(len(scores) / len(frames))
        means.append(float(np.mean(scores)))
    np.testing.assert_allclose(means, rates, atol=0.05)
    assert rates[0] > rates[1] > rates[2] and rates[0] > rates[3]
    assert 0.3 <= means[1] <= 0.6 and rates[2] < 0.5  # partly / heavily occluded
    # The default model's scores stay high for a hard car: that is what calibration changes.
    default = run(kitti_camera, NoiseModel(), frames)
    hard = [d.score for dets in default for d in dets if d.extra["gt_track_id"] == 2]
    assert np.mean(hard) > means[2] + 0.2


def miss_runs(found: list[list[Detection]], track: int) -> list[int]:
    runs, current = [], 0
    for dets in found:
        if any(d.extra["gt_track_id"] == track for d in dets):
            if current:
                runs.append(current)
            current = 0
        else:
            current += 1
    return runs + ([current] if current else [])


def test_occlusion_runs_hide_occluded_cars_for_10_to_40_frames(kitti_camera):
    frames = [[car(kitti_camera, 0, -3.0, 15.0, 0), car(kitti_camera, 1, 3.0, 15.0, 2)]] * 2000
    found = run(kitti_camera, OCCLUSION_RUNS, frames)
    occluded, clear = miss_runs(found, 1), miss_runs(found, 0)
    long = [r for r in occluded if r >= 10]
    assert len(long) >= 20  # ~0.08 per frame outside the runs
    # Most long runs are one hidden run (10–40 frames); a few are two back to back.
    assert 10 <= np.median(long) <= 40
    assert np.mean([r <= 40 for r in long]) >= 0.7
    assert max(clear) < 10  # an unoccluded car never starts a run
    # Without the runs the same occluded car's misses are independent and short.
    plain = miss_runs(run(kitti_camera, NoiseModel(), frames), 1)
    assert max(plain) < 10


def test_heading_bias_is_persistent_per_car(kitti_camera):
    cars = [car(kitti_camera, t, -8.0 + 2.0 * t, 20.0, 0, ry=0.1 * t) for t in range(8)]
    found = run(kitti_camera, NoiseModel(**{**HEADING_BIAS.__dict__, "p_flip": 0.0}), [cars] * 200)
    bias = []
    for t, g in enumerate(cars):
        err = [wrap_angle(d.alpha - g.alpha) for dets in found for d in dets
               if d.extra["gt_track_id"] == t]  # fmt: skip
        bias.append(float(np.mean(err)))
    assert np.std(bias) > 0.5 * HEADING_BIAS.heading_bias  # each car its own bias
    assert np.max(np.abs(bias)) < 4 * HEADING_BIAS.heading_bias
    plain = run(kitti_camera, NoiseModel(p_flip=0.0), [cars] * 200)
    err = [wrap_angle(d.alpha - cars[d.extra["gt_track_id"]].alpha) for x in plain for d in x]
    assert abs(np.mean(err)) < 0.01  # the default model has no bias


def drive(n: int = 200, step: float = 1.0, turn: float = 0.01) -> np.ndarray:
    """(n, 4, 4) T_world_cam of a camera driving forward, turning slowly."""
    T, out = np.eye(4), []
    for _ in range(n):
        out.append(T.copy())
        T = T @ make_transform(rot_y(turn), np.array([0.0, 0.0, step]))
    return np.array(out)


def test_trajectory_noise_scales_and_drifts(rng):
    poses = drive()
    scaled = TrajectoryNoise(scale_error=0.03, yaw_drift_deg_per_100m=0.0).apply(poses, rng)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    ratio = np.linalg.norm(np.diff(scaled[:, :3, 3], axis=0), axis=1) / steps
    assert ratio == pytest.approx(np.full_like(ratio, ratio[0]), abs=1e-12)
    assert abs(ratio[0] - 1.0) == pytest.approx(0.03)
    np.testing.assert_allclose(scaled[:, :3, :3], poses[:, :3, :3])
    drifted = TrajectoryNoise(scale_error=0.0, yaw_drift_deg_per_100m=2.0).apply(poses, rng)
    turned = wrap_angle(yaw_from_rotation(drifted[:, :3, :3]) - yaw_from_rotation(poses[:, :3, :3]))
    travelled = np.r_[0.0, np.cumsum(steps)]
    np.testing.assert_allclose(np.abs(turned), np.radians(2.0) * travelled / 100.0, atol=1e-9)
    assert all(is_rigid(T) for T in drifted)
    np.testing.assert_array_equal(drifted[0], poses[0])
    a = TrajectoryNoise().apply(poses, np.random.default_rng(5))
    np.testing.assert_array_equal(a, TrajectoryNoise().apply(poses, np.random.default_rng(5)))
    assert TrajectoryNoise().apply(poses[:0], rng).shape == (0, 4, 4)
    with pytest.raises(ValueError, match="expected shape"):
        TrajectoryNoise().apply(poses[0], rng)


def test_decoys_stand_still_in_the_world_and_score_lower(kitti_camera):
    """One decoy every 40 m of a straight 300 m drive, each seen from the frames it is in view
    of, at one place in the world; read as a car less often and less confidently, with no
    ground-truth track. Without decoys, a drive's detections are the detector's frame by frame."""
    T = np.stack([make_transform(np.eye(3), np.array([0.0, 0.0, 1.5 * k])) for k in range(200)])
    decoys = Decoys()
    placed = decoys.place(T, np.random.default_rng(0))
    assert len(placed) == 7 and np.array_equal(placed, decoys.place(T, np.random.default_rng(0)))
    assert np.all(np.abs(placed[:, 0]) >= 4.0) and np.all(np.abs(placed[:, 0]) <= 10.0)
    seen = [decoys.in_view(kitti_camera, T[k], placed) for k in range(len(T))]
    assert all(3.0 <= d.location[2] <= 60.0 for frame in seen for d in frame)
    k = next(k for k, frame in enumerate(seen) if frame)
    d = seen[k][0]
    world = T[k] @ np.array([*d.location, 1.0])
    np.testing.assert_allclose(world[:3], placed[d.track_id, :3], atol=1e-9)
    frames = {k: [car(kitti_camera, 1, -3.0, 15.0)] for k in range(len(T))}
    noise = NamedNoise(NoiseModel(fp_rate=0.0, score_model="calibrated"), decoys=decoys)
    with_decoys = drive_detections(kitti_camera, T, frames, noise, seed=5)
    plain = drive_detections(kitti_camera, T, frames, NamedNoise(noise.detector), seed=5)
    detector = SimulatedDetector(kitti_camera, noise.detector, seed=5)
    assert plain == [detector.detect(frames[k]) for k in range(len(T))]
    read = [d for frame in with_decoys for d in frame if d.extra["gt_track_id"] is None]
    cars = sum(map(len, with_decoys)) - len(read)
    assert read and abs(cars - sum(map(len, plain))) <= 0.1 * cars  # the car, as often
    in_view = sum(map(len, seen))
    assert len(read) < 0.8 * in_view  # 0.6× as often as a car (found ≤ 0.93 of the time)
    assert max(d.score for d in read) <= 0.6  # 0.6× a calibrated score


def test_the_detector_sees_truncation_as_the_fraction_outside_the_image(kitti_tracking_dir):
    """KITTI tracking labels store truncation as a level (0, 1, 2); read as a fraction a
    truncated car (level ≥ 1) would never be detected. drive_detections hands the detector
    each car's measured fraction instead."""
    from mapping.benchmark.simulate import NOISE_MODELS, drive_detections, truncation_fractions
    from mapping.contracts.kitti import read_poses, read_projection, read_tracking_labels

    camera = Camera(read_projection(kitti_tracking_dir / "calib" / "0000.txt"), 1242, 375)
    gt = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    poses = read_poses(kitti_tracking_dir / "poses" / "0000.txt")
    by_level: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for cars in gt.values():
        for level, seen in zip(cars, truncation_fractions(camera, cars), strict=True):
            if level.type == "Car":
                by_level[int(level.truncated)].append(seen.truncated)
    # Level 0 is within the image (but for a few), level 1 cut by its border.
    assert np.percentile(by_level[0], 90) < 0.15 and np.percentile(by_level[1], 10) > 0.3
    found = drive_detections(camera, poses, gt, NOISE_MODELS["default"], 0)
    truncated = [d for frame in found for d in frame if d.truncated > 0.3]
    assert truncated and all(0.0 <= d.truncated <= 1.0 for frame in found for d in frame)
