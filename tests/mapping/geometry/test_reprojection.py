"""Reprojection: visibility, truncation, occlusion, confidence, duplicate suppression."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.geometry import reprojection as reproj
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.transforms import make_transform, rot_y


def test_project_landmarks_matches_geometry_and_visibility(kitti_camera):
    T_world_cam = make_transform(rot_y(0.3), np.array([5.0, 0.0, -2.0]))
    loc_cam = np.array([[2.0, 1.6, 20.0], [0.0, 1.6, -10.0], [200.0, 1.6, 10.0]])
    ry = np.array([0.4, 0.0, 1.0])
    loc_w = loc_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    R_w = T_world_cam[:3, :3] @ rot_y(ry)
    dims = np.tile([1.5, 1.6, 3.9], (3, 1))
    p = reproj.project_landmarks(kitti_camera, T_world_cam, loc_w, R_w, dims)
    np.testing.assert_allclose(p.location_cam, loc_cam, atol=1e-9)
    np.testing.assert_allclose(p.rotation_y, ry, atol=1e-9)
    expected, _ = project_boxes(kitti_camera, box_corners(dims, loc_cam, ry))
    np.testing.assert_allclose(p.boxes[0], expected[0], atol=1e-9)
    assert p.visible.tolist() == [True, False, False]  # behind the camera; outside the image


def test_project_landmarks_empty(kitti_camera):
    p = reproj.project_landmarks(kitti_camera, np.eye(4), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                                 np.zeros((0, 3)))  # fmt: skip
    assert p.boxes.shape == (0, 4) and p.visible.shape == (0,)


def test_truncation_by_hand():
    clipped = np.array([[0.0, 0.0, 50.0, 100.0], [10.0, 10.0, 20.0, 20.0]])
    full = np.array([[-50.0, 0.0, 50.0, 100.0], [10.0, 10.0, 20.0, 20.0]])
    np.testing.assert_allclose(reproj.truncation(clipped, full), [0.5, 0.0])


def test_truncation_of_a_real_projection(kitti_camera):
    corners = box_corners(np.array([1.5, 1.6, 3.9]), np.array([-8.0, 1.6, 8.0]), 0.0)[None]
    clipped, _ = project_boxes(kitti_camera, corners, clip=True)
    full, _ = project_boxes(kitti_camera, corners, clip=False)
    t = reproj.truncation(clipped, full)[0]
    assert full[0, 0] < 0 and 0.0 < t < 1.0
    inside = (clipped[0, 2] - clipped[0, 0]) * (clipped[0, 3] - clipped[0, 1])
    area = (full[0, 2] - full[0, 0]) * (full[0, 3] - full[0, 1])
    assert t == pytest.approx(1 - inside / area)


def test_occlusion_coverage_and_levels():
    boxes = np.array([
        [0.0, 0.0, 100.0, 100.0],   # near, covers half of the next
        [50.0, 0.0, 150.0, 100.0],  # far
        [0.0, 0.0, 100.0, 100.0],   # farthest, hidden completely by the first
        [300.0, 0.0, 400.0, 50.0],  # alone
    ])  # fmt: skip
    depth = np.array([10.0, 20.0, 30.0, 15.0])
    cov = reproj.occlusion_coverage(boxes, depth, samples=20)
    np.testing.assert_allclose(cov, [0.0, 0.5, 1.0, 0.0], atol=0.05)
    assert reproj.occlusion_level(np.array([0.0, 0.2, 0.6, 1.0])).tolist() == [0, 1, 2, 2]
    assert reproj.occlusion_coverage(boxes[:1], depth[:1]).tolist() == [0.0]


def _coverage_one_by_one(boxes, depths, samples=12):
    """The coverage's definition, box by box: the share of a box's sample grid inside any
    nearer box."""
    g = (np.arange(samples) + 0.5) / samples
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    out = np.zeros(len(boxes))
    for i, b in enumerate(boxes):
        nearer = boxes[depths < depths[i]]
        x, y = b[0] + gx * (b[2] - b[0]), b[1] + gy * (b[3] - b[1])
        inside = [((x >= n[0]) & (x <= n[2]) & (y >= n[1]) & (y <= n[3])) for n in nearer]
        out[i] = np.mean(np.any(inside, axis=0)) if len(nearer) else 0.0
    return out


@pytest.mark.parametrize("m", [2, 9, 80])  # 80 boxes take several blocks of comparisons
def test_occlusion_coverage_is_its_definition(rng, m, monkeypatch):
    monkeypatch.setattr(reproj, "_COVERAGE_CELLS", 20_000)
    xy = rng.uniform(0, 800, (m, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 300, (m, 2))]
    depths = rng.choice(rng.uniform(2, 60, 4), m)  # ties: equal depths do not cover each other
    np.testing.assert_array_equal(
        reproj.occlusion_coverage(boxes, depths), _coverage_one_by_one(boxes, depths)
    )


def test_exact_coverage_sees_the_sliver_the_samples_miss(rng):
    boxes = np.array([
        [8.0, 0.0, 400.0, 100.0],   # near: all but a strip 8 px wide of the next
        [0.0, 5.0, 271.0, 90.0],    # far
        [0.0, 0.0, 4.0, 100.0],     # nearer still, half of the strip
    ])  # fmt: skip
    depth = np.array([5.0, 9.0, 3.0])
    assert reproj.occlusion_coverage(boxes[:2], depth[:2])[1] == 1.0  # the grid misses it
    np.testing.assert_allclose(reproj.exact_coverage(boxes[:2], depth[:2], [1]), [263 / 271])
    np.testing.assert_allclose(reproj.exact_coverage(boxes, depth, [1, 0, 2]), [267 / 271, 0, 0])
    # Against a fine sample grid, on random boxes.
    xy = rng.uniform(0, 800, (12, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 300, (12, 2))]
    depths = rng.uniform(2, 60, 12)
    fine = reproj.occlusion_coverage(boxes, depths, samples=400)
    np.testing.assert_allclose(reproj.exact_coverage(boxes, depths, range(12)), fine, atol=0.01)


def test_label_confidence_is_monotone_and_bounded():
    c = reproj.label_confidence
    assert c(0.9, 10, 1.0, 0, 15) > c(0.9, 2, 1.0, 0, 15)  # more observations
    assert c(0.9, 10, 1.0, 0, 15) > c(0.5, 10, 1.0, 0, 15)  # better scores
    assert c(0.9, 10, 1.0, 0, 15) > c(0.9, 10, 0.5, 0, 15)  # better agreement
    assert c(0.9, 10, 1.0, 0, 15) > c(0.9, 10, 1.0, 10, 15)  # nearer an observation
    values = c(np.array([0.0, 1.0, 2.0]), np.array([0, 100, 1000]), np.ones(3), np.zeros(3), 15)
    assert np.all((values >= 0) & (values <= 1))


def test_suppress_duplicates():
    boxes = np.array([[0, 0, 10, 10], [0.5, 0, 10.5, 10], [20, 20, 30, 30]], dtype=float)
    keep = reproj.suppress_duplicates(boxes, np.array([0.5, 0.9, 0.1]))
    assert keep.tolist() == [False, True, True]
    assert reproj.suppress_duplicates(np.zeros((0, 4)), np.zeros(0)).shape == (0,)


def test_paired_iou_is_the_diagonal_of_iou_2d(rng):
    from mapping.geometry.boxes import iou_2d, paired_iou

    xy = rng.uniform(0, 100, (20, 2))
    a = np.concatenate([xy, xy + rng.uniform(1, 40, (20, 2))], axis=1)
    b = a + rng.normal(0, 10, a.shape)
    b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
    b[3] = [500, 500, 510, 510]  # disjoint
    np.testing.assert_allclose(paired_iou(a, b), np.diag(iou_2d(a, b)), atol=1e-12)
    assert paired_iou(a, b)[3] == 0.0
