"""A simulated single-frame monocular 3D detector: ground truth in, realistic detections out.

Used by the relabel benchmark and tests, where real images (and so a real network) are not
available. The noise follows what monocular 3D detectors get wrong; every number is a field of
:class:`NoiseModel`. For a car at depth ``z`` (metres), occlusion level ``o`` (0..3), truncation
``t`` (0..1) and 2D box height ``h`` (pixels):

* **Misses**, independent per frame: it is detected with probability ``p = p_max ·
  (1 − miss_occlusion[o]) · (1 − t)^truncation_power / (1 + (z / far_half)^far_power) ·
  clip((h − min_height) / height_ramp, 0, 1)``.
* **Depth along the viewing ray** from camera 2's centre ``c``: ``X' = c + (X − c)(1 + ε)``,
  ``ε = b_track + N(0, (depth_rel_abs + depth_rel_per_m · z)²)`` (≈ 3 % at 5 m, 9 % at 40 m),
  with a persistent per-track bias ``b_track ~ N(0, track_bias²)`` that averaging cannot
  remove; a lateral error of ``lateral_px`` pixels turns the ray.
* **Viewpoint**: ``alpha`` gets N(0, σ_yaw²), σ_yaw = ``yaw_abs + yaw_per_m · z``, and is turned
  by π with probability ``p_flip`` (front/back confusion); ``rotation_y`` follows. Dimensions
  get log-normal noise ``dims_rel``, 2D box corners Gaussian noise of ``bbox_rel`` × box size.
* **False positives**: Poisson(``fp_rate``) per frame, uniform in the image at 5–60 m on the
  ground, car-sized, scoring Beta(2, 5). With ``fp_repeat`` each comes back in the next frame
  with that probability at the same camera-frame place (score ±0.05): an artefact tied to the
  image, which the moving camera does not see as static in the world.
* **Scores** correlate with quality: ``sigmoid(score_bias − score_depth · |ε_frame| / σ_ε −
  score_flip · flipped − score_occ · o − score_dist · z / 50 + N(0, score_noise²))``. With
  ``score_model="calibrated"`` instead ``score ~ Beta(κp, κ(1 − p))``, κ = ``score_concentration``:
  the score says how likely the car was found, nothing about the estimate's error. Every score
  is then times ``score_factor`` (≤ 1: a detector whose scores run lower).
* **Uncertainties** (``predict_sigma``): ``sigma_depth = σ_ε · z``, ``sigma_alpha = σ_yaw``, each
  times a log-normal factor (``sigma_noise``); a flipped alpha gets π/2 half of the time.
* **Long miss runs**: a car of occlusion ``o`` not already hidden starts a hidden run with
  probability ``hide_start[o]`` per frame, lasting a uniform draw from ``hide_frames`` frames
  (:meth:`SimulatedDetector.detect` calls), undetected throughout.
* **Per-car heading bias**: a persistent ``b_yaw ~ N(0, heading_bias²)`` on each car's alpha.

:class:`TrajectoryNoise` perturbs the camera poses instead (a scale error, a heading drift per
100 m); :class:`mapping.benchmark.decoys.Decoys` adds static non-cars that
:meth:`SimulatedDetector.detect_decoys` reads as cars; :func:`drive_detections` runs a drive.
:data:`NOISE_MODELS` names the benchmark's models (``--noise``): "default", then "harsh" through
"decoys", each the default with one documented change, and "bursty", another detector altogether
(:mod:`mapping.benchmark.bursty_detector`). Everything is seeded; with the optional features off
the default model draws exactly the numbers it always drew.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping.benchmark.bursty_detector import BurstyModel
from mapping.benchmark.decoys import Decoys
from mapping.contracts.detections import Detection, seen_box
from mapping.geometry.boxes import box_corners, clip_boxes, float3, float4, project_boxes
from mapping.geometry.camera import Camera
from mapping.geometry.reprojection import truncation
from mapping.geometry.transforms import rot_y, wrap_angle

__all__ = [
    "CALIBRATED",
    "HARSH",
    "HEADING_BIAS",
    "LOW_SCORES",
    "NOISE_MODELS",
    "OCCLUSION_RUNS",
    "TRAJECTORY",
    "NamedNoise",
    "NoiseModel",
    "SimulatedDetector",
    "TrajectoryNoise",
    "drive_detections",
]


@dataclass(frozen=True)
class NoiseModel:
    """Parameters of the simulated detector (see the module docstring)."""

    p_max: float = 0.93  # detection probability of an easy car
    miss_occlusion: tuple[float, float, float, float] = (0.0, 0.15, 0.45, 0.8)  # by occlusion level
    truncation_power: float = 1.5  # (1 − t)^power
    far_half: float = 55.0  # metres at which distance halves the detection probability
    far_power: float = 4.0  # sharpness of the distance fall-off
    min_height: float = 12.0  # pixels: no detections below
    height_ramp: float = 15.0  # pixels over which the probability ramps up above min_height
    depth_rel_abs: float = 0.025  # relative depth σ at 0 m
    depth_rel_per_m: float = 0.0016  # growth of the relative depth σ per metre
    track_bias: float = 0.015  # σ of the persistent per-track relative depth bias
    lateral_px: float = 1.5  # σ of the lateral (ray-turning) error, pixels
    yaw_abs: float = 0.08  # radians: alpha σ at 0 m
    yaw_per_m: float = 0.003  # radians per metre
    p_flip: float = 0.08  # probability of a 180° alpha flip
    dims_rel: float = 0.06  # σ of log dimension noise
    bbox_rel: float = 0.03  # σ of 2D box corner noise, fraction of box size
    fp_rate: float = 0.3  # mean false positives per frame
    fp_repeat: float = 0.0  # probability that a false positive repeats in the next frame
    score_bias: float = 2.2  # score logit of a perfect, near, unoccluded detection
    score_depth: float = 0.6  # logit penalty per σ of depth error
    score_flip: float = 1.0  # logit penalty of a flipped alpha
    score_occ: float = 0.5  # logit penalty per occlusion level
    score_dist: float = 0.8  # logit penalty per 50 m
    score_noise: float = 0.6  # σ of logit noise
    predict_sigma: bool = True  # emit sigma_depth / sigma_alpha
    sigma_noise: float = 0.3  # σ of the log-normal factor on the emitted σ's
    score_model: str = "quality"  # "quality" (the logit above) or "calibrated" (score ≈ p)
    score_concentration: float = 15.0  # calibrated: κ of the Beta(κp, κ(1 − p)) score
    hide_start: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # by occlusion level
    hide_frames: tuple[int, int] = (10, 40)  # frames a hidden run lasts (inclusive range)
    heading_bias: float = 0.0  # radians: σ of the persistent per-car alpha bias
    score_factor: float = 1.0  # every emitted score times this (a lower-running score scale)

    def __post_init__(self) -> None:
        if self.score_model not in ("quality", "calibrated"):
            raise ValueError(
                f"score_model: expected 'quality' or 'calibrated', got {self.score_model!r}"
            )
        lo, hi = self.hide_frames
        if not 1 <= lo <= hi:
            raise ValueError(f"hide_frames: expected 1 ≤ low ≤ high, got {self.hide_frames}")
        if not 0.0 < self.score_factor <= 1.0:
            raise ValueError(f"score_factor: expected in (0, 1], got {self.score_factor}")

    def build(self, camera: Camera, seed: int) -> SimulatedDetector:
        """The detector these parameters describe, seeded."""
        return SimulatedDetector(camera, self, seed=seed)


# A harsher setting for robustness checks: 3× the false positives, most of them repeating in
# place for a few frames, 2.5× the flips, 1.5× the depth noise and noisier scores.
HARSH = NoiseModel(
    fp_rate=1.0,
    fp_repeat=0.6,
    p_flip=0.2,
    depth_rel_abs=0.0375,
    depth_rel_per_m=0.0024,
    track_bias=0.0225,
    score_noise=1.0,
)

# Scores calibrated to the detection probability, and occlusion that costs more detections:
# a partly occluded car is found about half the time (p ≈ 0.47, scores 0.3–0.6), a heavily
# occluded one a third of the time (p ≈ 0.33, low scores). Misses stay independent per frame.
CALIBRATED = NoiseModel(score_model="calibrated", miss_occlusion=(0.0, 0.5, 0.65, 0.8))

# Occlusion-driven long miss runs: a partly (heavily) occluded car starts a 10–40-frame run of
# misses with probability 0.04 (0.08) per frame.
OCCLUSION_RUNS = NoiseModel(hide_start=(0.0, 0.04, 0.08, 0.08), hide_frames=(10, 40))

# A persistent heading error per car, σ = 0.15 rad (8.6°), on top of the per-frame noise.
HEADING_BIAS = NoiseModel(heading_bias=0.15)

# Scores that run lower: the default model's times 0.6, so that its best cars score about 0.55,
# like a detector that multiplies a class probability by a centre-ness or an IoU estimate.
LOW_SCORES = NoiseModel(score_factor=0.6)


@dataclass(frozen=True)
class TrajectoryNoise:
    """A scale error and a slow heading drift of the camera trajectory (see the module docstring).

    Attributes:
        scale_error: relative scale error; the trajectory is scaled by 1 + scale_error or
            1 − scale_error (the sign drawn from the generator).
        yaw_drift_deg_per_100m: heading drift per 100 m travelled, degrees (sign drawn from the
            generator), about the world's vertical (KITTI camera y) axis.
    """

    scale_error: float = 0.03
    yaw_drift_deg_per_100m: float = 1.0

    def apply(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The perturbed trajectory.

        Args:
            T_world_cam: (N, 4, 4) camera poses, in driving order.
            rng: the generator the signs are drawn from.

        Returns:
            (N, 4, 4) rigid poses: the first one unchanged; each step between consecutive
            positions scaled by ``1 ± scale_error`` and turned by the drift accumulated so far;
            each orientation turned by the same drift.
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T_world_cam: expected shape (N, 4, 4), got {T.shape}")
        scale = 1.0 + self.scale_error * float(rng.choice([-1.0, 1.0]))
        rate = math.radians(self.yaw_drift_deg_per_100m) / 100.0 * float(rng.choice([-1.0, 1.0]))
        out = T.copy()
        if len(T) == 0:
            return out
        steps = np.diff(T[:, :3, 3], axis=0)  # (N − 1, 3)
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(steps, axis=1))])
        R_drift = rot_y(rate * travelled)  # (N, 3, 3): the drift accumulated at each pose
        turned = np.einsum("nij,nj->ni", R_drift[1:], scale * steps)
        out[1:, :3, 3] = T[0, :3, 3] + np.cumsum(turned, axis=0)
        out[:, :3, :3] = R_drift @ T[:, :3, :3]
        return out


@dataclass(frozen=True)
class NamedNoise:
    """One noise model of the benchmark: the detector's (this module's, or the independent
    :mod:`mapping.benchmark.bursty_detector`) and, optionally, the trajectory's and world-fixed decoys
    (:mod:`mapping.benchmark.decoys`, this module's detector only)."""

    detector: NoiseModel | BurstyModel
    trajectory: TrajectoryNoise | None = None
    help: str = ""
    decoys: Decoys | None = None


TRAJECTORY = TrajectoryNoise(scale_error=0.03, yaw_drift_deg_per_100m=1.0)

NOISE_MODELS: dict[str, NamedNoise] = {
    "default": NamedNoise(NoiseModel(), None, "the documented default model"),
    "harsh": NamedNoise(HARSH, None, "3x false positives, repeating in place; 2.5x flips"),
    "calibrated": NamedNoise(CALIBRATED, None, "score ~ detection probability; costly occlusion"),
    "occlusion-runs": NamedNoise(
        OCCLUSION_RUNS, None, "occluded cars missed 10-40 frames in a row"
    ),
    "trajectory": NamedNoise(NoiseModel(), TRAJECTORY, "poses with ±3 % scale and 1°/100 m drift"),
    "heading-bias": NamedNoise(HEADING_BIAS, None, "a persistent heading error per car, σ 8.6°"),
    "low-scores": NamedNoise(LOW_SCORES, None, "every score x0.6 (best cars about 0.55)"),
    "decoys": NamedNoise(
        NoiseModel(),
        None,
        "static non-cars read as cars (one per 40 m, 0.6x as often and as "
        "confident as a car there)",
        Decoys(),
    ),
    "bursty": NamedNoise(
        BurstyModel(),
        None,
        "an independently built detector (mapping.benchmark.bursty_detector): misses in runs, "
        "heavy-tailed depth, scores from visibility, mean car sizes, duplicates",
    ),
}


def drive_detections(
    camera: Camera,
    T_world_cam: np.ndarray,
    ground_truth: dict[int, list[Detection]],
    noise: NamedNoise,
    seed: int,
) -> list[list[Detection]]:
    """A simulated detector's detections in every frame of a drive (the ground truth by frame
    index, KITTI tracking labels), with the noise model's decoys where it has them (placed from
    ``[seed, 2]``).

    The detector sees each car's truncation as the fraction of its projected 3D box outside
    the image (:func:`truncation_fractions`), not as the tracking label's level (0, 1, 2),
    which read as a fraction would hide every truncated car from it.
    """
    detector = noise.detector.build(camera, seed)
    decoys = noise.decoys
    if decoys is not None:
        if not isinstance(detector, SimulatedDetector):
            raise ValueError("decoys: only mapping.benchmark.simulate's detector reads decoys")
        placed = decoys.place(T_world_cam, np.random.default_rng([seed, 2]))
    out = []
    for k, T in enumerate(T_world_cam):
        detections = detector.detect(truncation_fractions(camera, ground_truth.get(k, [])))
        if decoys is not None:
            seen = decoys.in_view(camera, T, placed)
            assert isinstance(detector, SimulatedDetector)  # checked above
            detections += detector.detect_decoys(seen, decoys.rate, decoys.score)
        out.append(detections)
    return out


def truncation_fractions(camera: Camera, cars: Sequence[Detection]) -> list[Detection]:
    """``cars`` with ``truncated`` the fraction of each one's projected 3D box outside the image
    (:func:`mapping.geometry.reprojection.truncation`: 1 − clipped / unclipped area, after the
    near-plane cut), as map labels measure it; DontCare regions and boxes behind the camera
    keep theirs."""
    boxes = [(i, d) for i, d in enumerate(cars) if d.type != "DontCare" and d.depth > 0.1]
    if not boxes:
        return list(cars)
    corners = box_corners(
        np.array([d.dims for _, d in boxes]), np.array([d.location for _, d in boxes]),
        np.array([d.rotation_y for _, d in boxes]),
    )  # fmt: skip
    unclipped, valid = project_boxes(camera, corners, clip=False)
    clipped, inside = clip_boxes(camera, unclipped, valid)
    fraction = np.where(inside, truncation(np.nan_to_num(clipped), unclipped), 1.0)
    out = list(cars)
    for (i, d), t in zip(boxes, fraction.tolist(), strict=True):
        out[i] = d.with_(truncated=float(t))
    return out


@dataclass
class SimulatedDetector:
    """Turns a frame's ground truth into detections (cars only).

    Attributes:
        camera: camera 2 (projection and image size).
        noise: the noise model.
        seed: RNG seed; the same seed and call sequence give the same detections.
    """

    camera: Camera
    noise: NoiseModel = field(default_factory=NoiseModel)
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._bias: dict[int, float] = {}
        self._heading_bias: dict[int, float] = {}
        self._hidden: dict[int, int] = {}  # track → frames of its hidden run still to come
        self._repeating: list[Detection] = []

    def detect(self, ground_truth: Sequence[Detection]) -> list[Detection]:
        """Simulated detections (type "Car", with score) for one frame's ground truth."""
        self._hidden = {k: left - 1 for k, left in self._hidden.items() if left > 1}
        out = [d for g in ground_truth if g.type == "Car" for d in [self._detect_one(g)] if d]
        out += self._false_positives()
        factor = self.noise.score_factor
        if factor != 1.0:  # on what is emitted (repeating false positives keep their own)
            out = [d.with_(score=(d.score or 0.0) * factor) for d in out]
        return out

    def detect_decoys(
        self, decoys: Sequence[Detection], rate: float, score: float
    ) -> list[Detection]:
        """Objects that are not cars, read as cars (:mod:`mapping.benchmark.decoys`): each detected like a
        car at its place, ``rate`` times as often and at ``score`` times the score, with no
        ground-truth track (every label of one is a false positive). Keyed apart from the
        cars' tracks, so they keep their own persistent biases."""
        out = []
        for g in decoys:
            d = self._detect_one(g.with_(track_id=-2 - int(g.track_id or 0)))
            if d is not None and self._rng.random() < rate:
                factor = score * self.noise.score_factor
                out.append(d.with_(score=(d.score or 0.0) * factor, extra={"gt_track_id": None}))
        return out

    def _p_detect(self, g: Detection) -> float:
        n = self.noise
        occ = min(max(g.occluded, 0), 3)
        p = n.p_max * (1.0 - n.miss_occlusion[occ])
        p *= (1.0 - min(max(g.truncated, 0.0), 1.0)) ** n.truncation_power
        p /= 1.0 + (max(g.depth, 0.0) / n.far_half) ** n.far_power
        return p * min(max((g.height_px - n.min_height) / n.height_ramp, 0.0), 1.0)

    def _hides(self, g: Detection, key: int) -> bool:
        """Whether ``g`` is in (or starts) a hidden run this frame (see the module docstring)."""
        n = self.noise
        if key in self._hidden:
            return True
        if g.depth > 0.5 and self._rng.random() < n.hide_start[min(max(g.occluded, 0), 3)]:
            self._hidden[key] = int(self._rng.integers(n.hide_frames[0], n.hide_frames[1] + 1))
            return True
        return False

    def _detect_one(self, g: Detection) -> Detection | None:
        n, rng = self.noise, self._rng
        key = -1 if g.track_id is None else int(g.track_id)
        if any(n.hide_start) and self._hides(g, key):
            return None
        p_detect = self._p_detect(g)
        if g.depth <= 0.5 or rng.random() >= p_detect:
            return None
        z = g.depth
        if key not in self._bias:
            self._bias[key] = float(rng.normal(0.0, n.track_bias))
        sigma_rel = n.depth_rel_abs + n.depth_rel_per_m * z
        eps_frame = float(rng.normal(0.0, sigma_rel))
        eps = self._bias[key] + eps_frame
        c = self.camera.center
        X = np.asarray(g.location, dtype=np.float64)
        ray = X - c
        turn = float(rng.normal(0.0, n.lateral_px / self.camera.fx))
        ct, st = math.cos(turn), math.sin(turn)
        ray = np.array([ct * ray[0] + st * ray[2], ray[1], -st * ray[0] + ct * ray[2]])
        loc = c + ray * (1.0 + eps)
        sigma_yaw = n.yaw_abs + n.yaw_per_m * z
        flipped = rng.random() < n.p_flip
        alpha = g.alpha + rng.normal(0.0, sigma_yaw) + (math.pi if flipped else 0)
        if n.heading_bias > 0:
            if key not in self._heading_bias:
                self._heading_bias[key] = float(rng.normal(0.0, n.heading_bias))
            alpha += self._heading_bias[key]
        alpha = float(wrap_angle(alpha))
        rotation_y = float(wrap_angle(alpha + math.atan2(loc[0], loc[2])))
        dims = float3(d * math.exp(rng.normal(0.0, n.dims_rel)) for d in g.dims)
        x1, y1, x2, y2 = g.bbox
        jitter = rng.normal(0.0, n.bbox_rel, 4) * np.array([x2 - x1, y2 - y1] * 2)
        bbox = np.array(g.bbox) + jitter
        bbox[[0, 2]] = np.clip(np.sort(bbox[[0, 2]]), 0, self.camera.width - 1)
        bbox[[1, 3]] = np.clip(np.sort(bbox[[1, 3]]), 0, self.camera.height - 1)
        if n.score_model == "calibrated":
            k = n.score_concentration
            p = min(max(p_detect, 1e-3), 1.0 - 1e-3)  # Beta needs both shapes > 0
            score = float(rng.beta(k * p, k * (1.0 - p)))
        else:
            logit = (
                n.score_bias
                - n.score_depth * abs(eps_frame) / sigma_rel
                - n.score_flip * flipped
                - n.score_occ * max(g.occluded, 0)
                - n.score_dist * z / 50.0
                + rng.normal(0.0, n.score_noise)
            )
            score = 1.0 / (1.0 + math.exp(-logit))
        sigma_depth = sigma_alpha = None
        if n.predict_sigma:
            sigma_depth = float(sigma_rel * z * math.exp(rng.normal(0.0, n.sigma_noise)))
            sigma_alpha = float(sigma_yaw * math.exp(rng.normal(0.0, n.sigma_noise)))
            if flipped and rng.random() < 0.5:
                sigma_alpha = math.pi / 2
        return Detection(
            type="Car",
            truncated=g.truncated,
            occluded=max(g.occluded, 0),
            alpha=alpha,
            bbox=float4(bbox),
            dims=dims,
            location=float3(loc),
            rotation_y=rotation_y,
            score=float(score),
            sigma_depth=sigma_depth,
            sigma_alpha=sigma_alpha,
            extra={"gt_track_id": g.track_id},
        )

    def _false_positives(self) -> list[Detection]:
        n, rng, cam = self.noise, self._rng, self.camera
        out = []
        for d in self._repeating:
            if rng.random() < n.fp_repeat:
                x1, y1, x2, y2 = d.bbox
                jitter = rng.normal(0.0, n.bbox_rel, 4) * np.array([x2 - x1, y2 - y1] * 2)
                box = np.array(d.bbox) + jitter
                box[[0, 2]] = np.clip(np.sort(box[[0, 2]]), 0, cam.width - 1)
                box[[1, 3]] = np.clip(np.sort(box[[1, 3]]), 0, cam.height - 1)
                score = float(np.clip((d.score or 0.0) + rng.uniform(-0.05, 0.05), 0.0, 1.0))
                out.append(d.with_(bbox=float4(box), score=score))
        for _ in range(rng.poisson(n.fp_rate)):
            z = float(rng.uniform(5.0, 60.0))
            u = float(rng.uniform(0.1, 0.9) * cam.width)
            x = (u - cam.K[0, 2]) * z / cam.fx
            dims = (
                float(rng.uniform(1.4, 1.7)),
                float(rng.uniform(1.5, 1.8)),
                float(rng.uniform(3.5, 4.5)),
            )
            ry = float(rng.uniform(-math.pi, math.pi))
            fp = seen_box(cam, dims, (x, 1.65, z), ry, extra={"gt_track_id": None})
            if fp is None:
                continue
            out.append(
                fp.with_(
                    score=float(rng.beta(2.0, 5.0)),
                    sigma_depth=0.1 * z if n.predict_sigma else None,
                    sigma_alpha=0.5 if n.predict_sigma else None,
                )
            )
        self._repeating = out if n.fp_repeat > 0 else []
        return out
