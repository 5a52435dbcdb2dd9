"""Session cameras checked where they enter the service: a request's ``camera`` (P or K) and
a drive log's ``calib.txt`` (``P2``), and the pixel budget of a camera's frames.

A pinhole camera's intrinsics are ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; a projection is
``P = K [I | t]``, so its left 3×3 block is K and its last row is ``0 0 1 t3`` (KITTI's P2:
``0 0 1 0.0027``, camera 2 sits 6 cm beside camera 0). A matrix that is finite but no lens
makes (a focal length of no plausible size for its image, a principal point off the image)
used to be accepted and labelled nothing, or garbage; :func:`checked_camera` refuses it,
naming the matrix and what is wrong.

"Plausible focal length" is relative to the image: the field of view it gives across the
image's longer side, ``2·atan(max(W, H) / 2f)``, for fx and for fy alike, lies in
[``MIN_FOV_DEG``, ``MAX_FOV_DEG``] = [10°, 170°] (a 1242-px KITTI frame: f from 54 to 7099 px;
KITTI's own is 721.5, 81°). The longer side, not each axis, so a wide strip (a cropped
1242×100 frame, 8° vertically) is a camera too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mapping.geometry.camera import Camera
from service.errors import InvalidInput

__all__ = [
    "MAX_FOV_DEG",
    "MAX_OFFSET_M",
    "MIN_FOV_DEG",
    "CameraInvalid",
    "check_pixels",
    "checked_camera",
]

MIN_FOV_DEG = 10.0
"""Narrowest field of view across the image's longer side, degrees (a long telephoto)."""
MAX_FOV_DEG = 170.0
"""Widest field of view across the image's longer side, degrees (a fisheye, rectified)."""
MAX_OFFSET_M = 100.0
"""Largest offset of the camera from the frame its poses are given in (``|K⁻¹ P[:, 3]|``),
metres: a stereo rig's is centimetres; far beyond it, P's last column is garbage."""
_TOL = 1e-6  # the "0 0 1" entries, as a calib file writes them (%e keeps zeros exact)


class CameraInvalid(ValueError):
    """A matrix no pinhole camera has; ``field`` is ``"P"`` or ``"K"``."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def checked_camera(
    width: int,
    height: int,
    P: Sequence[float] | np.ndarray | None = None,
    K: Sequence[float] | np.ndarray | None = None,
) -> Camera:
    """The session camera of exactly one of ``P`` (12 numbers, row-major 3×4) or ``K`` (9,
    row-major 3×3) and the image size, once checked.

    Args:
        width: image width, pixels (> 0).
        height: image height, pixels (> 0).
        P: the 3×4 projection (KITTI ``P2``), or None.
        K: the 3×3 intrinsics, or None.

    Raises:
        CameraInvalid: naming ``P`` or ``K``: a wrong count, a non-finite entry, a last row
            other than ``0 0 1`` (P: ``0 0 1 t3``), a left block that is not upper triangular,
            a focal length that is not positive or gives a field of view outside
            [MIN_FOV_DEG, MAX_FOV_DEG], a principal point outside the image, or (P) an offset
            beyond MAX_OFFSET_M.
        ValueError: both or neither of P and K, or a size that is not positive.
    """
    if (P is None) == (K is None):
        raise ValueError("give exactly one of P (12 numbers) or K (9 numbers)")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}×{height}")
    name, values, count = ("P", P, 12) if P is not None else ("K", K, 9)
    flat = np.asarray(values, dtype=np.float64).ravel()
    if flat.size != count:
        raise CameraInvalid(name, f"expected {count} numbers, got {flat.size}")
    if not np.all(np.isfinite(flat)):
        raise CameraInvalid(name, "must be finite (no NaN or Inf)")
    matrix = flat.reshape(3, count // 3)
    _check_intrinsics(name, matrix[:, :3], width, height)
    if name == "P":
        offset = np.linalg.solve(matrix[:, :3], matrix[:, 3])  # t of P = K [I | t]
        if not np.linalg.norm(offset) <= MAX_OFFSET_M:
            raise CameraInvalid(
                name,
                f"the camera's offset K⁻¹·P[:, 3] is {np.linalg.norm(offset):.3g} m (at most "
                f"{MAX_OFFSET_M:g} m: a rig's cameras are centimetres apart)",
            )
        return Camera(matrix, width, height)
    return Camera.from_K(matrix, width, height)


def _check_intrinsics(name: str, K: np.ndarray, width: int, height: int) -> None:
    """Checks K (the left 3×3 block of P) against an image of ``width``×``height``."""
    last = "P's last row must be 0 0 1 t3" if name == "P" else "the last row must be 0 0 1"
    if np.abs(K[2] - (0.0, 0.0, 1.0)).max() > _TOL:
        raise CameraInvalid(name, f"{last}, got {_numbers(K[2])}")
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (fx > 0 and fy > 0):
        raise CameraInvalid(name, f"focal length must be positive, got fx={fx:g}, fy={fy:g}")
    if abs(K[1, 0]) > _TOL * fy:
        block = "its left 3×3 block" if name == "P" else "it"
        raise CameraInvalid(
            name,
            f"{block} must be upper triangular [fx s cx; 0 fy cy; 0 0 1], got "
            f"{name}[1][0] = {K[1, 0]:g}",
        )
    side = max(width, height)
    for axis, f in (("fx", fx), ("fy", fy)):
        fov = math.degrees(2.0 * math.atan(side / (2.0 * f)))
        if not MIN_FOV_DEG <= fov <= MAX_FOV_DEG:
            lo = side / (2.0 * math.tan(math.radians(MAX_FOV_DEG) / 2.0))
            hi = side / (2.0 * math.tan(math.radians(MIN_FOV_DEG) / 2.0))
            raise CameraInvalid(
                name,
                f"{axis}={f:g} px gives a {fov:.3g}° field of view across the image's "
                f"{side} px; a lens gives {MIN_FOV_DEG:g}° to {MAX_FOV_DEG:g}° "
                f"(f from {lo:.4g} to {hi:.4g} px)",
            )
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        raise CameraInvalid(
            name,
            f"principal point ({cx:g}, {cy:g}) lies outside the {width}×{height} image",
        )


def _numbers(row: np.ndarray) -> str:
    return " ".join(f"{v:g}" for v in row)


def check_pixels(width: int, height: int, max_pixels: int, field: str | None = None) -> None:
    """Refuses an image size of more than ``max_pixels`` (``SELFSUP3D_MAX_IMAGE_PIXELS``).

    Args:
        width: image width, pixels.
        height: image height, pixels.
        max_pixels: the most pixels a frame may have.
        field: what to name; None: ``camera.width`` or ``camera.height``, whichever is the
            longer side.

    Raises:
        InvalidInput: naming ``field``.
    """
    if width * height <= max_pixels:
        return
    where = field or ("camera.width" if width >= height else "camera.height")
    raise InvalidInput(
        f"{width}×{height} is {width * height / 1e6:.1f} MP a frame; this service takes at "
        f"most {max_pixels / 1e6:.1f} MP (SELFSUP3D_MAX_IMAGE_PIXELS = {max_pixels})",
        where,
    )
