"""mapping.geometry.triangulation: a parked car's position from its 2D box centres and the poses."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.geometry.boxes import box_corners, box_from_world, project_boxes
from mapping.geometry.transforms import make_transform, rot_y, transform_points
from mapping.geometry.triangulation import depth_ratio, triangulate_box_centres

DIMS = np.array([1.5, 1.6, 3.9])
CAR = np.array([-4.0, 1.6, 25.0])  # bottom centre, world frame
R_CAR = rot_y(0.3)


def drive(frames: int = 15, step: float = 1.0) -> list[np.ndarray]:
    """T_world_cam of a camera driving along world +z."""
    return [make_transform(np.eye(3), np.array([0.0, 0.0, step * k])) for k in range(frames)]


def observe(camera, poses, shrink=1.0, noise_px=0.0, rng=None):
    """(T_world_cam (N, 4, 4), boxes (N, 4)): the car's projected boxes, shrunk about their
    centre by ``shrink`` (a detector that sees the car smaller) and jittered by ``noise_px``."""
    boxes = []
    for T in poses:
        loc, ry = box_from_world(T, CAR[None], R_CAR[None])
        box, _ = project_boxes(camera, box_corners(DIMS, loc[0], ry[0])[None], clip=False)
        centre, half = (box[0, :2] + box[0, 2:]) / 2, (box[0, 2:] - box[0, :2]) / 2 * shrink
        if noise_px:
            centre = centre + rng.normal(0.0, noise_px, 2)
        boxes.append(np.r_[centre - half, centre + half])
    return np.stack(poses), np.array(boxes)


@pytest.mark.parametrize("shrink", [1.0, 0.9])
def test_exact_box_centres_give_the_car_whatever_the_box_size(kitti_camera, shrink):
    T_world_cam, boxes = observe(kitti_camera, drive(), shrink)
    start = CAR + np.array([1.0, 0.3, 4.0])
    fit = triangulate_box_centres(kitti_camera, T_world_cam, boxes, R_CAR, DIMS, start)
    np.testing.assert_allclose(fit.location_world, CAR, atol=1e-5)
    assert np.all(np.linalg.eigvalsh(fit.covariance) > 0)


def test_depth_ratio_measures_a_detector_that_puts_the_car_too_far(kitti_camera):
    poses = drive()
    T_world_cam, boxes = observe(kitti_camera, poses, shrink=1 / 1.08)
    fit = triangulate_box_centres(kitti_camera, T_world_cam, boxes, R_CAR, DIMS, CAR)
    cams = np.array([transform_points(T, kitti_camera.center) for T in poses])
    detected = cams + 1.08 * (CAR - cams)
    log_k, sigma = depth_ratio(cams, detected, fit)
    assert log_k == pytest.approx(np.log(1.08), abs=1e-6)
    assert 0 < sigma < 0.01


def test_the_reported_sigma_matches_the_scatter_of_noisy_fits(kitti_camera, rng):
    poses = drive()
    cams = np.array([transform_points(T, kitti_camera.center) for T in poses])
    errors, sigmas = [], []
    for _ in range(60):
        T_world_cam, boxes = observe(kitti_camera, poses, noise_px=1.0, rng=rng)
        fit = triangulate_box_centres(kitti_camera, T_world_cam, boxes, R_CAR, DIMS, CAR)
        log_k, sigma = depth_ratio(cams, CAR + 0 * cams, fit)  # detected = the true car
        errors.append(log_k)
        sigmas.append(sigma)
    spread = float(np.std(errors))
    assert 0.7 < spread / float(np.median(sigmas)) < 1.5
    assert abs(float(np.mean(errors))) < 3 * spread / np.sqrt(len(errors))  # unbiased


def test_a_camera_that_does_not_move_cannot_triangulate(kitti_camera):
    poses = [np.eye(4)] * 10
    T_world_cam, boxes = observe(kitti_camera, poses)
    fit = triangulate_box_centres(kitti_camera, T_world_cam, boxes, R_CAR, DIMS, CAR + 2.0)
    cams = np.zeros((10, 3)) + kitti_camera.center
    assert fit is None or depth_ratio(cams, cams + (CAR - cams), fit)[1] > 0.05


def test_too_few_views_and_bad_shapes(kitti_camera):
    T_world_cam, boxes = observe(kitti_camera, drive(1))
    assert triangulate_box_centres(kitti_camera, T_world_cam, boxes, R_CAR, DIMS, CAR) is None
    with pytest.raises(ValueError, match="T_world_cam, boxes"):
        triangulate_box_centres(kitti_camera, T_world_cam, boxes[:, :3], R_CAR, DIMS, CAR)
    with pytest.raises(ValueError, match="T_world_cam, boxes"):
        triangulate_box_centres(kitti_camera, T_world_cam[0], boxes, R_CAR, DIMS, CAR)
