"""KITTI 3D boxes: their corners, their 2D boxes through the camera (near-plane cut), 2D IoU,
and boxes between the camera and the world frame.

``location`` is the bottom-face centre, ``dims`` are (h, w, l), the object's length runs along
its own x axis, ``rotation_y`` turns it about the camera y axis.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from mapping.geometry.camera import Camera, project_in_front, project_unchecked
from mapping.geometry.transforms import (
    alpha_from_rotation_y,
    check_shape,
    heading_of_axis,
    rot_y,
    transform_points,
)

# Edges of the box returned by box_corners, as pairs of corner indices.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def float3(values: Iterable[float]) -> tuple[float, float, float]:
    """Three numbers (an (h, w, l) or an (x, y, z), a list or a (3,) array) as a tuple of floats."""
    x, y, z = values
    return float(x), float(y), float(z)


def float4(values: Iterable[float]) -> tuple[float, float, float, float]:
    """Four numbers (an (x1, y1, x2, y2) box, a list or a (4,) array) as a tuple of floats."""
    x1, y1, x2, y2 = values
    return float(x1), float(y1), float(x2), float(y2)


# box_corners' corners in the object frame, as multiples of (l/2, h, w/2).
_CORNER_X = np.array([1.0, 1, -1, -1, 1, 1, -1, -1])
_CORNER_Y = np.array([0.0, 0, 0, 0, -1, -1, -1, -1])
_CORNER_Z = np.array([1.0, -1, -1, 1, 1, -1, -1, 1])


def box_corners(
    dims: np.ndarray, location: np.ndarray, rotation_y: np.ndarray | float
) -> np.ndarray:
    """The 8 corners of KITTI boxes.

    Args:
        dims: (N, 3) or (3,) (h, w, l) in metres.
        location: (N, 3) or (3,) bottom-face centres in the camera frame.
        rotation_y: (N,) or scalar, radians.

    Returns:
        (N, 8, 3) (or (8, 3) for a single box) corners in the camera frame. Corners 0–3 are the
        bottom face, 4–7 the top face above them; 0, 1, 4, 5 are at the front (+x of the object).
    """
    dims = np.asarray(dims, dtype=np.float64)
    location = np.asarray(location, dtype=np.float64)
    single = dims.ndim == 1
    dims, location = np.atleast_2d(dims), np.atleast_2d(location)
    rotation_y = np.atleast_1d(np.asarray(rotation_y, dtype=np.float64))
    check_shape("dims", dims, (3,))
    check_shape("location", location, (3,))
    if not (len(dims) == len(location) == len(rotation_y)):
        raise ValueError(
            f"dims, location, rotation_y: expected the same N, got "
            f"{len(dims)}, {len(location)}, {len(rotation_y)}"
        )
    corners = _corners(dims, location, rotation_y)
    return corners[0] if single else corners


def _corners(dims: np.ndarray, location: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """:func:`box_corners` of (N, 3), (N, 3), (N,) float64 arrays, unchecked: (N, 8, 3)."""
    x = _CORNER_X * (0.5 * dims[:, 2:3])  # (N, 8) in the object frame
    y = _CORNER_Y * dims[:, 0:1]
    z = _CORNER_Z * (0.5 * dims[:, 1:2])
    c, s = np.cos(rotation_y)[:, None], np.sin(rotation_y)[:, None]
    corners = np.empty((len(dims), 8, 3))
    # rot_y(ry) @ (x, y, z): (c x + s z, y, −s x + c z), then the location.
    corners[..., 0] = c * x + s * z + location[:, 0:1]
    corners[..., 1] = y + location[:, 1:2]
    corners[..., 2] = c * z - s * x + location[:, 2:3]
    return corners


def project_boxes(
    camera: Camera, corners_cam: np.ndarray, near: float = 0.1, clip: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """2D boxes of 3D boxes, with the parts behind the near plane clipped away first.

    Each of the 12 edges is clipped against the plane at ``near`` metres in front of camera 2;
    the 2D box spans the projections of the corners in front of that plane and of the points
    where edges cross it, so a box that straddles the camera still gets the right 2D extent.

    Args:
        camera: the camera (its ``P`` and image size).
        corners_cam: (N, 8, 3) corners from :func:`box_corners`.
        near: near-plane distance in metres (> 0).
        clip: clip the 2D boxes to the image.

    Returns:
        boxes: (N, 4) x1, y1, x2, y2 in pixels (NaN where the box is wholly behind the plane or,
            with ``clip``, wholly outside the image).
        valid: (N,) bool.
    """
    corners_cam = np.asarray(corners_cam, dtype=np.float64)
    check_shape("corners_cam", corners_cam, (8, 3))
    if near <= 0:
        raise ValueError(f"near: expected > 0, got {near}")
    if corners_cam.shape[0] == 0:
        return np.zeros((0, 4)), np.zeros(0, dtype=bool)
    boxes, valid = _boxes(camera.P, corners_cam, near)
    return clip_boxes(camera, boxes, valid) if clip else (boxes, valid)


def _boxes(P: np.ndarray, corners_cam: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_boxes` of (N ≥ 1, 8, 3) float64 corners, unchecked and unclipped."""
    n = corners_cam.shape[0]
    # Depth in front of camera 2 is the homogeneous w of the projection.
    depth = corners_cam @ P[2, :3] + P[2, 3]  # (N, 8)
    if np.minimum.reduce(depth, axis=None) > near:  # the common case: no edge to cut
        uv = project_in_front(P, corners_cam)
        lo, hi = np.minimum.reduce(uv, axis=1), np.maximum.reduce(uv, axis=1)
        return np.concatenate([lo, hi], axis=1), np.ones(n, dtype=bool)
    a, b = BOX_EDGES[:, 0], BOX_EDGES[:, 1]
    da, db = depth[:, a] - near, depth[:, b] - near  # (N, 12)
    crosses = (da > 0) != (db > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, da / (da - db), 0.0)
    cut = corners_cam[:, a] + t[..., None] * (corners_cam[:, b] - corners_cam[:, a])  # (N,12,3)
    points = np.concatenate([corners_cam, cut], axis=1)  # (N, 20, 3)
    keep = np.concatenate([depth > near, crosses], axis=1)  # (N, 20)
    uv, _ = project_unchecked(P, points)
    lo = np.where(keep[..., None], uv, np.inf).min(axis=1)  # (N, 2)
    hi = np.where(keep[..., None], uv, -np.inf).max(axis=1)
    x1, y1, x2, y2 = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
    boxes = np.stack([x1, y1, x2, y2], axis=1)
    valid = np.any(keep, axis=1)
    boxes[~valid] = np.nan
    return boxes, valid


def clip_boxes(
    camera: Camera, boxes: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unclipped 2D boxes from :func:`project_boxes` (``clip=False``) clipped to the image.

    Returns new (boxes, valid): boxes wholly outside the image become invalid (NaN).
    """
    boxes = boxes.clip(0.0, camera.box_limits)  # a new array; NaN stays NaN
    valid = valid & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    if not valid.all():
        boxes[~valid] = np.nan
    return boxes, valid


def paired_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(M,) IoU of ``boxes_a[i]`` with ``boxes_b[i]`` (both (M, 4)): the diagonal of
    :func:`iou_2d` without the (M, M) matrix; NaN boxes give 0."""
    w = np.minimum(boxes_a[:, 2], boxes_b[:, 2]) - np.maximum(boxes_a[:, 0], boxes_b[:, 0])
    h = np.minimum(boxes_a[:, 3], boxes_b[:, 3]) - np.maximum(boxes_a[:, 1], boxes_b[:, 1])
    inter = np.maximum(w, 0) * np.maximum(h, 0)
    area_a = (boxes_a[:, 2] - boxes_a[:, 0]) * (boxes_a[:, 3] - boxes_a[:, 1])
    area_b = (boxes_b[:, 2] - boxes_b[:, 0]) * (boxes_b[:, 3] - boxes_b[:, 1])
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def iou_2d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of (N, 4) and (M, 4) boxes (x1, y1, x2, y2) → (N, M); NaN boxes give 0."""
    boxes_a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 4)
    boxes_b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 4)
    ix1 = np.maximum(boxes_a[:, None, 0], boxes_b[None, :, 0])
    iy1 = np.maximum(boxes_a[:, None, 1], boxes_b[None, :, 1])
    ix2 = np.minimum(boxes_a[:, None, 2], boxes_b[None, :, 2])
    iy2 = np.minimum(boxes_a[:, None, 3], boxes_b[None, :, 3])
    inter = np.maximum(ix2 - ix1, 0) * np.maximum(iy2 - iy1, 0)
    area_a = (boxes_a[:, 2] - boxes_a[:, 0]) * (boxes_a[:, 3] - boxes_a[:, 1])
    area_b = (boxes_b[:, 2] - boxes_b[:, 0]) * (boxes_b[:, 3] - boxes_b[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = inter / (area_a[:, None] + area_b[None, :] - inter)
    return nan_to_zero(iou)


def nan_to_zero(x: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(x, nan=0.0)`` of a float array (a new array: NaN → 0, ±inf → the
    largest finite values), for a fraction of its cost where nothing is infinite."""
    x = np.where(np.isnan(x), 0.0, x)
    return x if np.isfinite(x).all() else np.nan_to_num(x)


def box_to_world(
    T_world_cam: np.ndarray, location_cam: np.ndarray, rotation_y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame boxes to the world frame.

    Args:
        T_world_cam: (4, 4) pose of the camera.
        location_cam: (N, 3) bottom centres in the camera frame.
        rotation_y: (N,) headings about the camera y axis.

    Returns:
        location_world: (N, 3); R_world_obj: (N, 3, 3) full object orientations in the world.
    """
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    location_world = transform_points(T_world_cam, location_cam)
    R_world_obj = T_world_cam[:3, :3] @ rot_y(np.asarray(rotation_y, dtype=np.float64))
    return location_world, R_world_obj


def box_from_world(
    T_world_cam: np.ndarray, location_world: np.ndarray, R_world_obj: np.ndarray
) -> tuple[np.ndarray, np.ndarray | float]:
    """World-frame boxes to camera-frame KITTI (location, rotation_y).

    The heading is the object's x axis seen in the camera's x–z plane (full circle), so a small
    camera pitch or roll between frames does not bend it.

    Returns:
        location_cam: (N, 3); rotation_y: (N,) (a float for one box given as (3,), (3, 3)).
    """
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    check_shape("T_world_cam", T_world_cam, (4, 4))
    location_world = np.asarray(location_world, dtype=np.float64)
    check_shape("location_world", location_world, (3,))
    R_world_obj = np.asarray(R_world_obj, dtype=np.float64)
    check_shape("R_world_obj", R_world_obj, (3, 3))
    return _from_world(T_world_cam, location_world, R_world_obj)


def world_boxes_in_camera(
    camera: Camera,
    T_world_cam: np.ndarray,
    location_world: np.ndarray,
    R_world_obj: np.ndarray,
    dims: np.ndarray,
    near: float = 0.1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World-frame boxes seen from the frame whose pose is ``T_world_cam``: their KITTI
    (location, rotation_y) there and their unclipped, near-plane-cut 2D boxes — what
    :func:`box_from_world`, :func:`box_corners` and :func:`project_boxes` (``clip=False``)
    give, with their checks left to the caller.

    Args:
        camera: camera 2.
        T_world_cam: (4, 4) float64.
        location_world: (N, 3) float64 bottom centres.
        R_world_obj: (N, 3, 3) float64 orientations.
        dims: (N, 3) float64 (h, w, l).
        near: metres (> 0).

    Returns:
        location_cam (N, 3), rotation_y (N,), boxes (N, 4) unclipped (NaN: wholly behind the
        near plane), in_front (N,) bool.
    """
    location_cam, rotation_y = _from_world(T_world_cam, location_world, R_world_obj)
    rotation_y = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    if len(dims) == 0:
        return location_cam, rotation_y, np.zeros((0, 4)), np.zeros(0, dtype=bool)
    boxes, in_front = _boxes(camera.P, _corners(dims, location_cam, rotation_y), near)
    return location_cam, rotation_y, boxes, in_front


def _from_world(
    T_world_cam: np.ndarray, location_world: np.ndarray, R_world_obj: np.ndarray
) -> tuple[np.ndarray, np.ndarray | float]:
    """:func:`box_from_world` of float64 arrays, unchecked."""
    R_wc, t_wc = T_world_cam[:3, :3], T_world_cam[:3, 3]
    location_cam = (location_world - t_wc) @ R_wc  # R_wcᵀ (p − t), row-wise
    # The heading needs only the object's x axis in the camera frame: R_wcᵀ x_world.
    return location_cam, heading_of_axis(R_world_obj[..., :, 0] @ R_wc)


@dataclass(frozen=True)
class Box3D:
    """One KITTI box in the camera frame: dims (h, w, l), bottom-centre location, rotation_y."""

    dims: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float

    def corners(self) -> np.ndarray:
        """(8, 3) corners in the camera frame (see :func:`box_corners`)."""
        return box_corners(np.array(self.dims), np.array(self.location), self.rotation_y)

    @property
    def alpha(self) -> float:
        return float(alpha_from_rotation_y(self.rotation_y, self.location[0], self.location[2]))

    def as_world(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(location_world (3,), R_world_obj (3, 3))."""
        loc, R = box_to_world(T_world_cam, np.array([self.location]), np.array([self.rotation_y]))
        return loc[0], R[0]

    @classmethod
    def from_world(
        cls,
        dims: tuple[float, float, float],
        location_world: np.ndarray,
        R_world_obj: np.ndarray,
        T_world_cam: np.ndarray,
    ) -> Box3D:
        loc, ry = box_from_world(T_world_cam, np.asarray(location_world)[None], R_world_obj[None])
        return cls(float3(dims), float3(loc[0]), float(np.ravel(ry)[0]))
