"""Drawing 3D and 2D boxes on images (OpenCV), for previews and reports."""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import BOX_EDGES, box_corners
from mapping.geometry.camera import Camera, project_points

__all__ = ["draw_box_2d", "draw_box_3d"]

# Corners of the front face (+x of the object) in box_corners' order.
_FRONT = (0, 1, 5, 4)


def draw_box_3d(
    canvas: np.ndarray,
    camera: Camera,
    det: Detection,
    color: tuple[int, int, int],
    thickness: int = 1,
    label: str | None = None,
    near: float = 0.1,
    label_at: Literal["top", "bottom"] = "top",
) -> None:
    """Draws a KITTI box's 12 edges in place, the front face crossed so heading is visible.

    Edges with an end behind ``near`` metres are skipped (no wrap-around artefacts).

    Args:
        canvas: (H, W, 3) uint8 BGR image, modified in place.
        camera: the image's camera.
        det: the box (dims, location, rotation_y in the camera frame).
        color: BGR colour.
        thickness: line width in pixels.
        label: optional text drawn next to the box (see ``label_at``).
        near: nearest depth drawn, metres.
        label_at: "top" puts ``label`` above the box's highest corner; "bottom" puts it under
            the box, left-aligned (clear of a 2D box's own label, which :func:`draw_box_2d`
            puts above that box).
    """
    if label_at not in ("top", "bottom"):
        raise ValueError(f"label_at: expected 'top' or 'bottom', got {label_at!r}")
    corners = box_corners(np.array(det.dims), np.array(det.location), det.rotation_y)
    uv, depth = project_points(camera.P, corners)
    ok = depth > near
    uv = np.clip(np.nan_to_num(uv), -1e4, 1e4)  # OpenCV's integer coordinates must not overflow
    pts = [tuple(round(c) for c in p) if o else None for p, o in zip(uv, ok, strict=True)]
    for a, b in BOX_EDGES:
        if pts[a] is not None and pts[b] is not None:
            cv2.line(canvas, pts[a], pts[b], color, thickness, cv2.LINE_AA)
    f = [p for p in (pts[i] for i in _FRONT) if p is not None]
    if len(f) == len(_FRONT):
        cv2.line(canvas, f[0], f[2], color, thickness, cv2.LINE_AA)
        cv2.line(canvas, f[1], f[3], color, thickness, cv2.LINE_AA)
    visible = [p for p in pts if p is not None]
    if not label or not visible:
        return
    if label_at == "top":
        top = min(visible, key=lambda p: p[1])
        origin = (top[0], max(top[1] - 3, 10))
    else:
        (_, text_h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
        bottom = max(p[1] for p in visible) + thickness + 3 + text_h
        origin = (min(p[0] for p in visible), min(bottom, canvas.shape[0] - 3))
    cv2.putText(canvas, label, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.35, color, 1, cv2.LINE_AA)


def draw_box_2d(
    canvas: np.ndarray, det: Detection, color: tuple[int, int, int], label: str | None = None
) -> None:
    """Draws a detection's 2D box in place, with an optional label (e.g. its score)."""
    x1, y1, x2, y2 = (round(v) for v in det.bbox)
    cv2.rectangle(canvas, (x1, y1), (x2, y2), color, 1, cv2.LINE_AA)
    if label:
        cv2.putText(
            canvas,
            label,
            (x1, max(y1 - 3, 10)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            color,
            1,
            cv2.LINE_AA,
        )
