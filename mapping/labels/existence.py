"""Landmark existence from evidence: an IPDA-style probability that a landmark is a real car.

A landmark's evidence is what the detector did in every frame where the map expected to see it
(:func:`collect_evidence`): a *hit* (detected, with its score) or a *miss* (in view, not
detected), each with its **visibility bin** there — distance, share of its 2D box covered by
nearer landmarks, truncation by the image border, all from the map's own geometry
(:func:`visibility_bins`). Frames where it is out of view, covered by more than
``hide_coverage`` or truncated by more than ``max_truncated`` are not expected: a miss there
says nothing.

**Two hypotheses**: a real object (R) or clutter (C: false detections associated into a
landmark). Its first detection started it under either (the prior π); the evidence is the
``h`` further hits and ``m`` misses. Under R the detector fires in bin ``v`` with probability
``P_D(v)``, scaled by the car's own rate ρ ~ Beta(κ_R P̄_D, κ_R (1 − P̄_D)) about the mean
``P̄_D`` of its expected frames (something the map does not hold may keep hiding it), so hits
and misses are beta-binomial; scores follow ``f_R(s | v)``. Under C another detection lands in
its gate in an expected frame with probability ``q_C = 1 − (1 − λ · 2A)(1 − r_C)``: by chance
(λ clutter per frame and pixel², A the mean box area) or as a repeated artefact (``r_C``);
scores follow ``f_C(s)``. The posterior log-odds, and the existence ``sigmoid(L)``::

    L = logit(π) + log BetaBin(h, m; κ_R P̄_D, κ_R (1 − P̄_D)) − [h log q_C + m log(1 − q_C)]
                 + mean over hits of log(f_R(s | v) / f_C(s))

A miss in poor visibility lowers ``P̄_D`` and costs little; one in clear view costs much. One
car's scores are strongly correlated from frame to frame, so together they count as one
likelihood ratio (the mean), not h independent ones.

**Calibration from the drive itself** (:func:`fit_calibration`): λ and ``f_C`` from the
landmarks that one detection started and no other joined; ``P_D(v)``, ``f_R(s | v)``, κ_R,
``r_C`` and π by EM over the mixture, starting from the landmarks with at least
``min_observations`` inliers (responsibility 0.9, the others 0.2). The M-step counts hits and
misses per bin and score histograms (``SCORE_BINS`` over [0, 1]) weighted by responsibility,
each bin shrunk towards the pooled estimate by ``prior_strength`` pseudo-counts; κ_R by
moments; ``r_C`` as the rate at which clutter-weighted landmarks were detected again. The
E-step is the log-odds above. So a detector whose score collapses under occlusion is measured
as such on the drive being labelled, not assumed.

:class:`ExistenceView` holds the result for one map revision: each landmark's existence and,
for bridging (:mod:`mapping.labels.labeling`), the probability under R of the misses between two
frames. What was tried and left out: ``bench/RESULTS.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import betaln

from mapping.geometry import reprojection as reproj
from mapping.geometry.camera import Camera
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS

if TYPE_CHECKING:  # the map's types, for annotations only (the map imports this module)
    from mapping.map.config import MapConfig
    from mapping.map.state import FrameLog

__all__ = [
    "DEPTH_EDGES",
    "N_BINS",
    "SCORE_BINS",
    "DetectorCalibration",
    "Evidence",
    "ExistenceView",
    "collect_evidence",
    "existence_view",
    "fit_calibration",
    "visibility_bins",
]

DEPTH_EDGES = (15.0, 30.0, 45.0)  # metres
COVERAGE_EDGES = (0.1, 0.4, 0.7)  # share of the box covered by nearer landmarks
TRUNCATION_EDGES = (0.1, 0.4)
N_BINS = (len(DEPTH_EDGES) + 1) * (len(COVERAGE_EDGES) + 1) * (len(TRUNCATION_EDGES) + 1)
SCORE_BINS = 10  # equal bins over [0, 1]
_EPS = 1e-4


def visibility_bins(depth: np.ndarray, coverage: np.ndarray, truncation: np.ndarray) -> np.ndarray:
    """(N,) int visibility bin in [0, N_BINS) of N views.

    Args:
        depth: (N,) metres in front of the camera.
        coverage: (N,) share of the 2D box covered by nearer landmarks, [0, 1].
        truncation: (N,) share of the box outside the image, [0, 1].
    """
    depth, coverage, truncation = (np.asarray(x, dtype=np.float64).reshape(-1)
                                   for x in (depth, coverage, truncation))  # fmt: skip
    if not len(depth) == len(coverage) == len(truncation):
        raise ValueError(
            f"visibility_bins: expected equal lengths, got {len(depth)}, {len(coverage)}, "
            f"{len(truncation)}"
        )
    d = np.searchsorted(DEPTH_EDGES, depth, side="right")
    c = np.searchsorted(COVERAGE_EDGES, coverage, side="right")
    t = np.searchsorted(TRUNCATION_EDGES, truncation, side="right")
    return ((d * (len(COVERAGE_EDGES) + 1) + c) * (len(TRUNCATION_EDGES) + 1) + t).astype(np.int64)


def _score_bins(scores: np.ndarray) -> np.ndarray:
    return np.clip((np.asarray(scores) * SCORE_BINS).astype(np.int64), 0, SCORE_BINS - 1)


@dataclass
class Evidence:
    """What the detector did where the map expected one landmark.

    Attributes:
        hit_bins: (H,) int visibility bins of the frames it was detected in.
        hit_scores: (H,) the detections' scores.
        miss_frames: (M,) int frames (ascending) it was expected in but not detected.
        miss_bins: (M,) int their visibility bins.
        box_area: mean area of its detected 2D boxes, pixels² (NaN: none stored).
    """

    hit_bins: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hit_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    miss_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    miss_bins: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    box_area: float = math.nan


@dataclass(frozen=True)
class DetectorCalibration:
    """The detector on this drive, as :func:`fit_calibration` measured it.

    Attributes:
        p_detect: (N_BINS,) P_D of a real object per visibility bin.
        score_real: (N_BINS, SCORE_BINS) score pmf of a real object's detections per bin.
        clutter_density: λ, false detections per frame and pixel² of image.
        score_clutter: (SCORE_BINS,) score pmf of clutter detections.
        prior: π, the share of landmarks that are real.
        concentration_real: κ_R of the spread of real landmarks' own detection rates.
        clutter_repeat: the rate at which clutter landmarks are detected again beyond
            chance (an artefact the detector repeats), from the landmarks EM deems clutter.
    """

    p_detect: np.ndarray
    score_real: np.ndarray
    clutter_density: float
    score_clutter: np.ndarray
    prior: float
    concentration_real: float = 10.0
    clutter_repeat: float = 0.0

    def clutter_rate(self, evidence: Evidence) -> float:
        """q_C: the probability that a false detection falls in the landmark's gate in an
        expected frame, λ × twice its mean box area (IoU ≥ 0.1 of a box that size)."""
        area = evidence.box_area if math.isfinite(evidence.box_area) else 5000.0
        chance = min(self.clutter_density * 2.0 * area, 0.5)
        return float(np.clip(1.0 - (1.0 - chance) * (1.0 - self.clutter_repeat), _EPS, 0.5))

    def expected_rate(self, evidence: Evidence) -> float:
        """P̄_D: the mean P_D over the frames the landmark was expected in."""
        bins = np.concatenate([evidence.hit_bins, evidence.miss_bins])
        return float(self.p_detect[bins].mean()) if len(bins) else float(self.p_detect.mean())

    def own_rate(self, evidence: Evidence) -> float:
        """ρ: the landmark's own detection rate, its counts shrunk to P̄_D by κ_R."""
        h, m = len(evidence.hit_bins), len(evidence.miss_bins)
        k = self.concentration_real
        return (h + k * self.expected_rate(evidence)) / (h + m + k)

    def log_odds(self, evidence: Evidence) -> float:
        """Posterior log-odds that the landmark of ``evidence`` is real."""
        hb, hs = evidence.hit_bins, _score_bins(evidence.hit_scores)
        h, m = len(hb), len(evidence.miss_bins)
        p, kr = self.expected_rate(evidence), self.concentration_real
        q = self.clutter_rate(evidence)
        # The first detection started the landmark under either hypothesis (π stands for it):
        # the evidence is what followed.
        h1 = max(h - 1, 0)
        clutter = h1 * math.log(q) + m * math.log1p(-q)
        counts = _log_beta_binomial(h1, m, kr * p, kr * (1 - p)) - clutter
        # One car's scores are strongly correlated (the same occlusion, distance and look in
        # frame after frame): together they are worth about one independent score.
        scores = np.log(self.score_real[hb, hs]) - np.log(self.score_clutter[hs])
        score = float(scores.mean()) if h else 0.0
        return math.log(self.prior / (1.0 - self.prior)) + counts + score

    def existence(self, evidence: Evidence) -> float:
        """Posterior probability that the landmark of ``evidence`` is real."""
        return _sigmoid(self.log_odds(evidence))

    def log_miss(self, evidence: Evidence) -> np.ndarray:
        """(M,) log P(miss | real) of the landmark's misses: the bin's P_D scaled by the
        landmark's own rate ρ / P̄_D (a car that something the map does not hold keeps
        hiding is missed more often than its visibility says)."""
        factor = self.own_rate(evidence) / max(self.expected_rate(evidence), _EPS)
        p = np.clip(self.p_detect[evidence.miss_bins] * factor, _EPS, 1.0 - _EPS)
        return np.log1p(-p)


def _log_beta_binomial(h: int, m: int, a: float, b: float) -> float:
    """log P(h hits, m misses in that order | rate ~ Beta(a, b))."""
    a, b = max(a, _EPS), max(b, _EPS)
    return float(betaln(a + h, b + m) - betaln(a, b))


def _concentration(h: np.ndarray, m: np.ndarray, p: np.ndarray, w: np.ndarray) -> float:
    """κ of a Beta(κp, κ(1 − p)) spread of per-landmark rates by moments: the spread of the
    observed rates h / n about p beyond the binomial one (landmarks weighted by ``w``)."""
    n = h + m
    keep = (n >= 10) & (w > 0)
    if keep.sum() < 5:
        return 10.0
    n, x, p, w = n[keep], h[keep] / n[keep], p[keep], w[keep]
    var = p * (1 - p)
    v = np.average((x - p) ** 2, weights=w)
    a = np.average(var / n, weights=w)
    b = np.average(var * (1 - 1 / n), weights=w)
    if v <= a:
        return 200.0
    return float(np.clip(b / (v - a) - 1.0, 1.0, 200.0))


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0


def fit_calibration(
    evidence: list[Evidence],
    seed_real: np.ndarray,
    n_frames: int,
    image_area: float,
    prior_strength: float = 5.0,
    iterations: int = 8,
) -> tuple[DetectorCalibration, np.ndarray]:
    """EM estimate of the detector's calibration from the map's landmarks (module docstring).

    Args:
        evidence: one :class:`Evidence` per landmark.
        seed_real: (L,) bool: the landmarks trusted before any calibration.
        n_frames: the frames the evidence comes from (> 0).
        image_area: pixels² of the image (> 0).
        prior_strength: pseudo-counts shrinking each bin to the pooled estimate (> 0).
        iterations: EM iterations (≥ 1).

    Returns:
        (calibration, (L,) existence of each landmark under it).
    """
    seed_real = np.asarray(seed_real, dtype=bool).reshape(-1)
    if len(seed_real) != len(evidence):
        raise ValueError(f"fit_calibration: expected {len(evidence)} seeds, got {len(seed_real)}")
    if prior_strength <= 0 or iterations < 1:
        raise ValueError("fit_calibration: expected prior_strength > 0 and iterations ≥ 1")
    n = len(evidence)
    # Per landmark: hits and misses per bin, score histogram per bin (sparse → dense arrays).
    hits = np.zeros((n, N_BINS))
    misses = np.zeros((n, N_BINS))
    scores = np.zeros((n, N_BINS, SCORE_BINS))
    for i, ev in enumerate(evidence):
        np.add.at(hits[i], ev.hit_bins, 1.0)
        np.add.at(misses[i], ev.miss_bins, 1.0)
        np.add.at(scores[i], (ev.hit_bins, _score_bins(ev.hit_scores)), 1.0)
    # Clutter: the landmarks a detection started and no other detection joined. Their rate per
    # frame and image area is the clutter density, their scores the clutter's.
    h, m = hits.sum(1), misses.sum(1)
    single = h <= 1
    density = (float(single.sum()) + 1.0) / (max(n_frames, 1) * max(image_area, 1.0))
    sc = scores.sum(1)[single].sum(0)
    score_clutter = (sc + 1.0) / (sc.sum() + SCORE_BINS)
    r = np.where(seed_real, 0.9, 0.2)
    calibration = None
    for _ in range(iterations):
        calibration = _m_step(hits, misses, scores, r, prior_strength, density, score_clutter)
        p = np.array([calibration.expected_rate(ev) for ev in evidence])
        calibration = dataclasses.replace(
            calibration, concentration_real=_concentration(h, m, p, r)
        )
        r = np.array([calibration.existence(ev) for ev in evidence])
    assert calibration is not None
    return calibration, r


def _m_step(
    hits: np.ndarray,
    misses: np.ndarray,
    scores: np.ndarray,
    r: np.ndarray,
    a: float,
    density: float,
    score_clutter: np.ndarray,
) -> DetectorCalibration:
    """Calibration from responsibility-weighted counts, each bin shrunk to the pooled one."""
    w = r[:, None]
    h_bin, m_bin = (w * hits).sum(0), (w * misses).sum(0)
    pooled = (h_bin.sum() + 1.0) / (h_bin.sum() + m_bin.sum() + 2.0)
    p_detect = np.clip((h_bin + a * pooled) / (h_bin + m_bin + a), _EPS, 1.0 - _EPS)
    s_bin = (r[:, None, None] * scores).sum(0)  # (N_BINS, SCORE_BINS)
    s_pooled = (s_bin.sum(0) + 1.0) / (s_bin.sum() + SCORE_BINS)
    score_real = (s_bin + a * s_pooled) / (s_bin.sum(1, keepdims=True) + a)
    prior = float(np.clip(r.mean() if len(r) else 0.5, 0.01, 0.99))
    u = 1.0 - r
    again = float((u * np.maximum(hits.sum(1) - 1.0, 0.0)).sum())
    repeat = again / (again + float((u * misses.sum(1)).sum()) + 1.0)
    return DetectorCalibration(
        p_detect, score_real, density, score_clutter, prior, clutter_repeat=repeat
    )


@dataclass
class ExistenceView:
    """Existence of a map's landmarks at one revision, and how well misses are explained.

    Attributes:
        calibration: the detector as measured on the drive.
        existence: landmark id → existence probability.
        evidence: landmark id → its :class:`Evidence`.
    """

    calibration: DetectorCalibration
    existence: dict[int, float]
    evidence: dict[int, Evidence]
    _cum: dict[int, np.ndarray] = field(default_factory=dict)

    def miss_log_probability(self, lid: int, first: int, last: int) -> tuple[float, int]:
        """(Σ log P(miss | real), how many) over the expected misses of landmark ``lid`` in
        frames [first, last]: how well a real object explains the run of misses there."""
        ev = self.evidence.get(lid)
        if ev is None or len(ev.miss_frames) == 0:
            return 0.0, 0
        cum = self._cum.get(lid)
        if cum is None:
            cum = np.concatenate([[0.0], np.cumsum(self.calibration.log_miss(ev))])
            self._cum[lid] = cum
        i = int(np.searchsorted(ev.miss_frames, first, side="left"))
        j = int(np.searchsorted(ev.miss_frames, last, side="right"))
        return float(cum[j] - cum[i]), j - i


def existence_view(
    camera: Camera,
    frames: FrameLog,
    landmarks: list[Landmark],
    settings: FusionSettings,
    config: MapConfig,
) -> ExistenceView:
    """Every landmark's existence and the detector's calibration on this drive, from the
    landmarks' evidence over the frames (``config``: the map's
    :class:`~mapping.map.config.MapConfig`; landmarks in id order)."""
    labels = config.labels
    evidence = collect_evidence(
        camera, frames, landmarks, settings,
        window=config.existence.window, min_depth=labels.min_depth,
        max_range=config.association.max_range, hide_coverage=labels.hide_coverage,
        max_truncated=labels.max_truncated,
    )  # fmt: skip
    lms = [lm for lm in landmarks if lm.id in evidence]
    seed = np.array([lm.n_inliers >= labels.min_observations for lm in lms], dtype=bool)
    calibration, r = fit_calibration(
        [evidence[lm.id] for lm in lms], seed, len(frames),
        float(camera.width * camera.height), config.existence.prior_strength,
    )  # fmt: skip
    existence = {lm.id: float(p) for lm, p in zip(lms, r, strict=True)}
    return ExistenceView(calibration, existence, evidence)


def collect_evidence(
    camera: Camera,
    frames: FrameLog,
    landmarks: Iterable[Landmark],
    settings: FusionSettings,
    *,
    window: int,
    min_depth: float,
    max_range: float,
    hide_coverage: float,
    max_truncated: float,
) -> dict[int, Evidence]:
    """The hits and expected misses of every landmark (see the module docstring).

    A landmark is expected in the added frames from ``window`` frames before its first
    observation to ``window`` after its last: a static (or tentative) one at its fused pose, a
    moving one along its local motion fit (extrapolated beyond its ends: an artefact that
    followed the camera for a few frames and vanished is missed where it would have gone). Each frame projects the landmarks
    expected there at once and measures their coverage by each other.

    Args:
        camera: camera 2.
        frames: the map's :class:`~mapping.map.state.FrameLog`.
        landmarks: the landmarks.
        settings: their fusion settings (for moving poses).
        window, min_depth, max_range, hide_coverage, max_truncated: as in
            :class:`~mapping.map.config.MapConfig`.

    Returns:
        landmark id → :class:`Evidence`.
    """
    lms = [lm for lm in landmarks if lm.n_obs]
    if not lms:
        return {}
    moving = np.array([lm.status == "moving" for lm in lms])
    first = np.array([lm.observed_frames[0] for lm in lms])
    last = np.array([lm.observed_frames[-1] for lm in lms])
    start, end = first - window, last + window
    loc = np.array([lm.location for lm in lms])
    R = np.array([lm.R for lm in lms])
    dims = np.array([lm.dims for lm in lms])
    hits: dict[int, list] = {lm.id: [] for lm in lms}
    miss: dict[int, list] = {lm.id: [] for lm in lms}
    for k in frames.indices():
        active = np.flatnonzero((start <= k) & (k <= end))
        if active.size == 0:
            continue
        loc_k, R_k = loc[active].copy(), R[active].copy()
        for j, i in enumerate(active):
            if moving[i]:
                pose = lms[i].moving_pose(k, settings)
                if pose is not None:
                    loc_k[j], R_k[j] = pose[0], pose[1]
        proj = reproj.project_landmarks(
            camera, frames.T_world_cam(k), loc_k, R_k, dims[active], min_depth
        )
        vis = np.flatnonzero(proj.visible & (proj.depth <= max_range))
        if vis.size == 0:
            continue
        coverage, trunc, expected = reproj.shown_boxes(proj, vis, hide_coverage, max_truncated)
        bins = visibility_bins(proj.depth[vis], coverage, trunc)
        for j, v in enumerate(vis):
            lm = lms[active[v]]
            row = lm.observation(k)
            if row is not None:
                hits[lm.id].append((bins[j], row[OBS["score"]]))
            elif expected[j]:
                miss[lm.id].append((k, bins[j]))
    return {lm.id: _evidence(lm, hits[lm.id], miss[lm.id]) for lm in lms}


def _evidence(lm: Landmark, hits: list, misses: list) -> Evidence:
    """One landmark's :class:`Evidence` from its (bin, score) hits and (frame, bin) misses."""
    ev = Evidence()
    box = lm.obs[:, OBS["bbox"]]
    area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    area = area[np.isfinite(area)]
    ev.box_area = float(area.mean()) if len(area) else math.nan
    if hits:
        hb, hs = zip(*hits, strict=True)
        ev.hit_bins, ev.hit_scores = np.array(hb, dtype=np.int64), np.array(hs)
    if misses:
        mf, mb = zip(*misses, strict=True)
        ev.miss_frames = np.array(mf, dtype=np.int64)
        ev.miss_bins = np.array(mb, dtype=np.int64)
    return ev
