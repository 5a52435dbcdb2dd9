"""Where a person's boxes land in a frame (:mod:`mapping.review.review` places them): world
boxes seen from a frame's pose, the labels of placed cars, and a frame's labels finished
(occlusion afresh; a person's box dropped where it is wholly covered or truncated beyond
``labels.max_truncated``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import float3, float4
from mapping.geometry.reprojection import (
    exact_coverage,
    occlusion_coverage,
    occlusion_level,
    project_landmarks,
    truncation,
)
from mapping.geometry.transforms import alpha_from_rotation_y, wrap_angle
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from mapping.review.cars import Car
from mapping.review.corrections import WorldBox

__all__ = ["finish", "in_view", "placed_labels", "project"]


def project(
    landmark_map: LandmarkMap, T: np.ndarray, boxes: Sequence[WorldBox]
) -> tuple[list[tuple[float, float, float]], list[float], list[Any], np.ndarray] | None:
    """(locations, headings, 2D boxes (None: not in view), truncations) of world boxes
    seen from pose ``T``; None for no boxes."""
    if not boxes:
        return None
    proj = project_landmarks(
        landmark_map.camera, T,
        np.stack([b.location for b in boxes]), np.stack([b.R for b in boxes]),
        np.stack([b.dims for b in boxes]), landmark_map.config.labels.min_depth,
    )  # fmt: skip
    ok = proj.visible & (proj.depth <= landmark_map.config.association.max_range)
    assert proj.boxes_unclipped is not None
    clipped = np.where(ok[:, None], proj.boxes, 0.0)
    return (
        [float3(x) for x in proj.location_cam],
        [float(x) for x in proj.rotation_y],
        [float4(b) if v else None for b, v in zip(proj.boxes, ok, strict=True)],
        truncation(clipped, np.where(ok[:, None], proj.boxes_unclipped, 0.0)),
    )


def placed_labels(
    landmark_map: LandmarkMap, T: np.ndarray, placed: Sequence[tuple[Car, WorldBox, str]]
) -> list[Detection]:
    projected = project(landmark_map, T, [box for _, box, _ in placed])
    if projected is None:
        return []
    locations, headings, boxes, truncated = projected
    labels = []
    for (car, box, origin), loc, ry, bbox, trunc in zip(placed, locations, headings, boxes,
                                                        truncated, strict=True):  # fmt: skip
        if bbox is None:
            continue
        labels.append(Detection(
            type="Car",
            truncated=float(trunc),
            alpha=float(alpha_from_rotation_y(ry, loc[0], loc[2])),
            bbox=bbox,
            dims=float3(box.dims),
            location=loc,
            rotation_y=float(wrap_angle(ry)),
            score=1.0 if origin != "machine" else 0.99,
            track_id=car.id,
            extra={"landmark_id": car.id, "origin": origin, "heading_vouched": True,
                   "corrections": list(car.corrections), "status": car.motion or "",
                   "revision": landmark_map.revision},
        ))  # fmt: skip
    return labels


def finish(config: MapConfig, labels: list[Detection]) -> list[Detection]:
    """Occlusion afresh over the frame's labels; placed cars covered beyond
    wholly or truncated beyond ``max_truncated`` dropped."""
    if not labels:
        return labels
    c = config.labels
    boxes = np.array([d.bbox for d in labels], dtype=np.float64)
    depth = np.array([d.location[2] for d in labels])
    coverage = occlusion_coverage(boxes, depth)
    level = occlusion_level(coverage)
    placed = np.array([d.extra.get("origin", "machine") != "machine" for d in labels])
    full = np.flatnonzero(placed & (coverage >= 1.0))
    hidden = np.zeros(len(labels), dtype=bool)  # a person's box: hidden if wholly covered
    hidden[full] = exact_coverage(boxes, depth, full) >= 1.0
    out = []
    for k, d in enumerate(labels):
        origin = d.extra.get("origin", "machine")
        if origin == "machine" and "corrections" not in d.extra:
            extra = {**d.extra, "origin": "machine", "corrections": []}
            out.append(d.with_(occluded=int(level[k]), extra=extra))
            continue
        if origin != "machine" and (hidden[k] or d.truncated > c.max_truncated):
            continue
        out.append(d.with_(occluded=int(level[k])))
    out.sort(key=lambda d: d.location[2])
    return out


def in_view(landmark_map: LandmarkMap, box: WorldBox) -> list[float]:
    """First and last frame whose camera sees ``box`` in range, about (its centre in the
    image widened by its extent), or none."""
    indices = np.array(landmark_map.state.frames.indices())
    if not len(indices):
        return []
    T = np.stack([landmark_map.state.frames[int(i)].T_world_cam for i in indices])
    centre = box.location - np.array([0.0, 0.5 * box.dims[0], 0.0])
    cam = np.einsum("fji,fj->fi", T[:, :3, :3], centre - T[:, :3, 3])  # Rᵀ (x − t)
    P = landmark_map.camera.P
    image = cam @ P[:, :3].T + P[:, 3]
    depth = image[:, 2]
    c = landmark_map.config
    ok = (depth >= c.labels.min_depth) & (depth <= c.association.max_range)
    safe = np.where(ok, depth, 1.0)
    u = image[:, 0] / safe
    half = 0.5 * P[0, 0] * float(max(box.dims[1], box.dims[2])) / safe  # its extent, pixels
    ok &= (u >= -half) & (u <= landmark_map.camera.width + half)
    seen = indices[ok]
    return [float(seen.min()), float(seen.max())] if len(seen) else []
