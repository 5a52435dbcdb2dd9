"""One landmark: its observation table, descriptor bank and fused estimate.

The entity of :mod:`mapping.landmark_map` (which owns association and the map). Observations
are rows of a float64 table whose columns are named by :data:`OBS`; all positions are in the
world frame. A landmark is given the values it fuses with (:class:`FusionSettings`, built
from the map's :class:`~mapping.map.config.MapConfig` in one place,
:func:`mapping.landmark_map.fusion_settings`), not the map's whole configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.map import fusion

__all__ = [
    "OBS",
    "FusionSettings",
    "Landmark",
    "ObservationNoise",
]

# Column slices of the observation table (one row per observation).
# "bbox" (the detection's 2D box, camera 2 pixels) came last and later: landmarks saved
# without it (LEGACY_COLUMNS wide) load with NaN boxes.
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
    """What an observation weighs in the fusion (see :meth:`Landmark.weights`).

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


@dataclass(frozen=True)
class FusionSettings:
    """The values a landmark fuses its observations with, from the map's
    :class:`~mapping.map.config.MapConfig` (which documents each): its ``fusion`` group, the
    labels' ``min_observations`` and the ``motion`` group (``min_obs_motion`` is
    ``motion.min_observations``, ``motion_z`` is ``motion.z``, and so on).

    Attributes:
        noise: the observation noise model.
        outlier_threshold: normalised residual beyond which an observation is an outlier.
        axis_tolerance_deg: heading further off the consensus axis is an outlier.
        min_observations: inlier observations of a "static" (not "tentative") landmark.
        min_obs_motion: observations before the motion test runs.
        motion_min_displacement, motion_scale_tolerance, motion_z: the motion test's.
        moving_window: observed frames either side of a moving landmark's local fit.
        motion_heading: a moving landmark heads where it travels.
        motion_heading_sigma_deg, motion_heading_min_ratio: ... where the track gives the
            direction this precisely, for landmarks this much faster than the camera.
    """

    noise: ObservationNoise
    outlier_threshold: float
    axis_tolerance_deg: float
    min_observations: int
    min_obs_motion: int
    motion_min_displacement: float
    motion_scale_tolerance: float
    motion_z: float
    moving_window: int
    motion_heading: bool
    motion_heading_sigma_deg: float
    motion_heading_min_ratio: float


class Landmark:
    """Observations of one object and their fusion (see :mod:`mapping.map.fusion`)."""

    def __init__(self, landmark_id: int, type_: str = "Car"):
        self.id = int(landmark_id)
        self.type = type_
        self.obs = np.zeros((0, N_COLUMNS))
        self.descriptors = np.zeros((0, 32), dtype=np.uint8)
        self.status = "tentative"  # "tentative" | "static" | "moving"
        self.location = np.zeros(3)
        self.R = np.eye(3)
        self.dims = np.array([1.5, 1.6, 3.9])
        self.anchor = np.zeros(3)
        self.n_inliers = 0
        self.quality = 0.0
        self.best_score = 0.0  # highest score among the inlier observations
        self.agreement = 0.0
        self.mean_depth = 0.0
        self.mean_frame = 0.0  # mean frame index of the observations
        self.velocity = np.zeros(3)
        self.speed_bound = math.inf  # |v| + 2σ of the motion fit, metres/frame (inf: no fit)
        self._frames = np.zeros(0, dtype=np.int64)
        # Leading rows of ``obs`` that the map's stored copy already holds (see
        # :func:`mapping.map.landmark_record.to_record`): appends leave them as they are; a
        # removal or a merge rewrites them all (0).
        self.obs_stored = 0
        self._row_of: dict[int, int] | None = None  # frame → its (first) row; None: unbuilt
        # Per-row fusion weights of ``obs`` (see :meth:`weights`), kept in step with appends
        # and dropped when rows are removed or reordered: (noise model, info, info_unit,
        # w_pos, w_rot). Row-wise and exact: the same numbers as recomputing them.
        self._weight_cache: tuple | None = None
        # Results that depend only on the fused estimate (e.g. the 2D agreement of an
        # observation, see mapping.labels.labeling), dropped whenever it is recomputed.
        self.derived: dict = {}

    # -------------------------------------------------------------- observations

    @property
    def n_obs(self) -> int:
        return len(self.obs)

    def add(self, row: np.ndarray, descriptors: np.ndarray | None, max_descriptors: int) -> None:
        self.obs = np.vstack([self.obs, row[None]])  # appended: the weight cache stays valid
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))
        if self._row_of is not None:
            self._row_of.setdefault(int(row[OBS["frame"]]), len(self.obs) - 1)
        if descriptors is not None and len(descriptors):
            bank = np.vstack([self.descriptors, descriptors])
            self.descriptors = bank[-max_descriptors:]

    def remove_frame(self, index: int) -> None:
        self.obs = self.obs[self.obs[:, OBS["frame"]] != index]
        self.obs_stored = 0
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))

    def absorb(self, other: Landmark, max_descriptors: int) -> None:
        """Takes over the observations and descriptors of ``other``."""
        self.obs = np.vstack([self.obs, other.obs])
        self.obs = self.obs[np.argsort(self.obs[:, OBS["frame"]], kind="stable")]
        self.obs_stored = 0
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(self.obs[:, OBS["frame"]].astype(np.int64))
        self.descriptors = np.vstack([self.descriptors, other.descriptors])[-max_descriptors:]

    def load(self, obs: np.ndarray, descriptors: np.ndarray) -> None:
        """Sets the observation table and descriptor bank of a stored landmark (all rows
        count as stored; see :mod:`mapping.map.landmark_record`)."""
        self.obs = obs
        self.obs_stored = len(obs)
        self._row_of = None
        self._weight_cache = None
        self._frames = np.sort(obs[:, OBS["frame"]].astype(np.int64))
        self.mean_frame = float(obs[:, OBS["frame"]].mean()) if len(obs) else 0.0
        self.descriptors = descriptors

    @property
    def observed_frames(self) -> np.ndarray:
        """(n_obs,) int64 frame indices of the observations, ascending."""
        return self._frames

    def observed_in(self, index: int) -> bool:
        i = self._frames.searchsorted(index)
        return bool(i < len(self._frames) and self._frames[i] == index)

    def shares_frames(self, other: Landmark) -> bool:
        return bool(np.intersect1d(self._frames, other._frames).size)

    def observation(self, index: int) -> np.ndarray | None:
        """The observation row of frame ``index`` (None: not observed there)."""
        if self._row_of is None:
            self._row_of = {}
            for i, frame in enumerate(self.obs[:, OBS["frame"]].tolist()):
                self._row_of.setdefault(int(frame), i)
        i = self._row_of.get(index)
        return None if i is None else self.obs[i]

    def observed_box(self, index: int) -> np.ndarray | None:
        """(4,) the 2D box of the observation in frame ``index`` (None: none, or not stored)."""
        row = self.observation(index)
        if row is None:
            return None
        box = row[OBS["bbox"]]
        return box if np.all(np.isfinite(box)) else None

    def gap_to(self, index: int) -> int:
        """Frames between ``index`` and the nearest observation (large if none)."""
        if len(self._frames) == 0:
            return 1 << 30
        i = self._frames.searchsorted(index)
        best = 1 << 30
        if i < len(self._frames):
            best = int(self._frames[i] - index)
        if i > 0:
            best = min(best, int(index - self._frames[i - 1]))
        return best

    def spans(self, index: int) -> bool:
        return bool(len(self._frames) and self._frames[0] <= index <= self._frames[-1])

    # -------------------------------------------------------------- fusion

    def weights(self, obs: np.ndarray, noise: ObservationNoise):
        """Position information (weighted, unit) and rotation weights of ``obs`` rows."""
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
        info_unit = fusion.information_matrices(rays, sigma_a, sigma_p, np.ones(len(obs)))
        return info_unit * w_pos[:, None, None], info_unit, w_pos, w_rot

    def cached_weights(self, noise: ObservationNoise, rows: np.ndarray | None = None):
        """:meth:`weights` of all observations (or of the ``rows`` mask/indices), cached.

        Only the rows appended since the previous call are computed; the result is
        identical to ``weights(self.obs[rows], noise)``.
        """
        c = key = noise
        cache = self._weight_cache
        n = len(self.obs)
        if cache is None or cache[0] != key or len(cache[3]) > n:
            cache = (key, *self.weights(self.obs, c))
        elif len(cache[3]) < n:
            new = self.weights(self.obs[len(cache[3]) :], c)
            cache = (
                key,
                *(np.concatenate([old, x]) for old, x in zip(cache[1:], new, strict=True)),
            )
        self._weight_cache = cache
        if rows is None:
            return cache[1:]
        return tuple(x[rows] for x in cache[1:])

    def _orientation(self, R: np.ndarray, w: np.ndarray, tol: float):
        R_fixed, _, inliers = fusion.resolve_heading_flips(R, w, tol)
        if not inliers.any() or w[inliers].sum() <= 0:
            inliers = np.ones(len(R), dtype=bool)
        # Weights here are ours (finite, non-negative, not all zero): no re-validation.
        return fusion.chordal_mean(R_fixed[inliers], w[inliers], validate=False), inliers

    def fuse(self, settings: FusionSettings) -> None:
        """Recomputes the fused estimate and the static/moving status from all observations."""
        c = settings
        obs = self.obs
        n = len(obs)
        self.derived = {}
        info, info_unit, w_pos, w_rot = self.cached_weights(c.noise)
        points = obs[:, OBS["loc"]]
        R_all = obs[:, OBS["R"]].reshape(n, 3, 3)
        frames = obs[:, OBS["frame"]]
        tol = math.radians(c.axis_tolerance_deg)
        moving = False
        fit = self.track_fit(c.noise)
        self.speed_bound = math.inf
        if fit is not None:
            v, sv = fit.velocity, fit.velocity_sigma
            self.speed_bound = math.sqrt(v @ v) + 2 * math.sqrt(sv @ sv)
        if n >= c.min_obs_motion:
            ego, span = self._ego_travel()
            moving = fusion.motion_test(
                fit, span, ego, c.motion_min_displacement, c.motion_scale_tolerance, c.motion_z
            )
        if moving:
            assert fit is not None
            self.status = "moving"
            self.velocity = fit.velocity
            self.location = fit.position
            self.R, rot_in = self._orientation(R_all, w_rot, tol)
            if c.motion_heading:  # ``fit`` is the whole track's: no local fit to try first
                self.R, _ = self._heading_from_track(self.R, None, c)
            inliers = rot_in
            self.anchor = fit.at(float(frames.max()))
        else:
            self.status = "static" if n >= c.min_observations else "tentative"
            self.velocity = np.zeros(3)
            self.location, pos_in, _ = fusion.fuse_position(
                points, info, info_unit, c.outlier_threshold
            )
            self.R, rot_in = self._orientation(R_all[pos_in], w_rot[pos_in], tol)
            inliers = pos_in.copy()
            inliers[np.flatnonzero(pos_in)[~rot_in]] = False
            self.anchor = self.location
        w_in = w_pos[inliers] if inliers.any() else w_pos
        dims_src = obs[inliers, OBS["dims"]] if inliers.any() else obs[:, OBS["dims"]]
        self.dims = fusion.weighted_median(dims_src, w_in)
        self.n_inliers = int(inliers.sum())
        scores = obs[:, OBS["score"]]
        # np.average(scores[inliers], weights=w_in) without its checks: the same arithmetic
        self.quality = float((scores[inliers] * w_in).sum() / w_in.sum()) if inliers.any() else 0.0
        self.best_score = float(scores[inliers].max()) if inliers.any() else 0.0
        self.agreement = self.n_inliers / n
        self.mean_depth = float(np.mean(np.abs(obs[:, OBS["depth"]])))
        self.mean_frame = float(frames.mean())

    def moving_pose(
        self, index: int, settings: FusionSettings
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """(location (3,), R (3, 3), driven) of a moving landmark at frame ``index`` from a
        local fit; ``driven``: the heading comes from the direction of travel
        (:meth:`_heading_from_track`), not from appearance alone.

        The window is centred on the observed frame nearest ``index``, so the same code
        interpolates inside the track and extrapolates a frame or two beyond it.
        """
        if len(self._frames) == 0:
            return None
        c = settings
        frames = self.obs[:, OBS["frame"]]
        nearest = float(frames[np.abs(frames - index).argmin()])
        # The local fit depends only on the window around ``nearest``: cached until refused.
        key = ("moving_pose", nearest, c)
        if key not in self.derived:
            local = np.abs(frames - nearest) <= c.moving_window
            obs = self.obs[local]
            info, info_unit, _, w_rot = self.cached_weights(c.noise, local)
            fit = fusion.fit_constant_velocity(obs[:, OBS["loc"]], obs[:, OBS["frame"]], info)
            fixed = None
            if fit is None:
                fixed = fusion.fuse_position(obs[:, OBS["loc"]], info, info_unit, 1e9, 0)[0]
            R_local = obs[:, OBS["R"]].reshape(-1, 3, 3)
            R, _ = self._orientation(R_local, w_rot, math.radians(c.axis_tolerance_deg))
            driven = False
            if c.motion_heading and self.status == "moving":
                # Only where the motion test found motion: a parked car's apparent drift (a
                # depth scale error times the ego motion) must not turn it.
                R, driven = self._heading_from_track(R, fit, c)
            self.derived[key] = (fit, fixed, R, driven)
        fit, fixed, R, driven = self.derived[key]
        location = fit.at(float(index)) if fit is not None else fixed
        return location, R, driven

    def moving_speed_sigma(self, index: int, settings: FusionSettings) -> float:
        """|σ_v| (metres per frame) of the local fit :meth:`moving_pose` uses at frame
        ``index`` (inf: no fit): how fast the fit's position uncertainty grows away from its
        observations."""
        if self.moving_pose(index, settings) is None:
            return math.inf
        frames = self.obs[:, OBS["frame"]]
        nearest = float(frames[np.abs(frames - index).argmin()])
        fit = self.derived[("moving_pose", nearest, settings)][0]
        if fit is None:
            return math.inf
        return math.sqrt(float(fit.velocity_sigma @ fit.velocity_sigma))

    def _ego_travel(self) -> tuple[float, float]:
        """(metres the camera moved, frames) from the first to the last observation."""
        frames = self.obs[:, OBS["frame"]]
        if len(frames) == 0:
            return 0.0, 0.0
        first, last = np.argmin(frames), np.argmax(frames)
        step = self.obs[last, OBS["cam"]] - self.obs[first, OBS["cam"]]
        return math.sqrt(step @ step), float(frames[last] - frames[first])

    def _heading_from_track(
        self, R: np.ndarray, fit, settings: FusionSettings
    ) -> tuple[np.ndarray, bool]:
        """``R`` turned towards the direction of travel (:func:`fusion.heading_from_motion`):
        from ``fit`` (a local fit, or None) where that settles it, else from the fit of the
        whole track, which is less local but, over many frames, far more precise. The flag
        says whether the direction of travel set the heading; a turn by π alone leaves the
        axis the detector's reading, which it does not vouch for."""
        max_sigma = math.radians(settings.motion_heading_sigma_deg)
        # A parked car whose depth is consistently off by a factor (1 + s) seems to move at
        # s × the ego speed: slower apparent motion than the bound below says nothing about
        # its heading.
        ego, span = self._ego_travel()
        if span <= 0:
            return R, False
        min_speed = settings.motion_heading_min_ratio * ego / span
        track = self.track_fit(settings.noise)
        if track is None or math.sqrt(track.velocity @ track.velocity) < min_speed:
            return R, False
        whole = (track.velocity, track.velocity_sigma, max_sigma)
        if fit is not None:
            turned, how = fusion.heading_from_motion(R, fit.velocity, fit.velocity_sigma, max_sigma)
            if how == "track":
                return turned, True
            if how == "flipped":
                # The local fit's front/back stands; the whole track may give the direction.
                along, how = fusion.heading_from_motion(turned, *whole)
                return (along, True) if how == "track" else (turned, False)
        turned, how = fusion.heading_from_motion(R, *whole)
        return turned, how == "track"

    def track_fit(self, noise: ObservationNoise) -> fusion.MotionFit | None:
        """The constant-velocity fit of all observations (None: too few). Cached until refused."""
        key = ("track_fit", noise)
        if key not in self.derived:
            _, info_unit, _, _ = self.cached_weights(noise)
            self.derived[key] = fusion.fit_constant_velocity(
                self.obs[:, OBS["loc"]], self.obs[:, OBS["frame"]], info_unit
            )
        return self.derived[key]

    def agreeing_mask(self, settings: FusionSettings) -> np.ndarray:
        """(N,) bool: the observations the fused position keeps as inliers (normalised
        residual at most ``outlier_threshold``). Cached until refused."""
        c = settings
        key = ("agreeing", c.outlier_threshold, c.noise)
        if key not in self.derived:
            _, info_unit, _, _ = self.cached_weights(c.noise)
            residual = fusion.normalised_residuals(
                self.obs[:, OBS["loc"]], self.location, info_unit
            )
            self.derived[key] = residual <= c.outlier_threshold
        return self.derived[key]

    def agreeing_rows(self, settings: FusionSettings) -> np.ndarray:
        """(M, N_COLUMNS) the observations the fused position keeps as inliers."""
        return self.obs[self.agreeing_mask(settings)]

    def agreeing_frames(self, settings: FusionSettings) -> np.ndarray:
        """Frames (ascending) of the observations the fused position keeps as inliers."""
        return np.sort(self.obs[self.agreeing_mask(settings), OBS["frame"]])

    def fused_origin(self, settings: FusionSettings) -> np.ndarray:
        """Where the fused (static) position is seen from: the inlier observations' camera
        centres averaged with the fusion's own information weights, so that rescaling the
        fused position about it equals fusing rescaled observations."""
        keep = self.agreeing_mask(settings)
        if not keep.any():
            keep = np.ones_like(keep)
        info = self.cached_weights(settings.noise)[0][keep]
        b = np.einsum("nij,nj->i", info, self.obs[keep, OBS["cam"]])
        return np.linalg.solve(info.sum(axis=0), b)

    def nearest_pose(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(location, R) of the observation nearest in time to frame ``index``."""
        obs = self.obs
        row = obs[0] if len(obs) == 1 else obs[np.abs(obs[:, OBS["frame"]] - index).argmin()]
        return row[OBS["loc"]], row[OBS["R"]].reshape(3, 3)

    def predict(self, index: int, settings: FusionSettings) -> tuple[np.ndarray, np.ndarray]:
        """Expected (location, R) at frame ``index`` for association."""
        if self.status == "moving":
            pose = self.moving_pose(index, settings)
            if pose is not None:
                return pose[0], pose[1]
        return self.location, self.R
