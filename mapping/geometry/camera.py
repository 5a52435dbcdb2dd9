"""The rectified pinhole camera (camera 2) and the projection of points through it.

Points "in the camera frame" are in KITTI's reference camera (camera 0) and project through the
full ``P`` (KITTI's ``P2``), so camera 2's stereo offset is applied exactly once; see
:mod:`mapping.geometry.transforms` for the conventions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from mapping.geometry.transforms import check_shape


@dataclass(frozen=True)
class Camera:
    """A rectified pinhole camera (camera 2) and its image size.

    Attributes:
        P: (3, 4) projection from the reference camera frame to pixels (KITTI ``P2``).
        width: image width in pixels.
        height: image height in pixels.
        box_limits: (4,) the largest pixel coordinates of a 2D box (x1, y1, x2, y2) in the
            image: ``width − 1``, ``height − 1``, ``width − 1``, ``height − 1``.
    """

    P: np.ndarray
    width: int
    height: int
    K: np.ndarray = field(init=False, repr=False)
    center: np.ndarray = field(init=False, repr=False)
    box_limits: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=np.float64)
        if P.shape != (3, 4):
            raise ValueError(f"P: expected shape (3, 4), got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("P: must be finite")
        K = P[:, :3].copy()
        if abs(K[2, 2]) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"P: left 3×3 block is not an intrinsics matrix: {K.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}×{self.height}")
        K = K / K[2, 2]
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        # P = K [I | t]: the optical centre c satisfies P [c; 1] = 0, so c = -t.
        object.__setattr__(self, "center", -np.linalg.solve(P[:, :3], P[:, 3]))
        w, h = self.width - 1.0, self.height - 1.0
        object.__setattr__(self, "box_limits", np.array([w, h, w, h]))

    @classmethod
    def from_P(cls, P: ArrayLike, width: int, height: int) -> Camera:
        """From a 3×4 projection (12 numbers accepted, row-major)."""
        P_arr = np.asarray(P, dtype=np.float64)
        if P_arr.size != 12:
            raise ValueError(f"P: expected 12 numbers, got {P_arr.size}")
        return cls(P_arr.reshape(3, 4), width, height)

    @classmethod
    def from_K(cls, K: ArrayLike, width: int, height: int) -> Camera:
        """From 3×3 intrinsics (9 numbers accepted), no stereo offset."""
        K_arr = np.asarray(K, dtype=np.float64)
        if K_arr.size != 9:
            raise ValueError(f"K: expected 9 numbers, got {K_arr.size}")
        return cls(np.hstack([K_arr.reshape(3, 3), np.zeros((3, 1))]), width, height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    def scaled(self, sx: float, sy: float | None = None) -> Camera:
        """The camera of an image resized by (sx, sy) (pixel centres at half-integers)."""
        sy = sx if sy is None else sy
        S = np.diag([sx, sy, 1.0])
        return Camera(S @ self.P, round(self.width * sx), round(self.height * sy))

    def as_dict(self) -> dict:
        return {"P": self.P.ravel().tolist(), "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, data: dict) -> Camera:
        return cls.from_P(np.asarray(data["P"], dtype=np.float64), data["width"], data["height"])


def project_points(P: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projects points through P.

    Args:
        P: (3, 4) projection matrix.
        points_cam: (..., 3) points in the camera frame, metres.

    Returns:
        uv: (..., 2) pixel coordinates (meaningless where depth <= 0).
        depth: (...,) the homogeneous coordinate w (depth along camera 2's axis).
    """
    points_cam = np.asarray(points_cam, dtype=np.float64)
    check_shape("points_cam", points_cam, (3,))
    return project_unchecked(np.asarray(P, dtype=np.float64), points_cam)


def project_in_front(P: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """The pixels ``uv`` of :func:`project_unchecked` for float64 points all in front of the
    camera (``w`` > 0 everywhere: no division needs its floating-point errors silenced)."""
    h = points_cam @ P[:, :3].T + P[:, 3]
    return h[..., :2] / h[..., 2:3]


def project_unchecked(P: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_points` of float64 arrays, unchecked."""
    h = points_cam @ P[:, :3].T + P[:, 3]
    w = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[..., :2] / w[..., None]
    return uv, w
