"""Box drawing: pixels land inside the projected box; boxes behind the camera draw nothing."""

from __future__ import annotations

import numpy as np

from mapping.contracts.detections import Detection
from mapping.evaluation.drawing import draw_box_2d, draw_box_3d
from mapping.geometry.boxes import box_corners, project_boxes


def test_draw_box_3d_stays_inside_its_projection(kitti_camera):
    car = Detection(dims=(1.5, 1.6, 3.9), location=(2.0, 1.65, 15.0), rotation_y=0.4)
    canvas = np.zeros((kitti_camera.height, kitti_camera.width, 3), np.uint8)
    draw_box_3d(canvas, kitti_camera, car, (0, 255, 0))
    ys, xs = np.nonzero(canvas[..., 1])
    boxes, _ = project_boxes(
        kitti_camera, box_corners(np.array([car.dims]), np.array([car.location]), [0.4])
    )
    x1, y1, x2, y2 = boxes[0]
    assert len(xs) > 200
    assert xs.min() >= x1 - 2 and xs.max() <= x2 + 2
    assert ys.min() >= y1 - 2 and ys.max() <= y2 + 2
    behind = car.with_(location=(0.0, 1.65, -10.0))
    blank = np.zeros_like(canvas)
    draw_box_3d(blank, kitti_camera, behind, (0, 255, 0))
    assert not blank.any()


def test_draw_box_2d():
    canvas = np.zeros((50, 80, 3), np.uint8)
    draw_box_2d(canvas, Detection(bbox=(10.0, 10.0, 40.0, 30.0)), (255, 0, 0))
    assert canvas[10, 20, 0] > 0 and canvas[20, 20, 0] == 0
