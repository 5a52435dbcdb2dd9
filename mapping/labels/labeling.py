"""The labels of one frame from the map's landmarks, in named steps.

:meth:`FrameLabeler.labels` runs, for the landmarks near the frame's camera:

1. **candidates** — landmarks that may label at all: a young one (fewer than
   ``min_observations`` inlier observations) or one that may be confirmed (one inlier
   observation scoring at least ``confirm_score``, times the drive's score scale:
   :mod:`mapping.labels.score_scale`; or, with ``parallax_confirmation``, a parked one); the support
   step asks the run of observations around the frame to be confirmed
   (:mod:`mapping.labels.confirmation`);
2. **support** — whether the landmark's observations support a label in this frame, and as
   what: its own detection there (a young landmark), its static pose, or its motion;
3. **pose** — where the label stands (world frame) and whether its heading is vouched for;
4. **visibility** — projected into the frame: in view, not hidden behind nearer landmarks,
   not truncated too much, and overlapping its own detected 2D box where it was observed;
5. **emit** — confidence, duplicate suppression and the KITTI records.

The support step is :class:`mapping.labels.support.LabelSupport` (its rules are documented
there). Asked to (``fates``), the steps also record what became of each landmark near the
frame: labelled, or the step and rule that left it out (:data:`FATES`); the relabel benchmark
counts its missed cars by them (:mod:`mapping.benchmark.missed_cars`).

A label's heading is vouched for where it is the direction of travel (a precise one; a turn
by π alone leaves the detector's axis), or, with ``appearance_heading_views`` > 0, where that
many inlier observations agree on it, or, with ``road_heading_prior``, where a static landmark
lines up with the road (:mod:`mapping.labels.road_heading`: it then heads along the road).
Elsewhere the label's ``alpha`` is :data:`mapping.contracts.detections.UNKNOWN_ALPHA` (its
``rotation_y`` stays, as an estimate). A heading read from appearance is the detector's own
reading of the car, and its errors are per car (a parked car seen from similar angles is read
the same wrong way in most frames), so fusing views does not remove them and fine-tuning on
them teaches the network its own bias.

With a depth scale other than 1 (:mod:`mapping.labels.depth_scale`), labels are at the corrected
distance, with the fused size. With ``existence.enabled`` (opt-in) the map's evidence
(:mod:`mapping.labels.existence`) replaces the absolute score and frame-count thresholds in the
candidate and support steps (:mod:`mapping.labels.support`; a bridged label that an observed
one overlaps is dropped: :func:`mapping.labels.support.contradicted`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import UNKNOWN_ALPHA, Detection
from mapping.geometry import reprojection as reproj
from mapping.geometry.boxes import float3, float4, paired_iou
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import alpha_from_rotation_y, transform_points
from mapping.labels import confirmation
from mapping.labels.depth_scale import rescaled
from mapping.labels.drive_calibration import Calibrations
from mapping.labels.frame_context import FrameContext
from mapping.labels.score_scale import thresholds
from mapping.labels.support import (
    DISAGREES,
    NOT_EXISTING,
    REFUSALS,
    UNCONFIRMED,
    YOUNG,
    LabelSupport,
    contradicted,
)
from mapping.map.config import MapConfig
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.observations import OBS
from mapping.map.state import FrameLog

__all__ = ["FATES", "LABELLED", "NOT_IN_VIEW", "FrameLabeler"]

# What became of a landmark in a frame's labels (``FrameLabeler.labels(fates=...)``): labelled,
# one of the support step's refusals (:data:`mapping.labels.support.REFUSALS`), or one of these.
LABELLED = "labelled"
NOT_IN_VIEW = "not in view"
NO_POSE = "no motion fit there"
HIDDEN = "hidden behind nearer landmarks"
TRUNCATED = "truncated by the image border"
DUPLICATE = "suppressed: duplicate of a more confident label"
CONTRADICTED = "dropped: a detection there is another object"
FATES = (LABELLED, NOT_IN_VIEW, NO_POSE, HIDDEN, TRUNCATED, DUPLICATE, CONTRADICTED,
         *REFUSALS)  # fmt: skip


@dataclass
class _Candidate:
    """A landmark that may label the frame, at the pose it would label it with."""

    landmark: Landmark
    location_world: np.ndarray  # (3,) bottom centre
    R_world_obj: np.ndarray  # (3, 3)
    gap: int  # frames to the nearest observation
    vouched: bool  # the heading is vouched for
    evidence: float = 1.0  # existence labels: how well the map explains the misses around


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
        self._support = LabelSupport(camera, config, settings, frames)

    def context(self, index: int, revision: int, drive: Calibrations) -> FrameContext:
        """The :class:`~mapping.labels.frame_context.FrameContext` of added frame ``index``
        at ``revision``, with the drive's calibrations at that revision."""
        T_world_cam = self.frames.T_world_cam(index)
        cam_world = transform_points(T_world_cam, self.camera.center)
        th = thresholds(self.config.labels, drive.score_scale)
        return FrameContext(index, T_world_cam, cam_world, revision, drive, th)

    def labels(
        self,
        frame: FrameContext,
        nearby: Sequence[Landmark],
        fates: dict[int, str] | None = None,
    ) -> list[Detection]:
        """The labels of ``frame``, nearest first.

        Args:
            frame: the frame (:meth:`context`).
            nearby: the landmarks that can take part in it, in the map's order.
            fates: filled, when given, with what became of each of ``nearby`` (by id): one
                of :data:`FATES` (the relabel benchmark counts its missed cars by them).
        """
        existence = frame.drive.existence
        candidates = []
        if fates is not None:
            refused = NOT_EXISTING if existence is not None else UNCONFIRMED
            fates.update((lm.id, refused) for lm in nearby)
        for lm in self._candidates(nearby, frame, fates):
            support = self._support.support(lm, frame)
            if isinstance(support, str):
                if fates is not None:
                    fates[lm.id] = support
                continue
            kind, gap, evidence = support
            candidate = self._pose(lm, frame, kind, gap)
            if candidate is not None:
                candidate.evidence = evidence
                candidates.append(candidate)
            elif fates is not None:
                fates[lm.id] = NO_POSE
        if not candidates:
            return []
        shown = self._visibility(frame.index, frame.T_world_cam, candidates, fates)
        if shown is None:
            return []
        return self._emit(candidates, shown, frame, fates)

    # ------------------------------------------------------------------ steps

    def _candidates(
        self, nearby: Sequence[Landmark], frame: FrameContext, fates: dict[int, str] | None
    ) -> list[Landmark]:
        """Young landmarks (their own detections may pass through) and ones that may be
        confirmed (:mod:`mapping.labels.confirmation`). Without existence labels a young
        landmark not observed in the frame is refused here, as the support step would refuse
        it (:data:`~mapping.labels.support.YOUNG`, recorded in ``fates``): most landmarks
        near a frame are young ones seen elsewhere."""
        c = self.config
        young = c.labels.min_observations
        existence = frame.drive.existence
        if existence is not None:
            return [
                lm for lm in nearby
                if lm.n_inliers < young or self._support.exists(lm, existence)
            ]  # fmt: skip
        th, index, aligned = frame.thresholds, frame.index, frame.drive.road_aligned
        found = []
        for lm in nearby:
            if lm.n_inliers >= young:
                if confirmation.may_confirm(lm, th.confirm, c.labels, th.road_confirm, aligned):
                    found.append(lm)
            elif lm.observation(index) is not None:
                found.append(lm)
            elif fates is not None:
                fates[lm.id] = YOUNG
        return found

    def _pose(self, lm: Landmark, frame: FrameContext, support: str, gap: int) -> _Candidate | None:
        """The pose ``lm`` labels ``frame`` with, under ``support``."""
        index, cam_world, scale = frame.index, frame.cam_world, frame.drive.depth_scale
        if support == "own":
            row = lm.observation(index)
            assert row is not None, "own support: observed in this frame"
            location = rescaled(row[OBS["loc"]], cam_world, scale)
            return _Candidate(lm, location, row[OBS["R"]].reshape(3, 3), 0, self._vouched(False, 1))
        if support == "static":
            location = lm.location
            if scale != 1.0:
                location = rescaled(location, lm.fused_origin(self.settings), scale)
            road = frame.drive.road.get(lm.id)
            if road is not None:  # lines up with the road: heads along it, vouched for
                return _Candidate(lm, location, road, gap, True)
            return _Candidate(lm, location, lm.R, gap, self._vouched(False, lm.n_inliers))
        pose = lm.moving_pose(index, self.settings)
        if pose is None:
            return None
        location, R, driven = pose
        location = rescaled(location, cam_world, scale)
        return _Candidate(lm, location, R, gap, self._vouched(driven, lm.n_inliers))

    def _visibility(
        self,
        index: int,
        T_world_cam: np.ndarray,
        candidates: list[_Candidate],
        fates: dict[int, str] | None = None,
    ) -> _Shown | None:
        """The candidates shown in the frame (None: none in view); ``fates`` as in
        :meth:`labels`."""
        c = self.config
        proj = reproj.project_landmarks(
            self.camera,
            T_world_cam,
            np.array([x.location_world for x in candidates]),
            np.array([x.R_world_obj for x in candidates]),
            np.array([x.landmark.dims for x in candidates]),
            c.labels.min_depth,
        )
        vis = np.flatnonzero(proj.visible)
        if fates is not None:
            fates.update((x.landmark.id, NOT_IN_VIEW) for x in candidates)
        if vis.size == 0:
            return None
        boxes = proj.boxes[vis]
        coverage, trunc, shown = reproj.shown_boxes(
            proj, vis, c.labels.hide_coverage, c.labels.max_truncated
        )
        # Where the landmark was observed, its label must agree with what was seen there: a
        # fused pose that misses its own detection's 2D box is wrong in this frame (most often
        # a slowly moving car that passed for a static one).
        own = np.full_like(boxes, np.nan)
        for k, i in enumerate(vis):
            box = candidates[i].landmark.observed_box(index) if candidates[i].gap == 0 else None
            if box is not None:
                own[k] = box
        checked = np.isfinite(own[:, 0])
        agrees = np.ones(len(vis), dtype=bool)
        if checked.any():
            agrees[checked] = paired_iou(boxes[checked], own[checked]) >= c.labels.observed_iou
        if fates is not None:
            for k, i in enumerate(vis):
                fates[candidates[i].landmark.id] = (
                    HIDDEN if coverage[k] >= c.labels.hide_coverage
                    else TRUNCATED if trunc[k] > c.labels.max_truncated
                    else DISAGREES if not agrees[k]
                    else LABELLED
                )  # fmt: skip
        shown &= agrees
        return _Shown(proj, vis[shown], boxes[shown], coverage[shown], trunc[shown])

    def _emit(
        self,
        candidates: list[_Candidate],
        shown: _Shown,
        frame: FrameContext,
        fates: dict[int, str] | None = None,
    ) -> list[Detection]:
        """The KITTI records of the shown candidates, duplicates suppressed, nearest first;
        ``fates`` as in :meth:`labels`."""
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
            c.labels.frame_window,
        )
        existence = frame.drive.existence
        if existence is not None:
            # The evidence's confidence: existence, times how well the bridged misses are
            # explained (young landmarks' own detections keep the score-based confidence).
            exist = existence.existence
            conf = np.array([
                exist.get(lm.id, 0.0) * candidates[i].evidence
                if lm.n_inliers >= c.labels.min_observations else float(conf[k])
                for k, (i, lm) in enumerate(zip(vis, lms, strict=True))
            ])  # fmt: skip
        keep = reproj.suppress_duplicates(boxes, conf, c.labels.nms_iou)
        if fates is not None:
            fates.update((lm.id, DUPLICATE) for lm, k in zip(lms, keep, strict=True) if not k)
        if existence is not None:
            gap = np.array([candidates[i].gap for i in vis])
            dropped = keep & contradicted(gap, boxes, proj.depth[vis])
            keep &= ~dropped
            if fates is not None:
                fates.update((lm.id, CONTRADICTED) for lm, k in zip(lms, dropped, strict=True) if k)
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
                    bbox=float4(boxes[k]),
                    dims=float3(lm.dims),
                    location=float3(loc),
                    rotation_y=ry,
                    score=float(conf[k]),
                    track_id=lm.id,
                    extra={
                        "landmark_id": lm.id,
                        "revision": frame.revision,
                        "n_obs": lm.n_obs,
                        "n_inliers": lm.n_inliers,
                        "status": lm.status,
                        "gap": int(candidates[i].gap),
                        "heading_vouched": bool(vouched),
                        "coverage": float(coverage[k]),
                        "depth_scale": frame.drive.depth_scale,
                        "score_scale": frame.thresholds.scale,
                    },
                )
            )
        labels.sort(key=lambda d: d.location[2])
        return labels

    def _vouched(self, driven: bool, views: int) -> bool:
        """Whether a label's heading is vouched for: set by the direction of travel, or read
        from appearance in at least ``appearance_heading_views`` (> 0) inlier views."""
        need = self.config.fusion.appearance_heading_views
        return driven or (need > 0 and views >= need)
