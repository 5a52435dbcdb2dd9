"""mapping/benchmark/keyframes.py: the from-scratch keyframe baselines of the review-effort
benchmark (image-space and world-frame interpolation, the greedy rule, the drive's cheapest
tracks)."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.benchmark.keyframes import (
    KeyframePlan,
    cheapest_tracks,
    greedy_keyframes,
    ground_truth_tracks,
    image_keyframes,
    interpolate_image_boxes,
    interpolate_world_boxes,
    project_world_boxes,
    world_keyframes,
)
from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.reprojection import project_landmarks
from mapping.geometry.transforms import make_transform, rot_y, wrap_angle
from mapping.review.cars import interpolate
from mapping.review.corrections import WorldBox

DIMS = (1.5, 1.6, 3.9)


def drive(camera, cars_world, n: int = 30, step: float = 1.0, yaw_rate: float = 0.0):
    """Poses of a camera driving along +z (turning ``yaw_rate`` rad a frame) and the ground
    truth of cars given as frame → (x, z, heading) in the world (None: not there)."""
    poses, labels = [], {}
    for k in range(n):
        T = make_transform(rot_y(yaw_rate * k), np.array([0.0, 0.0, step * k]))
        poses.append(T)
        frame = []
        for track, where in enumerate(cars_world):
            at = where(k)
            if at is None:
                continue
            x, z, heading = at
            p_cam = np.linalg.inv(T) @ np.array([x, 1.65, z, 1.0])
            ry = float(wrap_angle(heading - yaw_rate * k))
            box, ok = project_boxes(camera, box_corners(np.array(DIMS), p_cam[:3], ry)[None])
            if not ok[0] or p_cam[2] < 2.0:
                continue
            frame.append(
                Detection(
                    type="Car", bbox=tuple(float(v) for v in box[0]), dims=DIMS,
                    location=tuple(float(v) for v in p_cam[:3]), rotation_y=ry, track_id=track,
                )
            )  # fmt: skip
        labels[k] = frame
    return np.array(poses), labels


def test_a_constant_velocity_car_needs_two_world_keyframes_and_more_in_image(kitti_camera):
    # A car driving ahead of the camera at constant velocity (slower than the camera, so it
    # grows in the image: its 2D box does not move linearly).
    poses, labels = drive(kitti_camera, [lambda k: (2.5, 45.0 - 0.6 * k, 0.0)], n=40)
    (track,) = ground_truth_tracks(labels, {0})
    world = world_keyframes(track, kitti_camera, poses)
    scored = track.scored_frames  # far away (under 25 px) it is not scored
    assert 0 < len(scored) < len(track.frames)
    assert world.cost == 2 and world.reached == world.scored == len(scored)
    assert world.keyframes == (int(scored[0]), int(scored[-1]))
    image = image_keyframes(track)
    assert image.cost > 2 and image.reached == image.scored


def test_a_parked_car_needs_one_world_box_or_the_two_ends(kitti_camera):
    poses, labels = drive(kitti_camera, [lambda k: (-3.0, 30.0, 1.2)], n=20)
    (track,) = ground_truth_tracks(labels)
    assert world_keyframes(track, kitti_camera, poses, start="one").cost == 1
    assert world_keyframes(track, kitti_camera, poses).cost == 2


def test_a_turning_car_needs_keyframes_until_every_frame_fits(kitti_camera):
    # A car on a circle of 10 m in front of a standing camera, turning 90° over the track.
    def circle(k):
        a = 0.05 * k
        return 10.0 * np.sin(a), 30.0 - 10.0 * np.cos(a), a

    poses, labels = drive(kitti_camera, [circle], n=32, step=0.0)
    (track,) = ground_truth_tracks(labels, {0})
    plan = world_keyframes(track, kitti_camera, poses, min_iou=0.85)
    assert plan.cost > 2 and plan.reached == plan.scored
    assert world_keyframes(track, kitti_camera, poses, min_iou=0.5).cost <= plan.cost


def test_only_scored_frames_ask_for_keyframes(kitti_camera):
    _, labels = drive(kitti_camera, [lambda k: (2.5, 45.0 - 0.6 * k, 0.0)], n=40)
    labels = {k: [d.with_(occluded=3) if k % 2 else d for d in v] for k, v in labels.items()}
    (track,) = ground_truth_tracks(labels, {0})
    assert len(track.scored_frames) > 5 and all(track.scored_frames % 2 == 0)
    assert all(k % 2 == 0 for k in image_keyframes(track).keyframes)


def test_greedy_adds_the_worst_frame_and_skips_unreachable_ones():
    # Frame 2 fits badly until it is a keyframe; frame 3 never fits (unreachable).
    def fit(keys):
        iou = np.ones(5)
        iou[3] = 0.0
        if 2 not in keys:
            iou[2] = 0.3
        return iou

    reachable = np.array([True, True, True, False, True])
    assert greedy_keyframes(5, fit, 0.7, reachable=reachable) == [0, 2, 4]
    assert greedy_keyframes(0, fit, 0.7) == []
    assert greedy_keyframes(1, lambda keys: np.ones(1), 0.7) == [0]


def test_image_interpolation_is_linear_in_the_frame_index():
    boxes = np.array([[0.0, 0, 10, 10], [10.0, 0, 30, 20]])
    out = interpolate_image_boxes([0, 10], boxes, np.array([0, 5, 10, 12]))
    np.testing.assert_allclose(out, [[0, 0, 10, 10], [5, 0, 20, 15], [10, 0, 30, 20],
                                     [10, 0, 30, 20]])  # fmt: skip
    with pytest.raises(ValueError, match="key_boxes"):
        interpolate_image_boxes([0, 1], boxes[:1], np.array([0]))


def test_world_interpolation_is_the_services(rng):
    R = [rot_y(0.3) @ rot_y(0.0), rot_y(2.9)]
    a = WorldBox(np.array([1.0, 1.6, 10.0]), R[0], np.array(DIMS))
    b = WorldBox(np.array([4.0, 1.5, 20.0]), R[1], np.array([1.6, 1.7, 4.1]))
    loc, Rs, dims = interpolate_world_boxes(
        [3, 9], np.stack([a.location, b.location]), np.stack(R),
        np.stack([a.dims, b.dims]), np.array([3, 5, 7, 9]),
    )  # fmt: skip
    for i, frame in enumerate([3, 5, 7, 9]):
        want = interpolate(a, b, (frame - 3) / 6)
        np.testing.assert_allclose(loc[i], want.location, atol=1e-9)
        np.testing.assert_allclose(Rs[i], want.R, atol=1e-9)
        np.testing.assert_allclose(dims[i], want.dims, atol=1e-9)


def test_projection_is_project_landmarks_box_by_box(kitti_camera, rng):
    n = 12
    poses = np.stack(
        [make_transform(rot_y(rng.normal(0, 0.2)), rng.normal(0, 3, 3)) for _ in range(n)]
    )
    loc = rng.normal(0, 1, (n, 3)) + poses[:, :3, 3] + np.array([0.0, 1.6, 12.0])
    loc[0] = poses[0, :3, 3] - np.array([0.0, 0.0, 5.0])  # behind the camera (or nearly)
    R = rot_y(rng.uniform(-3, 3, n))
    dims = np.tile(DIMS, (n, 1))
    boxes, visible = project_world_boxes(kitti_camera, poses, loc, R, dims, 1.0, 60.0)
    for i in range(n):
        p = project_landmarks(kitti_camera, poses[i], loc[i : i + 1], R[i : i + 1], dims[:1], 1.0)
        want = bool(p.visible[0]) and p.depth[0] <= 60.0
        assert visible[i] == want
        if want:
            np.testing.assert_allclose(boxes[i], p.boxes[0], atol=1e-9)


def test_cheapest_tracks_first_until_the_recall_is_met():
    plans = [KeyframePlan((0, 9), 10, 0, 10), KeyframePlan((0, 3, 9), 10, 0, 10),
             KeyframePlan((0,), 2, 0, 2), KeyframePlan((), 0, 1, 1)]  # fmt: skip
    # Keyframes per reached frame: 0.2, 0.3, 0.5; the last reaches nothing.
    assert cheapest_tracks(plans, 23, 0.5) == ([0, 1], 20)
    assert cheapest_tracks(plans, 23, 0.95) == ([0, 1, 2], 22)
    assert cheapest_tracks(plans, 23, 0.3) == ([0], 10)
