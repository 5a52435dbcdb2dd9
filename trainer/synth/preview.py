"""Contact sheets of rendered frames with their ground-truth 3D boxes drawn.

Each ``Car`` box is drawn as its 12 projected edges, with the front face (KITTI corners 0, 1,
5, 4, at the object's +x) crossed, so a reader can check that the car's front in the image is
the box's front. ``DontCare`` regions are drawn as thin grey rectangles.
"""

from __future__ import annotations

import cv2
import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import BOX_EDGES, box_corners
from mapping.geometry.camera import Camera, project_points
from trainer.synth.domains import DomainPreset, get_domain
from trainer.synth.scenes import frame_seed, kitti_camera, render_labeled_frame

__all__ = ["contact_sheet", "draw_labels"]

FRONT = (0, 1, 5, 4)


def _clip_segment(a: np.ndarray, b: np.ndarray, wa: float, wb: float, near: float):
    """Clips a 3D segment to depth ≥ near (w linear along it); None if wholly behind."""
    if wa < near and wb < near:
        return None
    if wa < near:
        a = a + (near - wa) / (wb - wa) * (b - a)
    elif wb < near:
        b = b + (near - wb) / (wa - wb) * (a - b)
    return a, b


def draw_labels(
    image: np.ndarray, camera: Camera, labels: list[Detection], near: float = 0.3
) -> np.ndarray:
    """A copy of ``image`` with the labels' 3D boxes (cars) and 2D boxes (DontCare) drawn."""
    out = image.copy()
    for det in labels:
        if det.type == "DontCare":
            x1, y1, x2, y2 = (round(v) for v in det.bbox)
            cv2.rectangle(out, (x1, y1), (x2, y2), (160, 160, 160), 1)
            continue
        corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)
        w = corners @ camera.P[2, :3] + camera.P[2, 3]
        colour = (0, 255, 0) if det.occluded == 0 else (0, 200, 255)
        segments = [(a, b, colour, 1) for a, b in BOX_EDGES]
        segments += [(FRONT[0], FRONT[2], (0, 0, 255), 1), (FRONT[1], FRONT[3], (0, 0, 255), 1)]
        for a, b, col, thick in segments:
            seg = _clip_segment(corners[a], corners[b], w[a], w[b], near)
            if seg is None:
                continue
            uv, _ = project_points(camera.P, np.array(seg))
            p, q = (tuple(round(float(c)) for c in pt) for pt in np.clip(uv, -1e5, 1e5))
            cv2.line(out, p, q, col, thick, cv2.LINE_AA)
        text = f"{det.location[2]:.0f}m o{det.occluded}"
        x, y = int(det.bbox[0]), max(int(det.bbox[1]) - 3, 10)
        cv2.putText(out, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
    return out


def contact_sheet(
    domain: DomainPreset | str,
    count: int = 8,
    seed: int = 0,
    camera: Camera | None = None,
    columns: int = 2,
) -> np.ndarray:
    """A grid of ``count`` frames of ``domain`` with boxes drawn: (rows·H, columns·W, 3) BGR."""
    if count < 1 or columns < 1:
        raise ValueError(f"count and columns: expected ≥ 1, got {count}, {columns}")
    dom = get_domain(domain)
    camera = camera or kitti_camera(828, 250)
    tiles = []
    for i in range(count):
        frame = render_labeled_frame(dom, frame_seed(seed, i), camera)
        tile = draw_labels(frame.image, camera, frame.labels)
        cv2.putText(tile, f"{dom.name} #{i}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2)
        cv2.putText(tile, f"{dom.name} #{i}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255,) * 3, 1)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r : r + columns]) for r in range(0, len(tiles), columns)]
    return np.vstack(rows)
