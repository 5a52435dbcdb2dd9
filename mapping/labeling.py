"""The labels of one frame from the map's landmarks, in named steps.

:meth:`FrameLabeler.labels` runs, for the landmarks near the frame's camera:

1. **candidates** — landmarks that may label at all: a young one (fewer than
   ``min_observations`` inlier observations) or a confirmed one (one inlier observation
   scoring at least ``confirm_score``);
2. **support** — whether the landmark's observations support a label in this frame, and as
   what: its own detection there (a young landmark), its static pose, or its motion;
3. **pose** — where the label stands (world frame) and whether its heading is vouched for;
4. **visibility** — projected into the frame: in view, not hidden behind nearer landmarks,
   not truncated too much, and overlapping its own detected 2D box where it was observed;
5. **emit** — confidence, duplicate suppression and the KITTI records.

Support, in detail:

* A young landmark only labels the frames of its own detections scoring at least
  ``passthrough_score``, or ``passthrough_backed_score`` where such a detection agrees with
  another inlier observation, with those detections: the map never labels less than
  single-frame self-annotation does.
* A confirmed landmark labels at its static fused pose only when motion is ruled out (the
  |v| + 2σ bound of its constant-velocity fit, times the frames between the label and the
  observations' mean frame, within ``static_drift_*``) and observations that agree with that
  pose lie within ``frame_window`` frames on both sides with at most ``bridge_frames``
  unobserved frames between them, a run of misses at least ``hole_probability`` likely at the
  landmark's detection rate (or, before the first or after the last observation, within
  ``extrapolate_frames``); otherwise like a moving object (below).
* Moving objects (see :func:`mapping.fusion.motion_test`) never become static landmarks. With
  ``moving_policy="track"`` they — and landmarks whose motion is neither detected nor ruled
  out — are labelled only in frames within ``moving_max_gap`` of one of their observations,
  at the position of a local constant-velocity fit (the ``moving_window`` observed frames
  either side), with their heading from the same local observations and their dimensions
  from all of them; with ``"drop"`` they are not labelled at all. With ``motion_heading``, a
  moving object faster than ``motion_heading_min_ratio`` × the camera heads where it travels
  (:func:`mapping.fusion.heading_from_motion`: along the local fit, or the whole track's,
  where that direction is known to ``motion_heading_sigma_deg``; else only turned by π when
  its travel runs significantly backwards along its heading).

A label's heading is vouched for where it is the direction of travel (above: a precise one; a
turn by π alone leaves the detector's axis), or, with ``appearance_heading_views`` > 0, where
that many inlier observations agree on it. Elsewhere the label's ``alpha`` is
:data:`mapping.detections.UNKNOWN_ALPHA` (its ``rotation_y`` stays, as an estimate). A
heading read from appearance is the detector's own reading of the car, and its errors are per
car (a parked car seen from similar angles is read the same wrong way in most frames), so
fusing views does not remove them and fine-tuning on them teaches the network its own bias.

With a depth scale other than 1 (:mod:`mapping.depth_scale`), labels are at the corrected
distance, with the fused size.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping import reprojection as reproj
from mapping.depth_scale import rescaled
from mapping.detections import UNKNOWN_ALPHA, Detection
from mapping.geometry import Camera, alpha_from_rotation_y, paired_iou, transform_points
from mapping.landmark import OBS, FusionSettings, Landmark
from mapping.map_config import MapConfig
from mapping.map_state import FrameLog

__all__ = ["FrameLabeler"]


@dataclass
class _Candidate:
    """A landmark that may label the frame, at the pose it would label it with."""

    landmark: Landmark
    location_world: np.ndarray  # (3,) bottom centre
    R_world_obj: np.ndarray  # (3, 3)
    gap: int  # frames to the nearest observation
    vouched: bool  # the heading is vouched for


@dataclass
class _Shown:
    """The candidates shown in one frame (arrays over the K shown ones)."""

    projection: reproj.ProjectedBoxes  # of all candidates
    index: np.ndarray  # (K,) int: which candidates
    boxes: np.ndarray  # (K, 4) 2D boxes clipped to the image, pixels
    coverage: np.ndarray  # (K,) fraction covered by nearer candidates
    truncation: np.ndarray  # (K,) KITTI truncated


class FrameLabeler:
    """Labels of a map's frames (see the module docstring for the steps).

    Args:
        camera: camera 2 and its image size.
        config: the map's settings.
        settings: the landmarks' fusion settings (from the same config).
        frames: the map's frames (their poses, and which indices have been added).
    """

    def __init__(
        self, camera: Camera, config: MapConfig, settings: FusionSettings, frames: FrameLog
    ):
        self.camera = camera
        self.config = config
        self.settings = settings
        self.frames = frames

    def labels(
        self, index: int, nearby: Sequence[Landmark], scale: float, revision: int
    ) -> list[Detection]:
        """The labels of added frame ``index``, nearest first.

        Args:
            index: an added frame.
            nearby: the landmarks that can take part in it, in the map's order.
            scale: the detector's depth scale on the drive (1.0: none).
            revision: the map revision the labels are computed at.
        """
        T_world_cam = self.frames.pose(index)
        cam_world = transform_points(T_world_cam, self.camera.center)
        candidates = []
        for lm in self._candidates(nearby):
            support = self._support(lm, index)
            if support is not None:
                candidate = self._pose(lm, index, *support, cam_world, scale)
                if candidate is not None:
                    candidates.append(candidate)
        if not candidates:
            return []
        shown = self._visibility(index, T_world_cam, candidates)
        if shown is None:
            return []
        return self._emit(candidates, shown, scale, revision)

    # ------------------------------------------------------------------ steps

    def _candidates(self, nearby: Sequence[Landmark]) -> list[Landmark]:
        """Young landmarks (their own detections may pass through) and confirmed ones."""
        c = self.config
        return [
            lm for lm in nearby
            if lm.n_inliers < c.min_observations or lm.best_score >= c.confirm_score
        ]  # fmt: skip

    def _support(self, lm: Landmark, index: int) -> tuple[str, int] | None:
        """(what supports a label of ``lm`` in frame ``index``, gap), None: nothing does.

        "own": a young landmark's confident detection there; "static": the static pose,
        motion ruled out and observations on both sides (:meth:`_static_support`); "moving":
        the local motion fit, next to observations.
        """
        c = self.config
        if lm.n_inliers < c.min_observations:
            # Too young to fuse: a confident detection is still a label in its own frame,
            # so the map never labels less than single-frame self-annotation does; so is a
            # less confident one that agrees with a second observation.
            row = lm.observation(index)
            floor = c.passthrough_score
            backed = c.passthrough_backed_score
            if (
                backed is not None
                and lm.n_inliers >= 2
                and index in lm.agreeing_frames(self.settings)
            ):
                floor = min(floor, backed)
            return ("own", 0) if row is not None and row[OBS["score"]] >= floor else None
        gap = lm.gap_to(index)
        if lm.status != "moving" and self._motion_ruled_out(lm, index, gap):
            return ("static", gap) if self._static_support(lm, index, gap) else None
        # Moving, or motion not ruled out: only where observations support it.
        if c.moving_policy == "drop" and lm.status == "moving":
            return None
        if gap > c.moving_max_gap or not lm.spans(index):
            return None
        return "moving", gap

    def _pose(
        self, lm: Landmark, index: int, support: str, gap: int, cam_world: np.ndarray,
        scale: float,
    ) -> _Candidate | None:  # fmt: skip
        """The pose ``lm`` labels frame ``index`` with, under ``support``."""
        if support == "own":
            row = lm.observation(index)
            location = rescaled(row[OBS["loc"]], cam_world, scale)
            return _Candidate(lm, location, row[OBS["R"]].reshape(3, 3), 0, self._vouched(False, 1))
        if support == "static":
            location = lm.location
            if scale != 1.0:
                location = rescaled(location, lm.fused_origin(self.settings), scale)
            return _Candidate(lm, location, lm.R, gap, self._vouched(False, lm.n_inliers))
        pose = lm.moving_pose(index, self.settings)
        if pose is None:
            return None
        location, R, driven = pose
        location = rescaled(location, cam_world, scale)
        return _Candidate(lm, location, R, gap, self._vouched(driven, lm.n_inliers))

    def _visibility(
        self, index: int, T_world_cam: np.ndarray, candidates: list[_Candidate]
    ) -> _Shown | None:
        """The candidates shown in the frame (None: none in view)."""
        c = self.config
        proj = reproj.project_landmarks(
            self.camera,
            T_world_cam,
            np.array([x.location_world for x in candidates]),
            np.array([x.R_world_obj for x in candidates]),
            np.array([x.landmark.dims for x in candidates]),
            c.min_depth,
        )
        vis = np.flatnonzero(proj.visible)
        if vis.size == 0:
            return None
        boxes = proj.boxes[vis]
        coverage = reproj.occlusion_coverage(boxes, proj.depth[vis])
        trunc = reproj.truncation(boxes, proj.boxes_unclipped[vis])
        shown = (coverage < c.hide_coverage) & (trunc <= c.max_truncated)
        # Where the landmark was observed, its label must agree with what was seen there: a
        # fused pose that misses its own detection's 2D box is wrong in this frame (most often
        # a slowly moving car that passed for a static one).
        own = np.full_like(boxes, np.nan)
        for k, i in enumerate(vis):
            box = candidates[i].landmark.observed_box(index) if candidates[i].gap == 0 else None
            if box is not None:
                own[k] = box
        checked = np.isfinite(own[:, 0])
        if checked.any():
            shown[checked] &= paired_iou(boxes[checked], own[checked]) >= c.observed_iou
        return _Shown(proj, vis[shown], boxes[shown], coverage[shown], trunc[shown])

    def _emit(
        self, candidates: list[_Candidate], shown: _Shown, scale: float, revision: int
    ) -> list[Detection]:
        """The KITTI records of the shown candidates, duplicates suppressed, nearest first."""
        c = self.config
        proj, vis, boxes, coverage, trunc = (
            shown.projection, shown.index, shown.boxes, shown.coverage, shown.truncation
        )  # fmt: skip
        lms = [candidates[i].landmark for i in vis]
        conf = reproj.label_confidence(
            np.array([lm.quality for lm in lms]),
            np.array([lm.n_inliers for lm in lms]),
            np.array([lm.agreement for lm in lms]),
            np.array([candidates[i].gap for i in vis]),
            c.frame_window,
        )
        keep = reproj.suppress_duplicates(boxes, conf, c.nms_iou)
        occl = reproj.occlusion_level(coverage)
        labels = []
        for k in np.flatnonzero(keep):
            i, lm = vis[k], lms[k]
            loc = proj.location_cam[i]
            ry = float(proj.rotation_y[i])
            vouched = candidates[i].vouched
            alpha = float(alpha_from_rotation_y(ry, loc[0], loc[2])) if vouched else UNKNOWN_ALPHA
            labels.append(
                Detection(
                    type=lm.type,
                    truncated=float(trunc[k]),
                    occluded=int(occl[k]),
                    alpha=alpha,
                    bbox=tuple(float(v) for v in boxes[k]),
                    dims=tuple(float(v) for v in lm.dims),
                    location=tuple(float(v) for v in loc),
                    rotation_y=ry,
                    score=float(conf[k]),
                    track_id=lm.id,
                    extra={
                        "landmark_id": lm.id,
                        "revision": revision,
                        "n_obs": lm.n_obs,
                        "n_inliers": lm.n_inliers,
                        "status": lm.status,
                        "gap": int(candidates[i].gap),
                        "heading_vouched": bool(vouched),
                        "coverage": float(coverage[k]),
                        "depth_scale": scale,
                    },
                )
            )
        labels.sort(key=lambda d: d.location[2])
        return labels

    # ------------------------------------------------------------------ support policy

    def _vouched(self, driven: bool, views: int) -> bool:
        """Whether a label's heading is vouched for: set by the direction of travel, or read
        from appearance in at least ``appearance_heading_views`` (> 0) inlier views."""
        need = self.config.appearance_heading_views
        return driven or (need > 0 and views >= need)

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
        drift = c.static_drift_abs + c.static_drift_rel * lm.mean_depth
        return lm.speed_bound * horizon <= drift

    def _static_support(self, lm: Landmark, index: int, gap: int) -> bool:
        """Whether observations support labelling static landmark ``lm`` at its fused pose.

        An observation "agrees" when the fused position would keep it as an inlier: its
        normalised residual (the fusion's ray-anisotropic noise model, see
        :mod:`mapping.fusion`) is at most ``outlier_threshold``. Then:

        * an observed frame (``gap == 0``) needs its own observation to agree;
        * an unobserved frame inside the observed span needs agreeing observations on BOTH
          sides within ``frame_window`` frames that leave at most ``bridge_frames``
          unobserved frames between them (the object was there before and after:
          interpolation); a frame before the first or after the last observation needs an
          agreeing observation within ``extrapolate_frames`` frames;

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
        i = int(np.searchsorted(agree, index))
        if gap == 0:
            return bool(i < len(agree) and agree[i] == index)
        # Nearest agreeing observation on each side (within frame_window).
        b = float(index - agree[i - 1]) if i > 0 else math.inf
        j = i + 1 if i < len(agree) and agree[i] == index else i
        a = float(agree[j] - index) if j < len(agree) else math.inf
        b = b if b <= c.frame_window else math.inf
        a = a if a <= c.frame_window else math.inf
        # The observations the label leans on must also agree with the fused pose in 2D.
        for leaned_on, distance in ((index - b, b), (index + a, a)):
            if math.isfinite(distance) and not self._box_agrees(lm, leaned_on):
                return False
        if frames[0] < index < frames[-1]:
            # Inside the observed span: interpolation only. A hole longer than
            # ``bridge_frames`` is evidence against the landmark there (a car standing there
            # would have been seen again); most often it is two cars that passed the same
            # place at different times.
            if not (math.isfinite(a) and math.isfinite(b)):  # both within frame_window
                return False
            hole = self.frames.added_between(index - int(b) + 1, index + int(a) - 1)
            if hole > c.bridge_frames:
                return False
            # A hole is also too long when the landmark's own detection rate over its span
            # makes missing it that many times in a row improbable.
            span = self.frames.added_between(int(frames[0]), int(frames[-1]))
            rate = min(len(frames) / max(span, 1), 1.0)
            return (1.0 - rate) ** hole >= c.hole_probability
        return min(a, b) <= c.extrapolate_frames

    def _box_agrees(self, lm: Landmark, frame: float) -> bool:
        """Whether the static pose of ``lm``, seen from observed ``frame``, overlaps the 2D
        box observed there by at least ``observed_iou`` (True when no box is stored)."""
        frame = int(frame)
        key = ("box_agrees", frame, self.config.observed_iou)
        if key not in lm.derived:
            own = lm.observed_box(frame)
            if own is None or frame not in self.frames:
                lm.derived[key] = True
            else:
                proj = reproj.project_landmarks(
                    self.camera, self.frames.pose(frame), lm.location[None], lm.R[None],
                    lm.dims[None], self.config.min_depth, unclipped=False,
                )  # fmt: skip
                iou = paired_iou(proj.boxes, own[None])[0] if proj.visible[0] else 0.0
                lm.derived[key] = bool(iou >= self.config.observed_iou)
        return lm.derived[key]
