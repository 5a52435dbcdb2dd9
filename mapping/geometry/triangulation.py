"""Where a static object is from where its 2D boxes are, and what that says about depth.

A monocular detector's depth can be off by a factor that every frame of a drive shares (haze,
contrast or blur that make cars look smaller, so farther): fusing frames cannot remove it, and
labels carry it into the fine-tuned model. The poses, which are metric, can. As the camera
drives past a parked car, the centre of the car's 2D box moves across the image at a rate set by
the car's distance alone. Fitting one 3D box to those centres over all views is a triangulation
that uses neither the detected depth nor the size of the 2D boxes (a detector that sees cars
too small shrinks their boxes about the same centre). Comparing the detected distances with the
triangulated ones then measures the detector's depth factor on this drive
(:func:`depth_ratio`), which :func:`mapping.labels.depth_scale.estimate` takes the
median of over the drive's static cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from mapping.geometry.boxes import box_corners
from mapping.geometry.camera import Camera, project_points
from mapping.geometry.transforms import invert_transform

__all__ = ["BoxTriangulation", "depth_ratio", "triangulate_box_centres"]

_RESIDUAL_SCALE = 0.05  # box heights: residuals beyond this count as outliers (soft L1)
_NOISE_FLOOR = 0.01  # box heights: smallest noise level the covariance is scaled by
_CHI2_1_MEDIAN = 0.4549  # median of a χ²(1) variable: median squared residual → variance
_MIN_DEPTH = 0.5  # metres: a solution with the box centre nearer to (or behind) a view is void


@dataclass(frozen=True)
class BoxTriangulation:
    """A triangulated bottom-face centre and its uncertainty.

    Attributes:
        location_world: (3,) metres.
        covariance: (3, 3) metres², from the fit's Jacobian scaled by the residuals' variance
            (robustly: from their median square).
    """

    location_world: np.ndarray
    covariance: np.ndarray


def _centres(P: np.ndarray, T_cam_world: np.ndarray, corners_world: np.ndarray) -> np.ndarray:
    """(N, 2) centres of the 2D boxes of one set of world corners seen by N cameras (corners
    behind a camera give NaN, which the fit treats as a large residual)."""
    corners_cam = np.einsum("nij,kj->nki", T_cam_world[:, :3, :3], corners_world)
    corners_cam += T_cam_world[:, None, :3, 3]
    uv, w = project_points(P, corners_cam)  # (N, 8, 2), (N, 8)
    uv[w <= 1e-6] = np.nan
    return 0.5 * (uv.min(axis=1) + uv.max(axis=1))


def triangulate_box_centres(
    camera: Camera,
    T_world_cam: np.ndarray,
    boxes: np.ndarray,
    R_world_obj: np.ndarray,
    dims: np.ndarray,
    location0: np.ndarray,
) -> BoxTriangulation | None:
    """The bottom-face centre whose 3D box projects onto the observed 2D box centres.

    The box keeps the given orientation and size; only its position is fitted, to the centres
    (not the extents) of the observed boxes, with residuals in units of each box's height and
    a soft-L1 loss. Boxes should not be truncated by the image border (their centres move).

    Args:
        camera: camera 2 (its P; boxes in its pixels).
        T_world_cam: (N, 4, 4) poses of the reference camera in the N views, N ≥ 2.
        boxes: (N, 4) observed 2D boxes x1, y1, x2, y2, pixels.
        R_world_obj: (3, 3) object orientation (x forwards, y down).
        dims: (3,) h, w, l in metres.
        location0: (3,) starting point, world frame (e.g. the fused position).

    Returns:
        The fit, or None where it is undetermined (fewer than 2 views, a box behind the camera
        at the solution, or a singular fit).
    """
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4 or T_world_cam.shape != (len(boxes), 4, 4):
        raise ValueError(
            f"T_world_cam, boxes: expected (N, 4, 4) and (N, 4), got {T_world_cam.shape} "
            f"and {boxes.shape}"
        )
    if len(boxes) < 2:
        return None
    T_cam_world = np.stack([invert_transform(T) for T in T_world_cam])
    corners_obj = box_corners(np.asarray(dims, dtype=np.float64), np.zeros(3), 0.0)  # (8, 3)
    # The corners in the world frame, relative to the bottom-face centre being fitted.
    corners_rel = corners_obj @ np.asarray(R_world_obj, dtype=np.float64).T
    observed = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    scale = np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)[:, None]

    def residuals(x: np.ndarray) -> np.ndarray:
        r = (_centres(camera.P, T_cam_world, corners_rel + x) - observed) / scale
        return np.nan_to_num(r, nan=1e3).ravel()

    fit = least_squares(
        residuals, np.asarray(location0, dtype=np.float64), loss="soft_l1",
        f_scale=_RESIDUAL_SCALE, x_scale=1.0, xtol=1e-6,
    )  # fmt: skip
    if not fit.success or not np.all(np.isfinite(fit.x)):
        return None
    centre = fit.x + corners_rel.mean(axis=0)
    depth = np.einsum("nj,j->n", T_cam_world[:, 2, :3], centre) + T_cam_world[:, 2, 3]
    if np.any(depth < _MIN_DEPTH):
        return None
    J = fit.jac
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e12:
        return None
    noise = max(float(np.median(fit.fun**2)) / _CHI2_1_MEDIAN, _NOISE_FLOOR**2)
    return BoxTriangulation(fit.x, np.linalg.inv(JtJ) * noise)


def depth_ratio(
    cams_world: np.ndarray, detected_world: np.ndarray, fit: BoxTriangulation
) -> tuple[float, float]:
    """How far the detector put the object, relative to the triangulation, over its views.

    Args:
        cams_world: (N, 3) camera centres of the views, world frame.
        detected_world: (N, 3) the detections' bottom-face centres, world frame.
        fit: from :func:`triangulate_box_centres` on the same views.

    Returns:
        (median of log(detected distance / triangulated distance), median relative standard
        deviation of the triangulated distance along each view's ray).
    """
    ray = fit.location_world - cams_world  # (N, 3)
    dist = np.linalg.norm(ray, axis=1)
    unit = ray / dist[:, None]
    sigma = np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", unit, fit.covariance, unit), 0.0))
    detected = np.linalg.norm(detected_world - cams_world, axis=1)
    return float(np.median(np.log(detected / dist))), float(np.median(sigma / dist))
