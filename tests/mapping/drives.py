"""Synthetic drives with known ground truth, for the map's tests: a camera driving along world
+z, noise-free detections of cars given in the world frame, and a map run over them."""

from __future__ import annotations

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, box_from_world, project_boxes
from mapping.geometry.transforms import alpha_from_rotation_y, make_transform, rot_y, wrap_angle
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig

DIMS = np.array([1.5, 1.6, 3.9])


def ego_pose(k: int, speed: float = 1.0) -> np.ndarray:
    """The camera drives along world +z at ``speed`` m/frame."""
    return make_transform(np.eye(3), np.array([0.0, 0.0, speed * k]))


def observe(camera, T_world_cam, cars, score=0.9, yaw_offset=None):
    """Noise-free detections of cars given as (track, location_world (3,), yaw_world)."""
    dets = []
    for track, loc_w, yaw in cars:
        loc, ry = box_from_world(T_world_cam, np.array([loc_w]), rot_y(np.array([yaw])))
        if loc[0, 2] < 2.0:
            continue
        ry = float(ry[0]) + (yaw_offset(track) if yaw_offset else 0.0)
        box, valid = project_boxes(camera, box_corners(DIMS, loc[0], ry)[None])
        if not valid[0]:
            continue
        dets.append(Detection(
            alpha=float(alpha_from_rotation_y(ry, loc[0, 0], loc[0, 2])),
            bbox=tuple(box[0]), dims=tuple(DIMS), location=tuple(loc[0]),
            rotation_y=float(wrap_angle(ry)), score=score, track_id=track,
        ))  # fmt: skip
    return dets


STATIC_CARS = [(1, np.array([-4.0, 1.6, 25.0]), 0.3), (2, np.array([4.0, 1.6, 40.0]), 2.8),
               (3, np.array([-4.5, 1.6, 55.0]), -1.2)]  # fmt: skip


def reconfigured(m: LandmarkMap, **groups: dict) -> LandmarkMap:
    """The same map, rebuilt from its state, under settings changed by group."""
    return LandmarkMap.from_state({**m.to_state(), "config": m.config.updated(groups).as_dict()})


def run(camera, frames, config=None, cars=STATIC_CARS, **kw):
    m = LandmarkMap(camera, config or MapConfig())
    updates = {k: m.add_frame(k, ego_pose(k), observe(camera, ego_pose(k), cars, **kw))
               for k in frames}  # fmt: skip
    return m, updates
