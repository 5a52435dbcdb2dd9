"""Rigid transforms, rotations about the camera's y axis, headings and observation angles.

Conventions (used everywhere in the project):


* Column vectors and 4×4 float64 homogeneous transforms. ``T_a_b`` maps a point from frame
  ``b`` to frame ``a``: ``p_a = T_a_b @ p_b``; compose right to left,
  ``T_world_obj = T_world_cam @ T_cam_obj``.
* KITTI camera axes: x right, y down, z forward.
* "The camera frame" is KITTI's rectified reference camera (camera 0): KITTI object labels are
  expressed in it and KITTI odometry poses (``T_world_cam``) refer to it. Images are camera 2's;
  its 3×4 projection ``P`` (KITTI's ``P2``) maps reference-frame points to camera-2 pixels and
  encodes the stereo offset in its last column (``P = K [I | t]``). Every function that takes
  points "in the camera frame" means this reference frame and projects them with the full ``P``,
  so the offset is applied exactly once. :attr:`Camera.center` gives camera 2's optical centre
  in that frame, which is what visibility (behind-the-camera, near plane) is measured against.
* KITTI boxes: ``location`` is the bottom-face centre, ``dims`` are (h, w, l), the object's
  length runs along its own x axis, ``rotation_y`` turns it about the camera y axis, and
  ``alpha = rotation_y - atan2(x, z)`` (the observation angle).
"""

from __future__ import annotations

from typing import overload

import numpy as np
from numpy.typing import NDArray

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def check_shape(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> None:
    """Raises ValueError unless ``array`` has ``shape`` (None = any size) in its last axes."""
    tail = array.shape[array.ndim - len(shape) :] if array.ndim >= len(shape) else None
    if tail == shape:  # the common case, checked first: this runs on every geometry call
        return
    if tail is None or any(s is not None and s != t for s, t in zip(shape, tail, strict=True)):
        want = "(..., " + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {array.shape}")


@overload
def wrap_angle(angle: float) -> float: ...
@overload
def wrap_angle(angle: np.ndarray) -> np.ndarray: ...
def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wraps angles to [-π, π). Scalars stay scalars."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(wrapped) if a.ndim == 0 else wrapped


# ---------------------------------------------------------------------------------------------
# Rigid transforms
# ---------------------------------------------------------------------------------------------


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Builds 4×4 transforms from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    check_shape("R", R, (3, 3))
    check_shape("t", t, (3,))
    T = np.zeros((*np.broadcast_shapes(R.shape[:-2], t.shape[:-1]), 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverts rigid transforms (..., 4, 4) exactly (Rᵀ, −Rᵀt)."""
    T = np.asarray(T, dtype=np.float64)
    check_shape("T", T, (4, 4))
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R_inv, -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3]))


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True if ``T`` (4, 4) is finite, has last row (0, 0, 0, 1) and an orthonormal R, det +1."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    # np.allclose(a, b, atol=tol) without its overhead: |a − b| ≤ tol + 1e-5 |b|.
    return bool(
        (np.abs(T[3] - _LAST_ROW) <= tol + 1e-5 * _LAST_ROW).all()
        and (np.abs(R @ R.T - _EYE3) <= tol + 1e-5 * _EYE3).all()
        and abs(det - 1.0) < tol
    )


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> NDArray[np.float64]:
    """Maps points (..., 3) in frame b to frame a with ``T_a_b`` (4, 4)."""
    p_b: NDArray[np.float64] = np.asarray(points_b, dtype=np.float64)
    check_shape("points_b", p_b, (3,))
    T: NDArray[np.float64] = np.asarray(T_a_b, dtype=np.float64)
    check_shape("T_a_b", T, (4, 4))
    return p_b @ T[:3, :3].T + T[:3, 3]


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about the camera y axis by ``angle`` radians."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((*angle.shape, 3, 3))
    R[..., 0, 0] = c
    R[..., 0, 2] = s
    R[..., 1, 1] = 1.0
    R[..., 2, 0] = -s
    R[..., 2, 2] = c
    return R


def yaw_from_rotation(R: np.ndarray) -> np.ndarray | float:
    """Heading about the y axis of rotations (..., 3, 3), over the full circle [-π, π).

    The heading is the direction of the object's x axis (its length) in the x–z plane:
    ``atan2(-R[2, 0], R[0, 0])``; for ``R = rot_y(a)`` this returns ``a`` for every ``a``.
    Use this, not :func:`yaw_from_rotation_folded`.
    """
    R = np.asarray(R, dtype=np.float64)
    check_shape("R", R, (3, 3))
    return heading_of_axis(R[..., :, 0])


def heading_of_axis(x_axis: np.ndarray) -> np.ndarray | float:
    """:func:`yaw_from_rotation` from the object's x axis (..., 3) alone."""
    return wrap_angle(np.arctan2(-x_axis[..., 2], x_axis[..., 0]))


def yaw_from_rotation_folded(R: np.ndarray) -> np.ndarray | float:
    """The paper's formula ``atan2(-R31, sqrt(R11² + R21²))`` — kept for reference and tests.

    Its second argument is never negative, so it can only return angles in [-π/2, π/2]: a car
    facing backwards comes out facing forwards. Do not use it to recover ``rotation_y``.
    """
    R = np.asarray(R, dtype=np.float64)
    check_shape("R", R, (3, 3))
    return np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))


def alpha_from_rotation_y(
    rotation_y: np.ndarray | float, x: np.ndarray | float, z: np.ndarray | float
) -> np.ndarray | float:
    """KITTI observation angle ``alpha = rotation_y - atan2(x, z)``, wrapped to [-π, π)."""
    return wrap_angle(np.asarray(rotation_y) - np.arctan2(x, z))


def rotation_y_from_alpha(
    alpha: np.ndarray | float, x: np.ndarray | float, z: np.ndarray | float
) -> np.ndarray | float:
    """Inverse of :func:`alpha_from_rotation_y`: ``rotation_y = alpha + atan2(x, z)``."""
    return wrap_angle(np.asarray(alpha) + np.arctan2(x, z))
