"""Support: whether a landmark's observations support a label in a frame, and as what.

:class:`LabelSupport` is the support step of :class:`mapping.labels.labeling.FrameLabeler`: for a
landmark and an added frame it answers "own" (its own detection there), "static" (its fused
pose) or "moving" (its local motion fit), with the frames to its nearest observation, or
nothing. The rules:

* A young landmark only labels the frames of its own detections scoring at least
  ``passthrough_score`` (``passthrough_backed_score`` where another inlier observation agrees):
  the map never labels less than single-frame self-annotation does. Both scores, like
  ``confirm_score``, follow the drive's score scale (:mod:`mapping.labels.score_scale`).
* An established landmark labels a frame only where the run of its observations around the
  frame is confirmed (:mod:`mapping.labels.confirmation`).
* A confirmed landmark labels at its static fused pose only when motion is ruled out (the
  |v| + 2σ bound of its constant-velocity fit, times the frames between the label and the
  observations' mean frame, within ``static_drift_*``) and observations that agree with that
  pose lie within ``frame_window`` frames on both sides with at most ``bridge_frames``
  unobserved frames between them, a run of misses at least ``hole_probability`` likely at the
  landmark's detection rate (or, before the first or after the last observation, within
  ``extrapolate_frames``); otherwise like a moving object.
* Moving objects (:func:`mapping.map.motion.motion_test`) never become static landmarks. With
  ``motion.policy="track"`` they, and landmarks whose motion is neither detected nor ruled
  out, are labelled at a local constant-velocity fit (``motion.window`` observed frames either
  side; heading from the same observations, dimensions from all of them): inside their
  observed span within ``motion.max_gap`` of an observation or, with ``motion.fit_bridging``,
  farther while the fit's position uncertainty (|σ_v| × frames to the nearest observation)
  stays within ``static_drift_*``; with ``motion.fit_extrapolation``, past their first or last
  observation while that bound holds, up to ``labels.extrapolate_frames``. With ``"drop"``
  they are not labelled. With ``motion.heading``, one faster than ``motion.heading_min_ratio``
  × the camera heads where it travels (:func:`mapping.map.motion.heading_from_motion`).

**Existence labels** (``existence.enabled``, opt-in): the map's evidence
(:mod:`mapping.labels.existence`) replaces the score and frame-count thresholds. A landmark is a
candidate when its existence reaches ``existence.threshold`` (or while young, labelling its own
detections whatever their score). An unobserved frame is bridged by visibility, not frame
count (:meth:`LabelSupport._evidence_support`): the landmark in view, its motion bounded, and
the misses explained (the geometric mean of P(miss | real) at least ``bridge_miss_probability``).
A label's confidence is its existence times that mean; a bridged label that a label observed in
the frame overlaps (IoU ≥ ``CONTRADICTION_IOU``, same depth) is dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mapping.geometry import reprojection as reproj
from mapping.geometry.boxes import iou_2d, paired_iou
from mapping.geometry.camera import Camera
from mapping.labels import confirmation
from mapping.labels.estimate_cache import EstimateCache
from mapping.labels.existence import ExistenceView
from mapping.labels.frame_context import FrameContext
from mapping.map.config import MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog

__all__ = ["CONTRADICTION_IOU", "REFUSALS", "LabelSupport", "contradicted"]

CONTRADICTION_IOU = 0.3  # existence labels: an observed label this close contradicts a bridged one

# Why the support step refuses a landmark a frame (:meth:`LabelSupport.support`), worded for
# people: the relabel benchmark counts its missed cars by them.
YOUNG = "young: no own detection there at passthrough_score"
UNCONFIRMED = "unconfirmed: no detection at confirm_score in its run"
NOT_EXISTING = "existence below existence.threshold"
DISAGREES = "its detection there disagrees with its pose"
HOLE = "static: missed too long between agreeing observations"
BEYOND_SPAN = "before its first or after its last observation"
OUTSIDE_SPAN = "motion not ruled out: outside its observed span"
FAR_FROM_OBSERVATIONS = "motion not ruled out: too far from its observations"
MISSES_UNEXPLAINED = "existence: misses around the frame not explained"
DROPPED_MOVING = "moving, and motion.policy is drop"
REFUSALS = (
    YOUNG, UNCONFIRMED, NOT_EXISTING, DISAGREES, HOLE, BEYOND_SPAN, OUTSIDE_SPAN,
    FAR_FROM_OBSERVATIONS, MISSES_UNEXPLAINED, DROPPED_MOVING,
)  # fmt: skip

Support = tuple[str, int, float]  # (what supports the label, gap, evidence)


@dataclass
class LabelSupport:
    """The support step (module docstring) for one map: its camera, settings and frames, as
    :class:`~mapping.labels.labeling.FrameLabeler` is given them, and the cache of what it
    derives from the landmarks' estimates."""

    camera: Camera
    config: MapConfig
    settings: FusionSettings
    frames: FrameLog
    cache: EstimateCache = field(default_factory=EstimateCache)

    def exists(self, lm: Landmark, existence: ExistenceView) -> bool:
        """Existence labels: whether ``lm``'s existence reaches ``existence.threshold``."""
        return existence.existence.get(lm.id, 0.0) >= self.config.existence.threshold

    def support(self, lm: Landmark, frame: FrameContext) -> Support | str:
        """(what supports a label of ``lm`` in ``frame``, gap, evidence), or why nothing
        does (one of :data:`REFUSALS`).

        "own": a young landmark's confident detection there; "static": the static pose,
        motion ruled out and observations on both sides (:meth:`_static_refusal`); "moving":
        the local motion fit, next to observations. ``evidence`` (existence labels) is how
        well the map explains the misses the label bridges (1: none bridged).
        """
        c = self.config
        index, existence, th = frame.index, frame.drive.existence, frame.thresholds
        if existence is not None and (
            lm.n_inliers >= c.labels.min_observations
            or (lm.n_inliers >= 2 and self.exists(lm, existence))
        ):
            return self._evidence_support(lm, index, existence)
        if lm.n_inliers < c.labels.min_observations:
            # Too young to fuse: a confident detection is still a label in its own frame,
            # so the map never labels less than single-frame self-annotation does; so is a
            # less confident one that agrees with a second observation.
            row = lm.observation(index)
            floor, backed = th.passthrough, th.passthrough_backed
            if (
                backed is not None
                and lm.n_inliers >= 2
                and index in lm.agreeing_frames(self.settings)
            ):
                floor = min(floor, backed)
            return ("own", 0, 1.0) if row is not None and row[OBS["score"]] >= floor else YOUNG
        if not confirmation.confirmed(
            lm, index, th.confirm, c, self.settings, self.frames.T_world_cam, self.cache,
            th.road_confirm, frame.drive.road_aligned,
        ):  # fmt: skip
            return UNCONFIRMED
        gap = lm.gap_to(index)
        if lm.status != "moving" and self._motion_ruled_out(lm, index, gap):
            refused = self._static_refusal(lm, index, gap)
            return ("static", gap, 1.0) if refused is None else refused
        # Moving, or motion not ruled out: only where observations support it.
        if c.motion.policy == "drop" and lm.status == "moving":
            return DROPPED_MOVING
        if not lm.spans(index):
            # Past the track's ends only along its local fit, as far as the fit holds, and no
            # further than a parked car's label reaches past its first or last observation.
            if (
                c.motion.fit_extrapolation
                and gap <= c.labels.extrapolate_frames
                and self._fit_holds(lm, index, gap)
            ):
                return "moving", gap, 1.0
            return OUTSIDE_SPAN
        if gap > c.motion.max_gap and not (
            c.motion.fit_bridging and self._fit_holds(lm, index, gap)
        ):
            return FAR_FROM_OBSERVATIONS
        return "moving", gap, 1.0

    def _evidence_support(
        self, lm: Landmark, index: int, existence: ExistenceView
    ) -> Support | str:
        """:meth:`_support` of a landmark of ``min_observations`` inliers, by evidence.

        It labels only where its existence reaches ``existence.threshold``. A young landmark
        (at least 2 inliers, fewer than ``min_observations``) labels its own detections,
        whatever their score, and once the motion test has run (``motion.min_observations``)
        and found no motion, bridges between agreeing observations. In an observed
        frame the observation must agree with the label (as without existence). In an
        unobserved frame the label bridges the run of misses between the nearest agreeing
        observations (or between the frame and the one observation on one side, no further
        than ``extrapolate_frames``): it is bridged when the map explains those misses — the
        geometric mean of P(miss | real) over the frames where the landmark was expected
        (:class:`mapping.labels.existence.ExistenceView`) is at least ``bridge_miss_probability``;
        before the first or after the last observation (the car may not have been there yet,
        or any more), the run's joint probability must also be at least ``hole_probability``.
        Frames where it was hidden by nearer landmarks, truncated or out of view cost nothing;
        a miss in clear view at the detector's measured P_D costs much. The label's
        ``evidence`` is that geometric mean (1 with no expected miss).

        A static landmark (motion ruled out) labels at its fused pose; a moving one (or one
        whose motion is not ruled out) at its local motion fit, as long as that fit's
        position uncertainty, |σ_v| × gap, stays within ``static_drift_abs +
        static_drift_rel · depth``.
        """
        c = self.config
        if not self.exists(lm, existence):
            return NOT_EXISTING
        gap = lm.gap_to(index)
        if lm.n_inliers < c.labels.min_observations:
            # Young: its own detections, whatever their score (the evidence vouches for it);
            # once the motion test has run and found none, the frames between agreeing ones.
            if gap == 0:
                return ("own", 0, 1.0) if lm.observation(index) is not None else YOUNG
            if lm.n_obs < c.motion.min_observations or lm.status == "moving":
                return YOUNG
        static = lm.status != "moving" and self._anchored(lm, index)
        if static:
            frames = lm.agreeing_frames(self.settings)
        else:
            if c.motion.policy == "drop" and lm.status == "moving":
                return DROPPED_MOVING
            frames = lm.observed_frames
        i = int(frames.searchsorted(index))
        if gap == 0:
            if static and not (i < len(frames) and frames[i] == index):
                return DISAGREES
            return ("static" if static else "moving"), 0, 1.0
        before = int(frames[i - 1]) if i > 0 else None
        after = int(frames[i]) if i < len(frames) else None
        if before is None and after is None:
            return DISAGREES  # no observation agrees with the fused pose
        if static:
            for leaned_on in (before, after):
                if leaned_on is not None and not self._box_agrees(lm, leaned_on):
                    return DISAGREES
        inside = before is not None and after is not None
        if before is not None and after is not None:  # inside, spelled out for the type checker
            first, last = before + 1, after - 1
        else:
            near = before if before is not None else after
            assert near is not None
            if abs(index - near) > min(c.labels.extrapolate_frames, c.existence.window):
                return BEYOND_SPAN
            first, last = (near + 1, index) if near < index else (index, near - 1)
        if not static and not self._fit_holds(lm, index, gap):
            return FAR_FROM_OBSERVATIONS
        log_p, count = existence.miss_log_probability(lm.id, first, last)
        evidence = math.exp(log_p / count) if count else 1.0
        if evidence < c.existence.bridge_miss_probability:
            return MISSES_UNEXPLAINED
        if not inside and math.exp(log_p) < c.labels.hole_probability:
            # Before the first (after the last) detection the car may simply not have been
            # there yet (any more): the whole run of misses must be probable for a real one.
            return BEYOND_SPAN
        return ("static" if static else "moving"), gap, evidence

    def _fit_holds(self, lm: Landmark, index: int, gap: int) -> bool:
        """Whether the local motion fit of ``lm`` still places it in frame ``index``, ``gap``
        frames from its nearest observation: the fit's position uncertainty there, |σ_v| ×
        gap, stays within ``static_drift_abs + static_drift_rel · depth``."""
        c = self.config.motion
        drift = c.static_drift_abs + c.static_drift_rel * lm.mean_depth
        return lm.moving_speed_sigma(index, self.settings) * gap <= drift

    def _anchored(self, lm: Landmark, index: int) -> bool:
        """Whether the motion the observations still allow (``speed_bound``, |v| + 2σ) over the
        frames from the nearest observation agreeing with the fused pose to ``index`` stays
        within ``static_drift_abs + static_drift_rel · depth``: the car was at the fused pose
        there, and cannot have left it since."""
        agree = lm.agreeing_frames(self.settings)
        if len(agree) == 0:
            return False
        c = self.config
        nearest = float(np.min(np.abs(agree - index)))
        return (
            lm.speed_bound * nearest
            <= c.motion.static_drift_abs + c.motion.static_drift_rel * lm.mean_depth
        )

    def _motion_ruled_out(self, lm: Landmark, index: int, gap: int) -> bool:
        """Whether the static pose of ``lm`` may label frame ``index``.

        The fused position stands for the object at the observations' mean frame ``t̄``. It
        may label frame ``index`` only when the motion the observations still allow over
        ``max(gap, |index − t̄|)`` frames — ``speed_bound`` (|v| + 2σ of the
        constant-velocity fit) times that — stays within ``static_drift_abs +
        static_drift_rel · depth``. Otherwise the landmark is labelled like a moving one
        (local motion fit, only next to its observations) whatever its status.
        """
        c = self.config
        horizon = max(float(gap), abs(index - lm.mean_frame))
        drift = c.motion.static_drift_abs + c.motion.static_drift_rel * lm.mean_depth
        return lm.speed_bound * horizon <= drift

    def _static_refusal(self, lm: Landmark, index: int, gap: int) -> str | None:
        """Whether observations support labelling static landmark ``lm`` at its fused pose
        (None), or why not.

        An observation "agrees" when the fused position would keep it as an inlier: its
        normalised residual (the fusion's ray-anisotropic noise model, see
        :mod:`mapping.map.fusion`) is at most ``outlier_threshold``. Then:

        * an observed frame (``gap == 0``) needs its own observation to agree;
        * an unobserved frame inside the observed span needs agreeing observations on BOTH
          sides within ``frame_window`` frames that leave at most ``bridge_frames``
          unobserved frames between them (the object was there before and after:
          interpolation); a frame before the first or after the last observation needs an
          agreeing observation within ``extrapolate_frames`` frames, or within
          ``frame_window`` while the car leaves the image (:meth:`_leaving_view`: cut by the
          border more than wherever it was found);

        The observations a label leans on (its own, or the nearest agreeing ones before and
        after) must also agree in 2D: the fused pose seen from their frame overlaps the box
        detected there by at least ``observed_iou``.

        Agreement is judged on the observations nearest in time, not on the landmark as a
        whole: a car that waited at a light and drove off, or two cars that stopped at the same
        place minutes apart, are labelled only where (and next to where) they were seen.
        """
        c = self.config
        frames = lm.observed_frames
        agree = lm.agreeing_frames(self.settings)
        i = int(agree.searchsorted(index))
        if gap == 0:
            return None if i < len(agree) and agree[i] == index else DISAGREES
        # Nearest agreeing observation on each side (within frame_window).
        b = float(index - agree[i - 1]) if i > 0 else math.inf
        j = i + 1 if i < len(agree) and agree[i] == index else i
        a = float(agree[j] - index) if j < len(agree) else math.inf
        b = b if b <= c.labels.frame_window else math.inf
        a = a if a <= c.labels.frame_window else math.inf
        # The observations the label leans on must also agree with the fused pose in 2D.
        for leaned_on, distance in ((index - b, b), (index + a, a)):
            if math.isfinite(distance) and not self._box_agrees(lm, leaned_on):
                return DISAGREES
        if frames[0] < index < frames[-1]:
            # Inside the observed span: interpolation only. A hole longer than
            # ``bridge_frames`` is evidence against the landmark there (a car standing there
            # would have been seen again); most often it is two cars that passed the same
            # place at different times.
            if not (math.isfinite(a) and math.isfinite(b)):  # both within frame_window
                return HOLE
            hole = self.frames.added_between(index - int(b) + 1, index + int(a) - 1)
            if hole > c.labels.bridge_frames:
                return HOLE
            # A hole is also too long when the landmark's own detection rate over its span
            # makes missing it that many times in a row improbable.
            span = self.frames.added_between(int(frames[0]), int(frames[-1]))
            rate = min(len(frames) / max(span, 1), 1.0)
            return None if (1.0 - rate) ** hole >= c.labels.hole_probability else HOLE
        if min(a, b) <= c.labels.extrapolate_frames:
            return None
        if math.isinf(min(a, b)):
            return BEYOND_SPAN
        # Further out only while the car leaves the image: every frame past the first
        # extrapolate_frames cuts it more than any frame the detector found it in did, so
        # the misses are the border's doing (and the label says how truncated it is).
        nearest = index - int(b) if b <= a else index + int(a)
        return None if self._leaving_view(lm, nearest, index) else BEYOND_SPAN

    def _truncation_at(self, lm: Landmark, frame: int) -> float:
        """KITTI ``truncated`` of ``lm``'s fused box seen from added ``frame`` (1: out of view)."""

        def compute() -> float:
            proj = reproj.project_landmarks(
                self.camera, self.frames.T_world_cam(frame), lm.location[None], lm.R[None],
                lm.dims[None], self.config.labels.min_depth,
            )  # fmt: skip
            if not proj.visible[0]:
                return 1.0
            assert proj.boxes_unclipped is not None
            return float(reproj.truncation(proj.boxes, proj.boxes_unclipped)[0])

        return self.cache.get(lm, ("truncation", frame), compute)

    def _leaving_view(self, lm: Landmark, nearest: int, index: int) -> bool:
        """Whether static ``lm``, last (or first) seen in ``nearest``, is cut by the image
        border in every added frame from ``extrapolate_frames`` past ``nearest`` to ``index``
        more than in any frame whose observation agrees with its fused pose: the detector,
        which found it only as far as that, was not expected to find it there."""
        agree = lm.agreeing_frames(self.settings)
        seen = self.cache.get(
            lm, ("seen_truncation",), lambda: max(self._truncation_at(lm, int(f)) for f in agree)
        )
        step = 1 if index > nearest else -1
        start = nearest + step * (self.config.labels.extrapolate_frames + 1)
        lo, hi = min(start, index), max(start, index)
        return all(self._truncation_at(lm, f) > seen for f in range(lo, hi + 1) if f in self.frames)

    def _box_agrees(self, lm: Landmark, frame: float) -> bool:
        """Whether the static pose of ``lm``, seen from observed ``frame``, overlaps the 2D
        box observed there by at least ``observed_iou`` (True when no box is stored)."""
        frame = int(frame)

        def agrees() -> bool:
            own = lm.observed_box(frame)
            if own is None or frame not in self.frames:
                return True
            proj = reproj.project_landmarks(
                self.camera, self.frames.T_world_cam(frame), lm.location[None], lm.R[None],
                lm.dims[None], self.config.labels.min_depth, unclipped=False,
            )  # fmt: skip
            iou = paired_iou(proj.boxes, own[None])[0] if proj.visible[0] else 0.0
            return bool(iou >= self.config.labels.observed_iou)

        return self.cache.get(lm, ("box_agrees", frame, self.config.labels.observed_iou), agrees)


def contradicted(gap: np.ndarray, boxes: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(K,) bool, existence labels: bridged labels (``gap`` > 0: no detection of their own
    in the frame) that a label observed in the frame (``gap`` == 0) overlaps by IoU ≥
    ``CONTRADICTION_IOU`` at about the same depth (within 2 m + 10 %): the detector found an
    object there, and not this one — most often the same car, driven off and now another
    landmark.

    Args:
        gap: (K,) frames from each shown label to its landmark's nearest observation.
        boxes: (K, 4) their 2D boxes.
        depth: (K,) their depths.
    """
    out = np.zeros(len(gap), dtype=bool)
    bridged, seen = np.flatnonzero(gap > 0), np.flatnonzero(gap == 0)
    if bridged.size == 0 or seen.size == 0:
        return out
    iou = iou_2d(boxes[bridged], boxes[seen])
    near = np.abs(depth[bridged][:, None] - depth[seen][None, :]) <= (
        2.0 + 0.1 * depth[bridged][:, None]
    )
    out[bridged] = ((iou >= CONTRADICTION_IOU) & near).any(axis=1)
    return out
