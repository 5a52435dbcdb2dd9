"""KITTI labels from a rendering: 2D boxes, truncation and occlusion measured on instance ids.

* ``bbox``: the label's 3D box projected (near-plane clipped) and clipped to the image, as in
  KITTI — :func:`mapping.geometry.boxes.project_boxes` of the label itself, so a consumer that
  projects the label gets the same box.
* ``truncated``: the share of the projected 3D box's area outside the image,
  ``1 − area(clipped box) / area(unclipped box)``.
* ``occluded``: from the visible fraction ``v`` of the car's silhouette inside the image —
  the pixels that carry its id in the final instance-id image over the pixels it covered right
  after it was drawn (the painter's order draws everything behind it first). Levels:
  ``v ≥ 0.9`` → 0, ``0.5 ≤ v < 0.9`` → 1, ``v < 0.5`` → 2 (thresholds in :class:`LabelConfig`);
  3 (unknown) is never written.
* ``location``/``rotation_y``: the car's bottom centre and heading in the camera frame
  (:func:`mapping.geometry.boxes.box_from_world`), ``alpha`` from them.

Cars too small (2D box lower than ``dontcare_height_px``), too far (``dontcare_depth_m``) or
almost hidden (visible fraction below ``dontcare_visible``) or truncated beyond
``max_truncation`` become ``DontCare`` regions, which KITTI's evaluation ignores; cars with
fewer than ``min_visible_px`` visible pixels get no line at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_corners, box_from_world, float3, project_boxes
from mapping.geometry.transforms import alpha_from_rotation_y, rot_y

__all__ = ["CarView", "LabelConfig", "kitti_labels"]


@dataclass(frozen=True)
class LabelConfig:
    """How labels are derived from the rendering.

    Attributes:
        min_visible_px: a car with fewer visible pixels (at 1242×375; scaled with the image
            area) gets no label at all.
        dontcare_height_px: a car whose 2D box is lower than this (at 375 px image height,
            scaled) is labelled ``DontCare``.
        dontcare_depth_m: a car farther than this is labelled ``DontCare``.
        dontcare_visible: a car with a smaller visible fraction is labelled ``DontCare``.
        max_truncation: cars more truncated than this are labelled ``DontCare``.
        occlusion_visible: visible-fraction thresholds (v0, v1) of occlusion levels 0 / 1 / 2.
    """

    min_visible_px: float = 30.0
    dontcare_height_px: float = 12.0
    dontcare_depth_m: float = 70.0
    dontcare_visible: float = 0.15
    max_truncation: float = 0.9
    occlusion_visible: tuple[float, float] = (0.9, 0.5)


@dataclass(frozen=True)
class CarView:
    """A car as drawn in one view.

    Attributes:
        track_id: the car's id (its instance id is ``track_id + 1``).
        dims: (h, w, l) metres.
        position: (3,) bottom centre in the ground frame.
        yaw: rotation_y in the ground frame.
        crop: (x0, y0, x1, y1) integer image region that holds all of its pixels.
        silhouette_px: pixels it covered right after it was drawn.
    """

    track_id: int
    dims: tuple[float, float, float]
    position: np.ndarray
    yaw: float
    crop: tuple[int, int, int, int]
    silhouette_px: int


def _dontcare(bbox: tuple[float, float, float, float]) -> Detection:
    return Detection(
        type="DontCare",
        truncated=-1.0,
        occluded=-1,
        alpha=-10.0,
        bbox=bbox,
        dims=(-1.0, -1.0, -1.0),
        location=(-1000.0, -1000.0, -1000.0),
        rotation_y=-10.0,
        track_id=-1,
    )


def kitti_labels(
    view, cars: list[CarView], ids: np.ndarray, cfg: LabelConfig
) -> tuple[list[Detection], dict[int, float]]:
    """Labels of the cars of one view.

    Args:
        view: the :class:`trainer.synth.raster.View` they were drawn in.
        cars: the cars drawn.
        ids: (H, W) final instance-id image.
        cfg: label rules.

    Returns:
        (labels sorted Car-first by depth, track_id → visible fraction).
    """
    if not cars:
        return [], {}
    camera = view.camera
    dims = np.array([c.dims for c in cars], dtype=np.float64)
    location, rotation_y = box_from_world(
        view.T_world_cam,
        np.array([c.position for c in cars]),
        rot_y(np.array([c.yaw for c in cars])),
    )
    assert isinstance(rotation_y, np.ndarray)  # (N,): N boxes in
    corners = box_corners(dims, location, rotation_y)
    boxes, valid = project_boxes(camera, corners, near=view.near)
    full, _ = project_boxes(camera, corners, near=view.near, clip=False)
    area_scale = camera.width * camera.height / (1242.0 * 375.0)
    min_height = cfg.dontcare_height_px * camera.height / 375.0
    v0, v1 = cfg.occlusion_visible
    labels, fractions = [], {}
    for k, car in enumerate(cars):
        if not valid[k] or car.silhouette_px == 0:
            continue
        x0, y0, x1, y1 = car.crop
        visible = int(np.count_nonzero(ids[y0:y1, x0:x1] == car.track_id + 1))
        if visible < cfg.min_visible_px * area_scale:
            continue
        fraction = visible / car.silhouette_px
        fractions[car.track_id] = fraction
        b, f = boxes[k], full[k]
        full_area = max((f[2] - f[0]) * (f[3] - f[1]), 1e-9)
        truncated = float(np.clip(1.0 - (b[2] - b[0]) * (b[3] - b[1]) / full_area, 0.0, 1.0))
        bbox = (float(b[0]), float(b[1]), float(b[2]), float(b[3]))
        if truncated > cfg.max_truncation:  # mostly outside: its visible part is ignored
            labels.append(_dontcare(bbox))
            continue
        loc = location[k]
        too_small = b[3] - b[1] < min_height or fraction < cfg.dontcare_visible
        if too_small or loc[2] > cfg.dontcare_depth_m:
            labels.append(_dontcare(bbox))
            continue
        ry = float(rotation_y[k])
        labels.append(
            Detection(
                type="Car",
                truncated=truncated,
                occluded=0 if fraction >= v0 else (1 if fraction >= v1 else 2),
                alpha=float(alpha_from_rotation_y(ry, loc[0], loc[2])),
                bbox=bbox,
                dims=float3(dims[k]),
                location=(float(loc[0]), float(loc[1]), float(loc[2])),
                rotation_y=ry,
                track_id=car.track_id,
            )
        )
    labels.sort(key=lambda d: (d.type != "Car", d.location[2] if d.type == "Car" else d.bbox[0]))
    return labels, fractions
