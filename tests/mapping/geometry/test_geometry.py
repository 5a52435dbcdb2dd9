"""Geometry against independent references: OpenCV, SciPy, hand computation, real KITTI labels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.contracts.kitti import read_tracking_labels
from mapping.geometry.boxes import (
    Box3D,
    box_corners,
    box_from_world,
    box_to_world,
    iou_2d,
    project_boxes,
    world_boxes_in_camera,
)
from mapping.geometry.camera import Camera, project_points
from mapping.geometry.transforms import (
    alpha_from_rotation_y,
    invert_transform,
    is_rigid,
    make_transform,
    rot_y,
    rotation_y_from_alpha,
    transform_points,
    wrap_angle,
    yaw_from_rotation,
    yaw_from_rotation_folded,
)

KITTI_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.00274]]
)


def random_transform(rng: np.random.Generator) -> np.ndarray:
    return make_transform(
        Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3) * 5
    )


def test_invert_transform_matches_numpy(rng):
    T = random_transform(rng)
    np.testing.assert_allclose(invert_transform(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)


def test_transform_composition_right_to_left(rng):
    T_world_cam, T_cam_obj = random_transform(rng), random_transform(rng)
    p_obj = rng.normal(size=(5, 3))
    direct = transform_points(T_world_cam @ T_cam_obj, p_obj)
    chained = transform_points(T_world_cam, transform_points(T_cam_obj, p_obj))
    np.testing.assert_allclose(direct, chained, atol=1e-12)


def test_is_rigid(rng):
    T = random_transform(rng)
    assert is_rigid(T)
    scaled = T.copy()
    scaled[:3, :3] *= 1.1
    reflected = T.copy()
    reflected[:3, 0] *= -1
    nan = T.copy()
    nan[0, 3] = np.nan
    assert not is_rigid(scaled) and not is_rigid(reflected) and not is_rigid(nan)
    assert not is_rigid(np.eye(3))


def test_rot_y_matches_scipy():
    for angle in np.linspace(-np.pi, np.pi, 13):
        np.testing.assert_allclose(
            rot_y(angle), Rotation.from_euler("y", angle).as_matrix(), atol=1e-12
        )


@pytest.mark.parametrize("angle", [-3.1, -2.5, -np.pi / 2 - 0.1, -0.3, 0.0, 0.7, 1.8, 2.9, 3.1])
def test_yaw_keeps_the_full_circle(angle):
    assert yaw_from_rotation(rot_y(angle)) == pytest.approx(angle, abs=1e-12)


def test_paper_yaw_formula_folds_beyond_90_degrees():
    # atan2(-R31, sqrt(R11² + R21²)) maps 150° to 30°: a car facing away becomes one facing us.
    folded = yaw_from_rotation_folded(rot_y(np.radians(150.0)))
    assert np.degrees(folded) == pytest.approx(30.0, abs=1e-9)
    assert yaw_from_rotation(rot_y(np.radians(150.0))) == pytest.approx(np.radians(150.0))


def test_yaw_vectorised_and_robust_to_small_tilt(rng):
    angles = rng.uniform(-np.pi, np.pi, size=50)
    tilt = Rotation.from_euler("x", 0.02).as_matrix()  # a 1° camera pitch
    np.testing.assert_allclose(yaw_from_rotation(rot_y(angles)), angles, atol=1e-12)
    assert np.max(np.abs(wrap_angle(yaw_from_rotation(tilt @ rot_y(angles)) - angles))) < 1e-3


def test_wrap_angle():
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    np.testing.assert_allclose(
        wrap_angle(np.array([3 * np.pi, -3 * np.pi + 0.1])), [-np.pi, -np.pi + 0.1]
    )


def test_alpha_round_trip(rng):
    ry = rng.uniform(-np.pi, np.pi, 100)
    x, z = rng.uniform(-20, 20, 100), rng.uniform(2, 60, 100)
    alpha = alpha_from_rotation_y(ry, x, z)
    np.testing.assert_allclose(wrap_angle(rotation_y_from_alpha(alpha, x, z) - ry), 0, atol=1e-12)
    # A car straight ahead has alpha == rotation_y; one to the right at 45° differs by π/4.
    assert alpha_from_rotation_y(0.3, 0.0, 10.0) == pytest.approx(0.3)
    assert alpha_from_rotation_y(0.0, 10.0, 10.0) == pytest.approx(-np.pi / 4)


def test_project_points_matches_opencv(rng):
    K = KITTI_P2[:, :3]
    points = rng.uniform([-10, -2, 5], [10, 2, 50], size=(40, 3))
    uv, depth = project_points(np.hstack([K, np.zeros((3, 1))]), points)
    ref, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, None)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(depth, points[:, 2])


def test_camera_stereo_offset_and_center():
    cam = Camera(KITTI_P2, 1242, 375)
    # P = K [I | t]: camera 2's centre in the reference frame is -t = -K⁻¹ P[:, 3].
    t = np.linalg.solve(KITTI_P2[:, :3], KITTI_P2[:, 3])
    np.testing.assert_allclose(cam.center, -t)
    assert cam.center[0] == pytest.approx(-0.0597, abs=1e-3)  # ~6 cm to the left of camera 0
    # The projection of the centre's ray point is the principal point.
    uv, _ = project_points(cam.P, cam.center + np.array([0.0, 0.0, 10.0]))
    np.testing.assert_allclose(uv, [609.5593, 172.854], atol=1e-6)


def test_camera_validation_and_scaling():
    with pytest.raises(ValueError, match="expected shape \\(3, 4\\)"):
        Camera(np.eye(3), 10, 10)
    with pytest.raises(ValueError, match="12 numbers"):
        Camera.from_P(np.zeros(11), 10, 10)
    half = Camera(KITTI_P2, 1242, 375).scaled(0.5)
    assert (half.width, half.height) == (621, 188)
    assert half.fx == pytest.approx(721.5377 / 2)
    cam = Camera.from_dict(Camera(KITTI_P2, 1242, 375).as_dict())
    np.testing.assert_allclose(cam.P, KITTI_P2)


def test_box_corners_hand_computed():
    corners = box_corners(np.array([1.5, 2.0, 4.0]), np.array([1.0, 1.6, 10.0]), 0.0)
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.min(axis=0), [-1.0, 0.1, 9.0])
    np.testing.assert_allclose(corners.max(axis=0), [3.0, 1.6, 11.0])
    # Rotating by 90° about y turns the length onto -z: x extent = w, z extent = l.
    turned = box_corners(np.array([1.5, 2.0, 4.0]), np.array([0.0, 0.0, 10.0]), np.pi / 2)
    np.testing.assert_allclose(np.ptp(turned, axis=0), [2.0, 1.5, 4.0], atol=1e-12)
    # Corners 0, 1, 4, 5 are at the front (+x of the object).
    np.testing.assert_allclose(corners[[0, 1, 4, 5], 0], 3.0)


def test_box_corners_shapes_and_errors():
    assert box_corners(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)).shape == (0, 8, 3)
    with pytest.raises(ValueError, match="same N"):
        box_corners(np.ones((2, 3)), np.ones((3, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="expected shape"):
        box_corners(np.ones((2, 2)), np.ones((2, 3)), np.zeros(2))


def test_project_boxes_matches_opencv_when_in_front(rng, kitti_camera):
    dims = np.array([[1.5, 1.6, 3.9]] * 20)
    loc = np.column_stack([rng.uniform(-3, 3, 20), np.full(20, 1.65), rng.uniform(10, 30, 20)])
    ry = rng.uniform(-np.pi, np.pi, 20)
    corners = box_corners(dims, loc, ry)
    boxes, valid = project_boxes(kitti_camera, corners, clip=False)
    assert valid.all()
    K, t = kitti_camera.K, np.linalg.solve(kitti_camera.P[:, :3], kitti_camera.P[:, 3])
    ref, _ = cv2.projectPoints(corners.reshape(-1, 3), np.zeros(3), t, K, None)
    ref = ref.reshape(20, 8, 2)
    np.testing.assert_allclose(boxes[:, :2], ref.min(axis=1), atol=1e-6)
    np.testing.assert_allclose(boxes[:, 2:], ref.max(axis=1), atol=1e-6)


def test_project_boxes_clips_against_near_plane(kitti_camera):
    # A car alongside the camera, half behind it: the naive projection of the corners behind
    # the camera flips to the wrong side; the clipped box must extend to the image's left edge.
    corners = box_corners(
        np.array([[1.5, 1.6, 4.0]]), np.array([[-1.5, 1.65, 0.5]]), np.array([np.pi / 2])
    )
    boxes, valid = project_boxes(kitti_camera, corners, near=0.1)
    assert valid[0]
    x1, y1, x2, y2 = boxes[0]
    assert x1 == pytest.approx(0.0)  # reaches past the left border
    assert x2 < kitti_camera.width / 2 and y2 > y1  # all of it on the left half
    # Wholly behind: invalid, NaN.
    behind = box_corners(np.array([[1.5, 1.6, 4.0]]), np.array([[0.0, 1.65, -10.0]]), np.zeros(1))
    boxes, valid = project_boxes(kitti_camera, behind)
    assert not valid[0] and np.isnan(boxes[0]).all()


def test_project_boxes_empty(kitti_camera):
    boxes, valid = project_boxes(kitti_camera, np.zeros((0, 8, 3)))
    assert boxes.shape == (0, 4) and valid.shape == (0,)


def test_iou_2d_hand_computed():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [np.nan] * 4])
    np.testing.assert_allclose(iou_2d(a, b), [[50 / 150, 0.0, 0.0]])
    assert iou_2d(np.zeros((0, 4)), b).shape == (0, 3)


def test_box_world_round_trip(rng):
    T_world_cam = random_transform(rng)
    loc = rng.normal(size=(10, 3)) * 10
    ry = rng.uniform(-np.pi, np.pi, 10)
    loc_w, R_w = box_to_world(T_world_cam, loc, ry)
    loc_back, ry_back = box_from_world(T_world_cam, loc_w, R_w)
    np.testing.assert_allclose(loc_back, loc, atol=1e-9)
    np.testing.assert_allclose(wrap_angle(ry_back - ry), 0, atol=1e-9)
    box = Box3D((1.5, 1.6, 3.9), tuple(loc[0]), float(ry[0]))
    again = Box3D.from_world(box.dims, *box.as_world(T_world_cam), T_world_cam)
    np.testing.assert_allclose(again.location, box.location, atol=1e-9)


def test_real_labels_alpha_and_2d_boxes(kitti_tracking_dir, kitti_camera):
    """Every real label's stored alpha is reproduced from its 3D box; 2D boxes agree."""
    frames = read_tracking_labels(kitti_tracking_dir / "label_02" / "0000.txt")
    cars = [d for dets in frames.values() for d in dets if d.type in ("Car", "Van")]
    loc = np.array([d.location for d in cars])
    ry = np.array([d.rotation_y for d in cars])
    # Measured on sequence 0000: median 0.005 rad, 99th percentile 0.055, max 0.09 (the
    # annotation tool's own rounding/ray choice); no camera offset explains it better.
    alpha = alpha_from_rotation_y(ry, loc[:, 0], loc[:, 2])
    err = np.abs(wrap_angle(alpha - np.array([d.alpha for d in cars])))
    assert np.median(err) < 0.01 and np.percentile(err, 99) < 0.07 and err.max() < 0.1
    boxes, valid = project_boxes(
        kitti_camera, box_corners(np.array([d.dims for d in cars]), loc, ry)
    )
    iou = np.diag(iou_2d(boxes, np.array([d.bbox for d in cars])))
    untruncated = np.array([d.truncated == 0 and d.occluded == 0 for d in cars])
    # The annotated 2D boxes were drawn on images, the 3D ones fitted to lidar: they agree to
    # IoU ≈ 0.9 on unoccluded, untruncated cars (measured on sequence 0000: median 0.94).
    assert valid.all()
    assert np.median(iou[untruncated]) > 0.88
    assert np.mean(iou > 0.7) > 0.95


def test_world_boxes_in_camera_is_the_checked_functions(kitti_camera, rng):
    """The unchecked projection gives what box_from_world, box_corners and project_boxes
    (unclipped) give, for boxes in front, straddling the near plane, behind, and none."""
    T = make_transform(rot_y(0.2), np.array([1.0, 0.0, 3.0]))
    n = 30
    loc_cam = np.c_[rng.uniform(-15, 15, n), np.full(n, 1.6), rng.uniform(-6, 40, n)]
    ry = rng.uniform(-np.pi, np.pi, n)
    loc_w = loc_cam @ T[:3, :3].T + T[:3, 3]
    R_w = T[:3, :3] @ rot_y(ry)
    dims = np.tile([1.5, 1.6, 3.9], (n, 1)) * rng.uniform(0.8, 1.2, (n, 1))
    loc, yaw, boxes, front = world_boxes_in_camera(kitti_camera, T, loc_w, R_w, dims)
    ref_loc, ref_yaw = box_from_world(T, loc_w, R_w)
    ref_boxes, ref_front = project_boxes(
        kitti_camera, box_corners(dims, ref_loc, ref_yaw), clip=False
    )
    np.testing.assert_array_equal(loc, ref_loc)
    np.testing.assert_array_equal(yaw, ref_yaw)
    np.testing.assert_array_equal(boxes, ref_boxes)
    np.testing.assert_array_equal(front, ref_front)
    assert not front.all() and front.any()  # some wholly behind the near plane
    empty = world_boxes_in_camera(
        kitti_camera, T, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    )
    assert [a.shape for a in empty] == [(0, 3), (0,), (0, 4), (0,)]
