"""A landmark's observation table and what each observation weighs in its fusion.

Observations are rows of a float64 table whose columns are named by :data:`OBS` (all positions
in the world frame): the frame, the detection's score and σs, its depth, world location,
rotation, dimensions, the camera centre it was seen from and its 2D box. "bbox" came last and
later: landmarks saved without it (:data:`LEGACY_COLUMNS` wide) load with NaN boxes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mapping.map.fusion import information_matrices

__all__ = ["LEGACY_COLUMNS", "N_COLUMNS", "OBS", "ObservationNoise", "Weights", "weights"]

_COLUMNS = [("frame", 1), ("score", 1), ("sigma_depth", 1), ("sigma_alpha", 1), ("depth", 1),
            ("loc", 3), ("R", 9), ("dims", 3), ("cam", 3), ("bbox", 4)]  # fmt: skip
LEGACY_COLUMNS = 25
OBS: dict[str, int | slice] = {}
_start = 0
for _name, _width in _COLUMNS:
    OBS[_name] = _start if _width == 1 else slice(_start, _start + _width)
    _start += _width
N_COLUMNS = _start
_SIGMA_ALPHA_REF = 0.1  # radians: σ_alpha that weighs like score 1 in "sigma" weighting


@dataclass(frozen=True)
class ObservationNoise:
    """What an observation weighs in the fusion (see :func:`weights`).

    Attributes:
        weighting: "score" (weights are detection scores) or "sigma" (the detection's own σ
            where it has one, else its score).
        depth_sigma_abs, depth_sigma_rel: assumed depth σ = abs + rel · depth, metres.
        perp_sigma_abs, perp_sigma_rel: assumed cross-ray σ = abs + rel · depth, metres.
        sigma_floor: smallest σ taken from a detection (metres / radians).
    """

    weighting: str
    depth_sigma_abs: float
    depth_sigma_rel: float
    perp_sigma_abs: float
    perp_sigma_rel: float
    sigma_floor: float


class Weights(NamedTuple):
    """Per-observation fusion weights of N rows.

    Attributes:
        info: (N, 3, 3) weighted position information matrices.
        info_unit: (N, 3, 3) the same, unweighted (for normalised residuals).
        w_pos: (N,) position weights.
        w_rot: (N,) rotation weights.
    """

    info: np.ndarray
    info_unit: np.ndarray
    w_pos: np.ndarray
    w_rot: np.ndarray

    def rows(self, rows: np.ndarray) -> Weights:
        """The weights of the ``rows`` mask or indices."""
        return Weights(*(x[rows] for x in self))


def weights(obs: np.ndarray, noise: ObservationNoise) -> Weights:
    """The fusion weights of ``obs`` rows (N, N_COLUMNS) under ``noise``."""
    c = noise
    score = np.maximum(obs[:, OBS["score"]], 1e-3)  # np.clip(…, 1e-3, None), cheaper
    depth = np.abs(obs[:, OBS["depth"]])
    sigma_a = c.depth_sigma_abs + c.depth_sigma_rel * depth
    sigma_p = c.perp_sigma_abs + c.perp_sigma_rel * depth
    w_pos, w_rot = score.copy(), score.copy()
    if c.weighting == "sigma":
        sd, sa = obs[:, OBS["sigma_depth"]], obs[:, OBS["sigma_alpha"]]
        has_d, has_a = np.isfinite(sd), np.isfinite(sa)
        sigma_a = np.where(has_d, np.maximum(sd, c.sigma_floor), sigma_a)
        w_pos = np.where(has_d, 1.0, w_pos)
        ref = np.maximum(np.where(has_a, sa, 1.0), c.sigma_floor)
        w_rot = np.where(has_a, (_SIGMA_ALPHA_REF / ref) ** 2, w_rot)
    rays = obs[:, OBS["loc"]] - obs[:, OBS["cam"]]
    # np.linalg.norm(rays, axis=1, keepdims=True) without its generic dispatch
    rays /= np.maximum(np.sqrt(np.add.reduce(rays * rays, axis=1, keepdims=True)), 1e-9)
    info_unit = information_matrices(rays, sigma_a, sigma_p, np.ones(len(obs)))
    return Weights(info_unit * w_pos[:, None, None], info_unit, w_pos, w_rot)
