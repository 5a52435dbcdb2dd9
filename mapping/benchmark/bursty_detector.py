"""A second simulated detector, built apart from :mod:`mapping.benchmark.simulate`, for reporting only.

Every threshold of the map was chosen on :mod:`mapping.benchmark.simulate`'s detector family, on the
relabel benchmark's development sequences. This detector differs from that family in
structure, not in its settings, so that its held-out figures say how the map does on a
detector it was not tuned for. Its parameters were set once, before the map ever ran on it,
and the map's settings were never chosen on it: use it to report, not to tune.

For a ground-truth car at depth ``z`` (metres), KITTI occlusion level ``o``, truncation ``t``
and 2D box height ``h`` (pixels), its **visibility** is::

    q = VISIBLE[o] · (1 − t) · clip((h − 10) / 30, 0, 1) / (1 + (z / far)^3)

with ``VISIBLE`` = (1.0, 0.6, 0.3, 0.15), the share of a car an occlusion level leaves in view.

* **Bursty misses.** A car is found with probability ``p_max · q^q_power``, but a car missed
  in the previous frame stays missed with probability ``stay`` first: misses come in runs (a
  passing occluder, a stretch of glare), unlike :mod:`mapping.benchmark.simulate`'s independent misses.
* **Scores from visibility alone**: ``clip(score_base + score_gain · q + N(0, score_noise²))``.
  They say how visible the car is, not how good the estimate is: a well-seen car scores
  about 0.95, a partly occluded one about 0.65, a largely occluded one about 0.45.
* **Heavy-tailed depth.** The location moves along the viewing ray by a relative error
  ``b_car + depth_rel · (1 + z / 30) · T₃`` (``T₃`` Student's t with 3 degrees of freedom: now
  and then an error several times the usual one), with a persistent per-car bias
  ``b_car ~ N(0, car_bias²)``, and sideways by ``N(0, (0.05 + 0.004 z)²)`` metres.
* **Per-car front/back confusion.** A share ``car_flip`` of the cars is read back to front in
  most frames (0.7 of them), the others in 0.03; the heading also gets ``N(0, yaw_deg²)``.
* **No size estimate**: every car gets the class-mean dimensions times a 4 % log-normal factor.
* **Duplicates**: with probability ``duplicate`` a found car also gives a second, shifted box
  (sideways by σ 0.25 box widths, depth off by σ 15 %) at 0.5–0.9 of its score, with no
  ground-truth track: the double detections that a detector's non-maximum suppression lets
  through.
* **Clutter**: a Poisson number (mean ``clutter_rate``) of car-sized boxes per frame, on the
  ground at 6–50 m, scoring Beta(2, 4); they never repeat.
* It predicts no uncertainties (``sigma_depth``, ``sigma_alpha`` stay None).

Seeded like :class:`mapping.benchmark.simulate.SimulatedDetector`: the same seed and call sequence give
the same detections. Only cars (type ``"Car"``) are detected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import Detection, seen_box
from mapping.geometry.boxes import float3, float4
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import rotation_y_from_alpha, wrap_angle

__all__ = ["VISIBLE", "BurstyDetector", "BurstyModel"]

VISIBLE = (1.0, 0.6, 0.3, 0.15)  # share of a car in view, by KITTI occlusion level 0..3
MEAN_DIMS = (1.53, 1.63, 3.88)  # (h, w, l) metres: KITTI's mean car
CLUTTER_DIMS = (1.5, 1.6, 3.9)


@dataclass(frozen=True)
class BurstyModel:
    """Parameters of :class:`BurstyDetector` (see the module docstring)."""

    p_max: float = 0.95  # detection probability of a fully visible near car
    q_power: float = 0.7  # detection probability p_max · q^q_power
    far: float = 60.0  # metres at which distance halves the visibility
    stay: float = 0.5  # probability that a car missed in the last frame stays missed
    car_bias: float = 0.03  # σ of the persistent per-car relative depth error
    depth_rel: float = 0.03  # scale of the per-frame relative depth error at 0 m
    car_flip: float = 0.15  # share of the cars mostly read back to front
    yaw_deg: float = 8.0  # σ of the heading noise, degrees
    score_base: float = 0.25
    score_gain: float = 0.7
    score_noise: float = 0.08
    duplicate: float = 0.05  # probability that a found car gives a second, shifted box
    clutter_rate: float = 0.4  # mean clutter boxes per frame

    def __post_init__(self) -> None:
        for name in ("p_max", "stay", "car_flip", "duplicate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected in [0, 1], got {getattr(self, name)}")
        for name in ("q_power", "far"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")

    def build(self, camera: Camera, seed: int) -> BurstyDetector:
        """The detector these parameters describe, seeded."""
        return BurstyDetector(camera, self, seed)


class BurstyDetector:
    """Turns a frame's ground truth into detections (see the module docstring)."""

    def __init__(self, camera: Camera, model: BurstyModel | None = None, seed: int = 0):
        self.camera = camera
        self.model = model or BurstyModel()
        self._rng = np.random.default_rng(seed)
        self._missed: dict[int, bool] = {}  # track → missed in the last frame it was in
        self._bias: dict[int, float] = {}
        self._flips: dict[int, bool] = {}  # track → mostly read back to front

    def visibility(self, g: Detection) -> float:
        """``q`` of the module docstring, in [0, 1]."""
        occluded = VISIBLE[min(max(g.occluded, 0), 3)]
        size = min(max((g.height_px - 10.0) / 30.0, 0.0), 1.0)
        near = 1.0 / (1.0 + (max(g.depth, 0.0) / self.model.far) ** 3)
        return occluded * (1.0 - min(max(g.truncated, 0.0), 1.0)) * size * near

    def detect(self, ground_truth: Sequence[Detection]) -> list[Detection]:
        """Detections (type "Car", with score) for one frame's ground truth."""
        out = []
        for g in ground_truth:
            if g.type == "Car" and g.depth > 1.0:
                out += self._detect_one(g)
        return out + self._clutter()

    def _detect_one(self, g: Detection) -> list[Detection]:
        m, rng = self.model, self._rng
        key = -1 if g.track_id is None else int(g.track_id)
        q = self.visibility(g)
        if self._missed.get(key, False) and rng.random() < m.stay:
            return []
        if rng.random() >= m.p_max * q**m.q_power:
            self._missed[key] = True
            return []
        self._missed[key] = False
        if key not in self._bias:
            self._bias[key] = float(rng.normal(0.0, m.car_bias))
            self._flips[key] = bool(rng.random() < m.car_flip)
        z = g.depth
        eps = self._bias[key] + m.depth_rel * (1.0 + z / 30.0) * float(rng.standard_t(3))
        c = self.camera.center
        loc = c + (np.asarray(g.location, dtype=np.float64) - c) * (1.0 + eps)
        loc[0] += rng.normal(0.0, 0.05 + 0.004 * z)
        flipped = rng.random() < (0.7 if self._flips[key] else 0.03)
        alpha = g.alpha + rng.normal(0.0, math.radians(m.yaw_deg)) + (math.pi if flipped else 0)
        alpha = float(wrap_angle(alpha))
        dims = float3(d * math.exp(rng.normal(0.0, 0.04)) for d in MEAN_DIMS)
        box = self._jitter(np.asarray(g.bbox, dtype=np.float64))
        score = float(np.clip(m.score_base + m.score_gain * q + rng.normal(0.0, m.score_noise),
                              0.01, 0.99))  # fmt: skip
        found = self._car(loc, alpha, dims, box, score, g)
        if rng.random() >= m.duplicate:
            return [found]
        width = box[2] - box[0]
        shifted = box + rng.normal(0.0, 0.25) * width * np.array([1.0, 0.0, 1.0, 0.0])
        shifted[[0, 2]] = np.clip(shifted[[0, 2]], 0, self.camera.width - 1)
        ghost_loc = c + (loc - c) * (1.0 + rng.normal(0.0, 0.15))
        ghost_score = score * float(rng.uniform(0.5, 0.9))
        ghost = self._car(ghost_loc, alpha, dims, shifted, ghost_score, None)
        return [found, ghost]

    def _jitter(self, box: np.ndarray) -> np.ndarray:
        """``box`` with its corners moved by 4 % of its size, kept inside the image."""
        w, h = box[2] - box[0], box[3] - box[1]
        box = box + self._rng.normal(0.0, 0.04, 4) * np.array([w, h, w, h])
        box[[0, 2]] = np.clip(np.sort(box[[0, 2]]), 0, self.camera.width - 1)
        box[[1, 3]] = np.clip(np.sort(box[[1, 3]]), 0, self.camera.height - 1)
        return box

    def _car(
        self,
        loc: np.ndarray,
        alpha: float,
        dims: tuple[float, float, float],
        box: np.ndarray,
        score: float,
        g: Detection | None,
    ) -> Detection:
        return Detection(
            type="Car",
            truncated=0.0 if g is None else g.truncated,
            occluded=0 if g is None else max(g.occluded, 0),
            alpha=alpha,
            bbox=float4(box),
            dims=dims,
            location=float3(loc),
            rotation_y=float(rotation_y_from_alpha(alpha, loc[0], loc[2])),
            score=score,
            extra={"gt_track_id": None if g is None else g.track_id},
        )

    def _clutter(self) -> list[Detection]:
        rng, cam = self._rng, self.camera
        out = []
        for _ in range(rng.poisson(self.model.clutter_rate)):
            z = float(rng.uniform(6.0, 50.0))
            x = (float(rng.uniform(0.05, 0.95)) * cam.width - cam.K[0, 2]) * z / cam.fx
            ry = float(rng.uniform(-math.pi, math.pi))
            d = seen_box(cam, CLUTTER_DIMS, (x, 1.65, z), ry, extra={"gt_track_id": None})
            if d is not None:
                out.append(d.with_(score=float(rng.beta(2.0, 4.0))))
        return out
