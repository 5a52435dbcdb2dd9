"""The ground truth against the images: masks, 2D boxes, occlusion, truncation, visibility."""

from __future__ import annotations

import numpy as np

from mapping.geometry.boxes import box_corners, project_boxes
from trainer.synth.raster import View, clip_polygon, draw_mesh
from trainer.synth.render import painter_order
from trainer.synth.world import rect_footprint


def _mask_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=float)


def test_unoccluded_mask_box_matches_projected_box(frames, small_camera):
    checked = 0
    for frame in frames:
        for det in frame.labels:
            if det.type != "Car" or det.truncated > 0 or det.height_px < 20:
                continue
            if frame.visible_fraction[det.track_id] < 0.999:
                continue
            box = _mask_box(frame.instance_ids == det.track_id + 1)
            label = np.array(det.bbox)
            size = label[2:] - label[:2]  # (width, height)
            # Pixel centres are integers: a mask spans [x1, x2] of the box up to one pixel;
            # the roof is narrower than the box's top corners (a few % of the height), and the
            # label box ignores the camera's small pitch and roll.
            tol = 1.0 + np.array([0.02, 0.05, 0.02, 0.025]) * size[[0, 1, 0, 1]]
            assert np.all(np.abs(box - label) <= tol), (det, box)
            checked += 1
    assert checked >= 10


def test_occlusion_levels_agree_with_an_independent_mask(frames, small_camera):
    """Re-render each labeled car alone; its visible share decides its occlusion level."""
    levels = set()
    for frame in frames:
        view = View(small_camera, frame.T_world_cam, _dummy_lighting(), 0.3)
        for det in frame.labels:
            if det.type != "Car":
                continue
            alone = np.zeros(frame.instance_ids.shape, dtype=np.int32)
            position, yaw = frame.cars_world[det.track_id]
            mesh = _mesh_of(frame, det.track_id)
            draw_mesh(view, mesh, _pose(position, yaw), None, alone, 1)
            silhouette = alone > 0
            visible = np.count_nonzero(silhouette & (frame.instance_ids == det.track_id + 1))
            fraction = visible / np.count_nonzero(silhouette)
            expected = 0 if fraction >= 0.9 else (1 if fraction >= 0.5 else 2)
            if abs(fraction - 0.9) > 0.01 and abs(fraction - 0.5) > 0.01:
                assert det.occluded == expected, (det, fraction)
            # Pixels of the id are only ever where the car itself is.
            assert not np.any((frame.instance_ids == det.track_id + 1) & ~silhouette)
            levels.add(det.occluded)
    assert levels == {0, 1, 2}


def test_truncation_agrees_with_the_mask(frames, small_camera):
    width, height = small_camera.width, small_camera.height
    truncated = 0
    for frame in frames:
        for det in frame.labels:
            if det.type != "Car":
                continue
            mask = frame.instance_ids == det.track_id + 1
            corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)
            full, _ = project_boxes(small_camera, corners[None], near=0.3, clip=False)
            x1, y1, x2, y2 = full[0]
            inside = x1 >= 0 and y1 >= 0 and x2 <= width - 1 and y2 <= height - 1
            assert (det.truncated == 0) == inside
            if det.truncated > 0.05 and frame.visible_fraction[det.track_id] > 0.99:
                box = _mask_box(mask)  # a truncated, unoccluded car touches the border
                touches = box[0] <= 1 or box[1] <= 1 or box[2] >= width - 2 or box[3] >= height - 2
                assert touches, det
                truncated += 1
    assert truncated >= 2


def test_labels_are_consistent_kitti_records(frames, small_camera):
    for frame in frames:
        for det in frame.labels:
            assert det.is_finite()
            if det.type == "DontCare":
                assert det.track_id == -1 and det.location == (-1000.0, -1000.0, -1000.0)
                continue
            x, _, z = det.location
            np.testing.assert_allclose(
                np.angle(np.exp(1j * (det.alpha - (det.rotation_y - np.arctan2(x, z))))),
                0.0,
                atol=1e-9,
            )
            corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)
            box, valid = project_boxes(small_camera, corners[None], near=0.3)
            assert valid[0]
            np.testing.assert_allclose(box[0], det.bbox, atol=1e-9)
            assert 0 <= det.truncated <= 0.9 and det.occluded in (0, 1, 2)
            # The bottom centre lies on the ground plane (y = 0 in the world's ground frame).
            T = frame.T_world_cam
            assert abs((T[:3, :3] @ np.array(det.location) + T[:3, 3])[1]) < 1e-9
    # Every orientation occurs (the detector must learn the full circle).
    alphas = np.array([d.alpha for f in frames for d in f.labels if d.type == "Car"])
    hist, _ = np.histogram(alphas, bins=4, range=(-np.pi, np.pi))
    assert np.all(hist > 0)


def test_painter_order_beats_centroid_distance():
    """A long wall across the view is in front of a car behind it, though its centre is far."""
    wall = rect_footprint(np.array([15.0, 0.0, 10.0]), 0.0, np.array([20.0, 0.25]))
    car = rect_footprint(np.array([0.0, 0.0, 15.0]), 0.3, np.array([2.0, 0.8]))
    eye = np.array([0.0, 0.0])
    boxes = np.array([[0.0, 0.0, 10.0, 10.0], [2.0, 2.0, 8.0, 8.0]])  # overlapping on screen
    assert np.linalg.norm(wall.mean(0) - eye) > np.linalg.norm(car.mean(0) - eye)
    assert painter_order([wall, car], boxes, eye) == [1, 0]  # car first, wall over it
    # Seen from the other side of the wall, the wall is behind the car.
    assert painter_order([wall, car], boxes, np.array([0.0, 30.0])) == [0, 1]


def test_clip_polygon_against_a_plane():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    clipped = clip_polygon(square, square[:, 0] - 0.5)  # keep x ≥ 0.5
    assert clipped[:, 0].min() == 0.5 and len(clipped) == 4
    x, y = clipped[:, 0], clipped[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
    assert abs(area - 3.0) < 1e-12
    assert len(clip_polygon(square, square[:, 0] - 5.0)) == 0


def test_camera_height_and_pitch_vary(frames):
    heights = np.array([-f.T_world_cam[1, 3] for f in frames])
    pitches = np.array([np.arcsin(f.T_world_cam[1, 2]) for f in frames])
    assert 1.45 < heights.min() and heights.max() < 1.8 and heights.std() > 0.02
    assert np.ptp(np.degrees(pitches)) > 0.8


# -- helpers -------------------------------------------------------------------------------


def _dummy_lighting():
    from trainer.synth.world import Lighting

    grey = np.full(3, 128.0)
    return Lighting(np.array([0.0, -1.0, 0.0]), 0.5, 0.5, 1.0, np.ones(3), grey, grey, 1e9, 0, 0)


def _pose(position, yaw):
    from mapping.geometry.transforms import make_transform, rot_y

    return make_transform(rot_y(yaw), position)


def _mesh_of(frame, track_id):
    return frame.car_meshes[track_id]


def test_every_visible_car_is_labelled_or_ignored(frames, small_camera):
    """A car seen in the image is a Car label, or lies inside a DontCare region."""
    min_px = 30.0 * small_camera.width * small_camera.height / (1242 * 375)
    for frame in frames:
        cars = {d.track_id for d in frame.labels if d.type == "Car"}
        ignored = np.array([d.bbox for d in frame.labels if d.type == "DontCare"]).reshape(-1, 4)
        ids, counts = np.unique(frame.instance_ids, return_counts=True)
        for inst, count in zip(ids, counts, strict=True):
            if inst == 0 or count < min_px or inst - 1 in cars:
                continue
            box = _mask_box(frame.instance_ids == inst)
            inside = (
                (ignored[:, 0] <= box[0] + 1.5)
                & (ignored[:, 1] <= box[1] + 1.5)
                & (ignored[:, 2] >= box[2] - 1.5)
                & (ignored[:, 3] >= box[3] - 1.5)
            )
            assert inside.any(), (inst, count, box)
