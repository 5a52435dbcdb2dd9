"""The detector's depth scale on one drive, self-calibrated from the map's parked cars.

A detector can misjudge distance by a factor that every frame of a drive shares (haze or blur
that make cars look smaller; another camera): its static cars then sit too far or too near by
that factor. Each static landmark with enough inlier views measures it
(``depth_scale_method``): "triangulation" compares its detected distances with its 2D box
centres triangulated over the views (:mod:`mapping.geometry.triangulation`; a landmark counts where
that distance is known to ``depth_scale_sigma``), "travel" regresses its detections on the
camera's travel (:func:`mapping.map.motion.depth_scale_from_parallax`, over at least
``depth_scale_travel``; blind to an offset). The scale is the median of the landmarks'
factors (triangulation: weighted by their precision), or 1.0 while fewer than
``depth_scale_landmarks`` (> 0) landmarks measure it; clipped to [0.5, 2].

Labels divide their distance from the camera by it and keep their size, so their 2D box is
that of the car at the corrected distance (a detector that sees a car too far sees it too
small): :func:`rescaled`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from mapping.geometry.camera import Camera
from mapping.geometry.triangulation import depth_ratio, triangulate_box_centres
from mapping.labels.estimate_cache import EstimateCache
from mapping.map import fusion, motion
from mapping.map.config import MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog

__all__ = ["estimate", "rescaled", "triangulated_ratio"]

_BORDER_PX = 2.0  # pixels: a box this close to the image border may be cut by it
# How much parked cars' depth factors differ beyond their triangulation's σ: the detector
# misjudges each car its own way (on the synthetic target the MAD of the logs of a drive's
# factors is 0.06–0.2 while the fits' σ is 0.02–0.05), so precise fits weigh only a little more.
_RATIO_SPREAD = 0.1


def estimate(
    landmarks: Iterable[Landmark],
    frames: FrameLog,
    camera: Camera,
    config: MapConfig,
    settings: FusionSettings,
    cache: EstimateCache | None = None,
) -> float:
    """The depth scale measured by the map's landmarks (1.0: off, or too few measure it).

    Args:
        landmarks: every landmark of the map.
        frames: the map's frames (their poses place the views).
        camera: camera 2 and its image size.
        config: the map's settings (``calibration.depth_scale_*``, ``labels.min_observations``).
        settings: the landmarks' fusion settings.
        cache: where each landmark's triangulated ratio is kept with its fused estimate.
    """
    c = config
    if c.calibration.depth_scale_landmarks <= 0:
        return 1.0
    static = [
        lm for lm in landmarks
        if lm.status == "static" and lm.n_inliers >= c.labels.min_observations
    ]  # fmt: skip
    if c.calibration.depth_scale_method == "travel":
        tracks = [(lm.obs[:, OBS["cam"]], lm.obs[:, OBS["loc"]]) for lm in static]
        s, n = motion.depth_scale_from_parallax(tracks, c.calibration.depth_scale_travel)
    else:
        ratios = [triangulated_ratio(lm, frames, camera, settings, cache) for lm in static]
        ratios = [r for r in ratios if r is not None and r[1] <= c.calibration.depth_scale_sigma]
        n = len(ratios)
        s = 1.0
        if n:
            log_k, sigma = np.array(ratios).T
            weights = 1.0 / (sigma**2 + _RATIO_SPREAD**2)
            s = math.exp(fusion.weighted_median(log_k, weights))
    return float(np.clip(s, 0.5, 2.0)) if n >= c.calibration.depth_scale_landmarks else 1.0


def triangulated_ratio(
    lm: Landmark,
    frames: FrameLog,
    camera: Camera,
    settings: FusionSettings,
    cache: EstimateCache | None = None,
) -> tuple[float, float] | None:
    """(log detected / triangulated distance, its relative σ) of a static landmark, from its
    inlier views whose boxes the image border does not cut; None where fewer than three or
    the fit fails. Kept in ``cache``, if given, until the landmark is fused again."""

    def ratio() -> tuple[float, float] | None:
        rows = lm.agreeing_rows(settings)
        box = rows[:, OBS["bbox"]]
        m, W, H = _BORDER_PX, camera.width - 1.0, camera.height - 1.0
        inside = np.all(np.isfinite(box), axis=1) & (box[:, 0] > m) & (box[:, 1] > m)
        rows = rows[inside & (box[:, 2] < W - m) & (box[:, 3] < H - m)]
        if len(rows) < 3:
            return None
        T_world_cam = np.stack([frames.T_world_cam(int(f)) for f in rows[:, OBS["frame"]]])
        fit = triangulate_box_centres(
            camera, T_world_cam, rows[:, OBS["bbox"]], lm.R, lm.dims, lm.location
        )
        return None if fit is None else depth_ratio(rows[:, OBS["cam"]], rows[:, OBS["loc"]], fit)

    if cache is None:
        return ratio()
    return cache.get(lm, ("depth_ratio", settings.outlier_threshold), ratio)


def rescaled(location: np.ndarray, origin: np.ndarray, scale: float) -> np.ndarray:
    """``location`` with its distance from ``origin`` divided by ``scale``."""
    return location if scale == 1.0 else origin + (np.asarray(location) - origin) / scale
