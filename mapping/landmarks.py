"""The incremental landmark map: detections in, consistent labels for any frame out.

Usage::

    m = LandmarkMap(camera, MapConfig())
    for k, (T_world_cam, dets) in enumerate(frames):
        m.add_frame(k, T_world_cam, dets)      # associate → fuse → revision += 1
    labels = m.labels_for_frame(12)            # at any time, for any added frame

Semantics:

* Frames may arrive in any order. Adding an index again REPLACES that frame: its previous
  observations are removed from their landmarks (landmarks left with none are deleted) and the
  new ones associated. Re-adding identical input (same pose, same detections) is a no-op that
  leaves the revision unchanged, so retries are idempotent. Descriptor banks are an appearance
  memory and are not rolled back by a replacement.
* ``revision`` advances by one on every ``add_frame`` that changes the map. Labels carry the
  revision they were computed at and their landmark id (``Detection.track_id``).
* A landmark is labelled in a frame only when it has at least ``min_observations`` inlier
  observations, one of them scoring at least ``confirm_score``, is visible there (see
  :mod:`mapping.reprojection`), is not hidden behind nearer landmarks, overlaps the 2D box
  detected in that frame by ``observed_iou`` where it was observed there, and its
  observations support it there (a younger landmark only labels the frames of its own
  detections scoring at least ``passthrough_score``, or ``passthrough_backed_score`` where
  such a detection agrees with another inlier observation, with those detections): at its
  static fused pose only when motion is ruled out (the |v| + 2σ bound of its
  constant-velocity fit, times the frames between the label and the observations' mean
  frame, within ``static_drift_*``) and observations that agree with that pose lie within
  ``frame_window`` frames on both sides with at most ``bridge_frames`` unobserved frames
  between them, a run of misses at least
  ``hole_probability`` likely at the landmark's detection rate (or, before the first or after
  the last observation, within ``extrapolate_frames``); otherwise like a moving object (below).
* Moving objects (see :func:`mapping.fusion.motion_test`) never become static landmarks. With
  ``moving_policy="track"`` they — and landmarks whose motion is neither detected nor ruled
  out — are labelled only in frames within ``moving_max_gap`` of one of
  their observations, at the position of a local constant-velocity fit (the ``moving_window``
  observed frames either side), with their heading from the same local observations and their
  dimensions from all of them; with ``"drop"`` they are not labelled at all. With
  ``motion_heading``, a moving object faster than ``motion_heading_min_ratio`` × the camera
  heads where it travels (:func:`mapping.fusion.heading_from_motion`: along the local fit, or
  the whole track's, where that direction is known to ``motion_heading_sigma_deg``; else
  only turned by π when its travel runs significantly backwards along its heading).
* A label's heading is vouched for where it is the direction of travel (above: a precise
  one; a turn by π alone leaves the detector's axis), or, with
  ``appearance_heading_views`` > 0, where that many inlier observations agree on it.
  Elsewhere the label's ``alpha`` is :data:`mapping.detections.UNKNOWN_ALPHA` (its
  ``rotation_y`` stays, as an estimate). A heading read from appearance is the detector's
  own reading of the car, and its errors are per car (a parked car seen from similar angles
  is read the same wrong way in most frames), so fusing views does not remove them and
  fine-tuning on them teaches the network its own bias.
* With ``depth_scale_landmarks`` > 0 the map measures the detector's depth factor on the drive
  from its triangulated parked cars (:meth:`LandmarkMap.depth_scale`), and labels are at the
  corrected distance, with the fused size.
* The world frame is any fixed frame; poses are ``T_world_cam`` of KITTI's reference camera,
  detections are KITTI camera-frame boxes, images are camera 2's (see :mod:`mapping.geometry`).
"""

from __future__ import annotations

import bisect
import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mapping import association as assoc
from mapping import fusion
from mapping import reprojection as reproj
from mapping.detections import UNKNOWN_ALPHA, Detection
from mapping.geometry import (
    Camera,
    alpha_from_rotation_y,
    box_to_world,
    invert_transform,
    iou_2d,
    is_rigid,
    paired_iou,
    transform_points,
)
from mapping.landmark_record import N_COLUMNS, OBS, Landmark
from mapping.map_config import MapConfig
from mapping.triangulation import depth_ratio, triangulate_box_centres

__all__ = ["FrameUpdate", "LandmarkMap", "MapConfig"]

BEHIND_MARGIN = 10.0  # metres behind the camera a landmark's anchor may be and still count
_BORDER_PX = 2.0  # pixels: a box this close to the image border may be cut by it
# How much parked cars' depth factors differ beyond their triangulation's σ: the detector
# misjudges each car its own way (on the synthetic target the MAD of the logs of a drive's
# factors is 0.06–0.2 while the fits' σ is 0.02–0.05), so precise fits weigh only a little more.
_RATIO_SPREAD = 0.1
STATE_FORMAT = "selfsup3d.landmark_map"
STATE_VERSION = 1


@dataclass
class FrameUpdate:
    """What one ``add_frame`` did.

    Attributes:
        index: the frame index.
        revision: the map revision after the call.
        associated: detections assigned to an existing landmark.
        new: detections that started a landmark.
        rejected: detections the map ignored (score, class, non-finite values).
        landmark_ids: per input detection, the landmark it went to (None if rejected).
        replaced: the frame had been added before and was replaced.
        changed: False when the input was identical to the stored frame (nothing done).
    """

    index: int
    revision: int
    associated: int = 0
    new: int = 0
    rejected: int = 0
    landmark_ids: list[int | None] = field(default_factory=list)
    replaced: bool = False
    changed: bool = True


def _digest(T_world_cam: np.ndarray, detections: Sequence[Detection], image) -> str:
    h = hashlib.sha1(np.ascontiguousarray(T_world_cam, dtype="<f8").tobytes())
    for d in detections:
        h.update(repr((d.type, d.bbox, d.dims, d.location, d.rotation_y, d.score)).encode())
        h.update(repr((d.sigma_depth, d.sigma_alpha)).encode())
    h.update(b"image" if image is not None else b"-")
    return h.hexdigest()


def _check_header(header: dict) -> dict:
    if header.get("format") != STATE_FORMAT or header.get("version") != STATE_VERSION:
        raise ValueError(
            f"state: expected format {STATE_FORMAT!r} version {STATE_VERSION}, got "
            f"{header.get('format')!r} version {header.get('version')!r}"
        )
    return header


class LandmarkMap:
    """The incremental map (see the module docstring for its semantics)."""

    def __init__(self, camera: Camera, config: MapConfig | None = None):
        self.camera = camera
        self.config = config or MapConfig()
        self.revision = 0
        self._scale: tuple[int, float] = (-1, 1.0)  # (revision, depth scale) cache
        self._next_id = 0
        self._landmarks: dict[int, Landmark] = {}
        self._frames: dict[int, dict] = {}  # index → {"T", "digest", "update"}
        self._sorted_frames: list[int] = []  # the keys of _frames, ascending
        self._hash = assoc.SpatialHash(self.config.hash_cell)
        # What changed since the last take_delta() (see there).
        self._dirty_frames: set[int] = set()
        self._dirty_landmarks: set[int] = set()
        self._deleted_landmarks: set[int] = set()
        c = self.config
        self._weights = assoc.AssociationWeights(
            c.iou_weight, c.distance_weight, c.descriptor_weight, c.iou_min, c.iou_rescue,
            c.descriptor_rescue, c.max_cost,
        )  # fmt: skip

    # ------------------------------------------------------------------ public API

    def frame_indices(self) -> list[int]:
        """Indices of the frames added so far, ascending."""
        return list(self._sorted_frames)

    def _added_between(self, first: int, last: int) -> int:
        """How many frames with index in [first, last] have been added."""
        f = self._sorted_frames
        return bisect.bisect_right(f, last) - bisect.bisect_left(f, first)

    def __len__(self) -> int:
        return len(self._landmarks)

    def assignments(self, index: int) -> list[int | None]:
        """Current landmark id of each detection of an added frame (None = ignored).

        Unlike the :class:`FrameUpdate` returned when the frame was added, this follows later
        merges of duplicate landmarks.
        """
        return list(self._frames[self._check_index(index)]["update"].landmark_ids)

    def add_frame(
        self,
        index: int,
        T_world_cam: np.ndarray,
        detections: Sequence[Detection],
        image: np.ndarray | None = None,
    ) -> FrameUpdate:
        """Associates one frame's detections with the map and fuses them.

        Args:
            index: frame index (≥ 0); any order; an index seen before replaces that frame.
            T_world_cam: (4, 4) rigid pose of the reference camera.
            detections: the frame's detections (camera frame, KITTI fields, score).
            image: optional (H, W, 3) uint8 BGR or (H, W) uint8 image of camera 2, used for ORB
                descriptors on the detection crops.

        Returns:
            The :class:`FrameUpdate`.

        Raises:
            ValueError: bad index, non-rigid pose, or an image that is not uint8 (H, W[, 3]).
        """
        index = self._check_index(index)
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not is_rigid(T, tol=1e-3):
            raise ValueError(f"frame {index}: T_world_cam must be a rigid (4, 4) transform")
        if image is not None:
            image = np.asarray(image)
            if (
                image.dtype != np.uint8
                or image.ndim not in (2, 3)
                or (image.ndim == 3 and image.shape[2] != 3)
            ):
                raise ValueError(
                    f"frame {index}: image must be uint8 (H, W) or (H, W, 3), "
                    f"got {image.dtype} {image.shape}"
                )
        digest = _digest(T, detections, image)
        old = self._frames.get(index)
        if old is not None and old["digest"] == digest:
            u = old["update"]
            return FrameUpdate(index, self.revision, u.associated, u.new, u.rejected,
                               list(u.landmark_ids), replaced=False, changed=False)  # fmt: skip
        if old is not None:
            self._remove_frame_observations(index)
        update = self._associate_and_fuse(index, T, detections, image)
        update.replaced = old is not None
        self.revision += 1
        update.revision = self.revision
        if old is None:
            bisect.insort(self._sorted_frames, index)
        self._frames[index] = {"T": T.copy(), "digest": digest, "update": update}
        self._dirty_frames.add(index)
        return update

    def labels_for_frame(self, index: int) -> list[Detection]:
        """Labels for an added frame from every landmark visible there (see module docstring).

        Raises:
            KeyError: the frame has not been added.
        """
        index = self._check_index(index)
        if index not in self._frames:
            raise KeyError(f"frame {index} has not been added to the map")
        c = self.config
        T = self._frames[index]["T"]
        cam_world = transform_points(T, self.camera.center)
        scale = self.depth_scale()
        candidates = []
        for lid in self._nearby(T, cam_world):
            lm = self._landmarks[lid]
            if lm.n_inliers < c.min_observations:
                # Too young to fuse: a confident detection is still a label in its own frame,
                # so the map never labels less than single-frame self-annotation does; so is a
                # less confident one that agrees with a second observation.
                row = lm.observation(index)
                floor = c.passthrough_score
                backed = c.passthrough_backed_score
                if backed is not None and lm.n_inliers >= 2 and index in lm.agreeing_frames(c):
                    floor = min(floor, backed)
                if row is not None and row[OBS["score"]] >= floor:
                    R = row[OBS["R"]].reshape(3, 3)
                    location = _rescaled(row[OBS["loc"]], cam_world, scale)
                    candidates.append((lm, location, R, 0, self._vouched(False, 1)))
                continue
            if lm.best_score < c.confirm_score:
                continue
            gap = lm.gap_to(index)
            settled = lm.status != "moving" and self._motion_ruled_out(lm, index, gap)
            if settled:
                if not self._static_support(lm, index, gap):
                    continue
                location, R, driven = lm.location, lm.R, False
                if scale != 1.0:
                    location = _rescaled(location, lm.fused_origin(c), scale)
            else:
                # Moving, or motion not ruled out: only where observations support it.
                if c.moving_policy == "drop" and lm.status == "moving":
                    continue
                if gap > c.moving_max_gap or not lm.spans(index):
                    continue
                pose = lm.moving_pose(index, c)
                if pose is None:
                    continue
                location, R, driven = pose
                location = _rescaled(location, cam_world, scale)
            candidates.append((lm, location, R, gap, self._vouched(driven, lm.n_inliers)))
        if not candidates:
            return []
        proj = reproj.project_landmarks(
            self.camera,
            T,
            np.array([x[1] for x in candidates]),
            np.array([x[2] for x in candidates]),
            np.array([x[0].dims for x in candidates]),
            c.min_depth,
        )
        vis = np.flatnonzero(proj.visible)
        if vis.size == 0:
            return []
        boxes = proj.boxes[vis]
        coverage = reproj.occlusion_coverage(boxes, proj.depth[vis])
        trunc = reproj.truncation(boxes, proj.boxes_unclipped[vis])
        shown = (coverage < c.hide_coverage) & (trunc <= c.max_truncated)
        # Where the landmark was observed, its label must agree with what was seen there: a
        # fused pose that misses its own detection's 2D box is wrong in this frame (most often
        # a slowly moving car that passed for a static one).
        own = np.full_like(boxes, np.nan)
        for k, i in enumerate(vis):
            box = candidates[i][0].observed_box(index) if candidates[i][3] == 0 else None
            if box is not None:
                own[k] = box
        checked = np.isfinite(own[:, 0])
        if checked.any():
            shown[checked] &= paired_iou(boxes[checked], own[checked]) >= c.observed_iou
        vis, boxes, coverage, trunc = vis[shown], boxes[shown], coverage[shown], trunc[shown]
        lms = [candidates[i][0] for i in vis]
        conf = reproj.label_confidence(
            np.array([lm.quality for lm in lms]),
            np.array([lm.n_inliers for lm in lms]),
            np.array([lm.agreement for lm in lms]),
            np.array([candidates[i][3] for i in vis]),
            c.frame_window,
        )
        keep = reproj.suppress_duplicates(boxes, conf, c.nms_iou)
        occl = reproj.occlusion_level(coverage)
        labels = []
        for k in np.flatnonzero(keep):
            i, lm = vis[k], lms[k]
            loc = proj.location_cam[i]
            ry = float(proj.rotation_y[i])
            vouched = candidates[i][4]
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
                        "revision": self.revision,
                        "n_obs": lm.n_obs,
                        "n_inliers": lm.n_inliers,
                        "status": lm.status,
                        "gap": int(candidates[i][3]),
                        "heading_vouched": bool(vouched),
                        "coverage": float(coverage[k]),
                        "depth_scale": scale,
                    },
                )
            )
        labels.sort(key=lambda d: d.location[2])
        return labels

    def depth_scale(self) -> float:
        """The detector's depth scale on this drive, self-calibrated from the poses (1.0: off).

        A detector can misjudge distance by a factor that every frame of a drive shares (haze
        or blur that make cars look smaller; another camera): its static cars then sit too far
        or too near by that factor. Each static landmark with enough inlier views measures it
        (``depth_scale_method``): "triangulation" compares its detected distances with its 2D
        box centres triangulated over the views (:mod:`mapping.triangulation`; a landmark
        counts where that distance is known to ``depth_scale_sigma``), "travel" regresses its
        detections on the camera's travel (:func:`mapping.fusion.depth_scale_from_parallax`,
        over at least ``depth_scale_travel``; blind to an offset). The scale is the median of
        the landmarks' factors (triangulation: weighted by their precision), or 1.0 while fewer
        than ``depth_scale_landmarks`` (> 0) landmarks measure it; clipped to [0.5, 2].

        Labels divide their distance from the camera by it and keep their size, so their 2D
        box is that of the car at the corrected distance (a detector that sees a car too far
        sees it too small).
        """
        c = self.config
        if c.depth_scale_landmarks <= 0:
            return 1.0
        if self._scale[0] != self.revision:
            static = [
                lm for lm in self._landmarks.values()
                if lm.status == "static" and lm.n_inliers >= c.min_observations
            ]  # fmt: skip
            if c.depth_scale_method == "travel":
                tracks = [(lm.obs[:, OBS["cam"]], lm.obs[:, OBS["loc"]]) for lm in static]
                s, n = fusion.depth_scale_from_parallax(tracks, c.depth_scale_travel)
            else:
                ratios = [r for r in map(self._triangulated_ratio, static)
                          if r is not None and r[1] <= c.depth_scale_sigma]  # fmt: skip
                n = len(ratios)
                s = 1.0
                if n:
                    log_k, sigma = np.array(ratios).T
                    weights = 1.0 / (sigma**2 + _RATIO_SPREAD**2)
                    s = math.exp(fusion.weighted_median(log_k, weights))
            self._scale = (
                self.revision,
                float(np.clip(s, 0.5, 2.0)) if n >= c.depth_scale_landmarks else 1.0,
            )
        return self._scale[1]

    def _triangulated_ratio(self, lm: Landmark) -> tuple[float, float] | None:
        """(log detected / triangulated distance, its relative σ) of a static landmark, from
        its inlier views whose boxes the image border does not cut; None where fewer than
        three or the fit fails. Cached on the landmark until its observations change."""
        key = ("depth_ratio", self.config.outlier_threshold)
        if key not in lm.derived:
            rows = lm.agreeing_rows(self.config)
            box = rows[:, OBS["bbox"]]
            m, W, H = _BORDER_PX, self.camera.width - 1.0, self.camera.height - 1.0
            inside = np.all(np.isfinite(box), axis=1) & (box[:, 0] > m) & (box[:, 1] > m)
            rows = rows[inside & (box[:, 2] < W - m) & (box[:, 3] < H - m)]
            result = None
            if len(rows) >= 3:
                T_cam_world = np.stack(
                    [invert_transform(self._frames[int(f)]["T"]) for f in rows[:, OBS["frame"]]]
                )
                fit = triangulate_box_centres(
                    self.camera, T_cam_world, rows[:, OBS["bbox"]], lm.R, lm.dims, lm.location
                )
                if fit is not None:
                    result = depth_ratio(rows[:, OBS["cam"]], rows[:, OBS["loc"]], fit)
            lm.derived[key] = result
        return lm.derived[key]

    def _vouched(self, driven: bool, views: int) -> bool:
        """Whether a label's heading is vouched for: set by the direction of travel, or read
        from appearance in at least ``appearance_heading_views`` (> 0) inlier views."""
        need = self.config.appearance_heading_views
        return driven or (need > 0 and views >= need)

    def landmarks_json(self) -> list[dict]:
        """The landmarks as JSON-ready dicts (world frame), ordered by id."""
        return [self._landmarks[i].summary() for i in sorted(self._landmarks)]

    def to_state(self) -> dict:
        """The complete map state, JSON-serialisable (arrays as base64)."""
        return {
            **self._header(),
            "frames": [self._frame_dict(i) for i in sorted(self._frames)],
            "landmarks": [self._landmarks[i].to_dict() for i in sorted(self._landmarks)],
        }

    @classmethod
    def from_state(cls, state: dict) -> LandmarkMap:
        """Rebuilds a map from :meth:`to_state`; the result behaves identically.

        Raises:
            ValueError: not a landmark-map state, or an unsupported version.
        """
        _check_header(state)
        return cls.from_parts(state, state["frames"], state["landmarks"])

    def take_delta(self, full: bool = False) -> dict:
        """What changed since the previous call (or since construction), then forgets it.

        The map is stored as three kinds of parts: a small header (format, camera, config,
        revision, id counter), one record per frame (pose, digest, the landmark id of each
        detection) and one record per landmark (:meth:`Landmark.to_dict`, observations
        included). Upserting ``frames`` and ``landmarks`` by key, deleting
        ``deleted_landmarks`` and replacing the header — delta after delta, in order —
        keeps a copy whose :meth:`from_parts` equals this map (``to_state()`` identical).
        A delta holds only what ``add_frame`` touched: the added frame, frames whose
        assignments a merge rewrote, and the landmarks that gained, lost or merged
        observations — its size does not grow with the number of frames or landmarks.
        Frames are never deleted (a re-added index replaces its record). Ids are never
        reused, so a deleted landmark stays deleted.

        Args:
            full: return every frame and landmark (``"full": True``: the receiver drops
                what it held first), e.g. for a map rebuilt from scratch.

        Returns:
            ``{"header": dict, "frames": [dict], "landmarks": [dict],
            "deleted_landmarks": [int], "full": bool}``, JSON-serialisable.
        """
        frames = sorted(self._frames) if full else sorted(self._dirty_frames)
        landmarks = sorted(self._landmarks) if full else sorted(self._dirty_landmarks)
        delta = {
            "header": self._header(),
            "frames": [self._frame_dict(i) for i in frames],
            "landmarks": [self._landmarks[i].to_dict() for i in landmarks],
            "deleted_landmarks": [] if full else sorted(self._deleted_landmarks),
            "full": bool(full),
        }
        self._dirty_frames.clear()
        self._dirty_landmarks.clear()
        self._deleted_landmarks.clear()
        return delta

    @classmethod
    def from_parts(cls, header: dict, frames: Sequence[dict], landmarks: Sequence[dict]):
        """Rebuilds a map from its stored parts (see :meth:`take_delta`).

        Args:
            header: the ``header`` of the latest delta (or a :meth:`to_state` dict).
            frames: every frame record, any order.
            landmarks: every landmark record, any order.

        Raises:
            ValueError: not a landmark-map header, or an unsupported version.
        """
        m = cls(Camera.from_dict(_check_header(header)["camera"]),
                MapConfig.from_dict(header["config"]))  # fmt: skip
        m.revision = int(header["revision"])
        m._next_id = int(header["next_id"])
        for f in frames:
            m._set_frame(f)
        for data in landmarks:
            m._set_landmark(data)
        return m

    def apply_delta(self, delta: dict) -> None:
        """Brings this map up to date with a later :meth:`take_delta` of another copy.

        For a reader that holds the map at an earlier point of the same history (e.g. a
        worker whose cached map another worker has moved on): applying the deltas of the
        commits it missed, in order, gives the same map as :meth:`from_parts` would.

        Raises:
            ValueError: a bad header, or one of another camera or configuration.
        """
        header = _check_header(delta["header"])
        if header["camera"] != self.camera.as_dict() or header["config"] != self.config.as_dict():
            raise ValueError("delta: camera or config differ from this map's")
        if delta.get("full"):
            self._frames.clear()
            self._landmarks.clear()
            self._hash = assoc.SpatialHash(self.config.hash_cell)
        self.revision = int(header["revision"])
        self._next_id = int(header["next_id"])
        for lid in delta["deleted_landmarks"]:
            self._landmarks.pop(int(lid), None)
            self._hash.remove(int(lid))
        for f in delta["frames"]:
            self._set_frame(f)
        for data in delta["landmarks"]:
            self._set_landmark(data)

        # ------------------------------------------------------------------ internals

    def _header(self) -> dict:
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "camera": self.camera.as_dict(),
            "config": self.config.as_dict(),
            "revision": self.revision,
            "next_id": self._next_id,
        }

    def _frame_dict(self, index: int) -> dict:
        f = self._frames[index]
        u = f["update"]
        return {
            "index": index,
            "T": f["T"][:3].ravel().tolist(),
            "digest": f["digest"],
            "associated": u.associated,
            "new": u.new,
            "rejected": u.rejected,
            "landmark_ids": list(u.landmark_ids),
        }

    def _set_frame(self, f: dict) -> None:
        T = np.eye(4)
        T[:3] = np.asarray(f["T"], dtype=np.float64).reshape(3, 4)
        index = int(f["index"])
        update = FrameUpdate(
            index, self.revision, f["associated"], f["new"], f["rejected"],
            list(f["landmark_ids"]),
        )  # fmt: skip
        if index not in self._frames:
            bisect.insort(self._sorted_frames, index)
        self._frames[index] = {"T": T, "digest": f["digest"], "update": update}

    def _set_landmark(self, data: dict) -> None:
        lm = Landmark.from_dict(data)
        self._landmarks[lm.id] = lm
        self._hash.insert(lm.id, lm.anchor)

    @staticmethod
    def _check_index(index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
            raise ValueError(f"frame index: expected an integer ≥ 0, got {index!r}")
        return int(index)

    def _nearby(self, T: np.ndarray, cam_world: np.ndarray) -> list[int]:
        """Landmarks that can take part in a frame: near the camera and not behind it.

        The spatial hash bounds the cost by the map's density, not its size; the depth test
        drops the half of the neighbourhood behind the camera (with a margin of
        ``BEHIND_MARGIN`` metres for the extent of a car and one frame of its motion).
        """
        ids = self._hash.query(cam_world, self.config.max_range + 10.0)
        if not ids:
            return ids
        anchors = np.array([self._landmarks[i].anchor for i in ids])
        depth = (anchors - T[:3, 3]) @ T[:3, 2]  # along the optical axis
        return [i for i, z in zip(ids, depth.tolist(), strict=True) if z > -BEHIND_MARGIN]

    def _gates(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        z = np.abs(depth)
        return c.gate_along_abs + c.gate_along_rel * z, c.gate_perp_abs + c.gate_perp_rel * z

    def _observations(
        self, index: int, T: np.ndarray, dets: list[Detection], cam_world: np.ndarray
    ) -> np.ndarray:
        """(N, N_COLUMNS) observation rows of accepted detections."""
        n = len(dets)
        rows = np.full((n, N_COLUMNS), np.nan)
        if n == 0:
            return rows
        loc_cam = np.array([d.location for d in dets], dtype=np.float64)
        loc_w, R_w = box_to_world(T, loc_cam, np.array([d.rotation_y for d in dets]))
        rows[:, OBS["frame"]] = index
        rows[:, OBS["score"]] = [1.0 if d.score is None else d.score for d in dets]
        rows[:, OBS["sigma_depth"]] = [np.nan if d.sigma_depth is None else d.sigma_depth
                                       for d in dets]  # fmt: skip
        rows[:, OBS["sigma_alpha"]] = [np.nan if d.sigma_alpha is None else d.sigma_alpha
                                       for d in dets]  # fmt: skip
        rows[:, OBS["depth"]] = loc_cam[:, 2]
        rows[:, OBS["loc"]] = loc_w
        rows[:, OBS["R"]] = R_w.reshape(n, 9)
        rows[:, OBS["dims"]] = [d.dims for d in dets]
        rows[:, OBS["cam"]] = cam_world
        rows[:, OBS["bbox"]] = [d.bbox for d in dets]
        return rows

    def _accept(self, det: Detection) -> bool:
        c = self.config
        score = 1.0 if det.score is None else det.score
        return (
            det.type in c.classes
            and score >= c.score_threshold
            and det.is_finite()
            and all(v > 0 for v in det.dims)
        )

    def _associate_and_fuse(
        self, index: int, T: np.ndarray, detections: Sequence[Detection], image
    ) -> FrameUpdate:
        c = self.config
        update = FrameUpdate(index, self.revision, landmark_ids=[None] * len(detections))
        accepted = [i for i, d in enumerate(detections) if self._accept(d)]
        update.rejected = len(detections) - len(accepted)
        dets = [detections[i] for i in accepted]
        cam_world = transform_points(T, self.camera.center)
        rows = self._observations(index, T, dets, cam_world)
        descs = None
        if image is not None:
            descs = [assoc.orb_descriptors(image, d.bbox, c.orb_features) for d in dets]
        candidates = [
            lid for lid in self._nearby(T, cam_world) if not self._landmarks[lid].observed_in(index)
        ]
        pairs: list[tuple[int, int]] = []
        if dets and candidates:
            pairs = self._match(index, T, dets, rows, cam_world, candidates, descs)
        matched = dict(pairs)
        touched: list[int] = []
        for k, i in enumerate(accepted):
            if k in matched:
                lm = self._landmarks[candidates[matched[k]]]
                update.associated += 1
            else:
                lm = Landmark(self._next_id, dets[k].type)
                self._next_id += 1
                self._landmarks[lm.id] = lm
                update.new += 1
            lm.add(rows[k], None if descs is None else descs[k], c.max_descriptors)
            update.landmark_ids[i] = lm.id
            touched.append(lm.id)
        for lid in touched:
            self._refuse(lid)
        # Every landmark observed in this frame shares it with the others: none of them can
        # merge with another (checked by id, so a frame of N co-located detections costs
        # N hash queries, not N² frame intersections).
        in_frame = set(touched)
        for lid in touched:
            if lid in self._landmarks:
                self._try_merge(lid, update, in_frame)
        return update

    def _match(self, index, T, dets, rows, cam_world, candidates, descs) -> list[tuple[int, int]]:
        """Global assignment of detections to candidate landmarks.

        Each landmark is tried under two hypotheses and the cheaper one counts: its fused
        pose (a static landmark, or a moving one's local motion fit) and the pose of its
        observation nearest in time. The second keeps a moving car associated while it has
        too few observations for the motion test to flag it.
        """
        c = self.config
        lms = [self._landmarks[lid] for lid in candidates]
        det_boxes = np.array([d.bbox for d in dets], dtype=np.float64)
        dims = np.array([lm.dims for lm in lms])
        sim = None
        if descs is not None:
            sim = assoc.descriptor_similarity_matrix(list(descs), [lm.descriptors for lm in lms])
        fused = [lm.predict(index, c) for lm in lms]
        nearest = [lm.nearest_pose(index) for lm in lms]
        # The second hypothesis only matters where it differs from the first.
        differs = [
            i for i, (a, b) in enumerate(zip(fused, nearest, strict=True))
            if np.linalg.norm(a[0] - b[0]) > 0.5
        ]  # fmt: skip
        cost = self._hypothesis_cost(T, det_boxes, rows, cam_world, fused, dims, sim)
        if differs:
            sub_sim = None if sim is None else sim[:, differs]
            alt = self._hypothesis_cost(
                T, det_boxes, rows, cam_world, [nearest[i] for i in differs], dims[differs],
                sub_sim,
            )  # fmt: skip
            cost[:, differs] = np.minimum(cost[:, differs], alt)
        return assoc.assign(cost, c.max_cost)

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
        agree = lm.agreeing_frames(c)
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
            hole = self._added_between(index - int(b) + 1, index + int(a) - 1)
            if hole > c.bridge_frames:
                return False
            # A hole is also too long when the landmark's own detection rate over its span
            # makes missing it that many times in a row improbable.
            span = self._added_between(int(frames[0]), int(frames[-1]))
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
            if own is None or frame not in self._frames:
                lm.derived[key] = True
            else:
                proj = reproj.project_landmarks(
                    self.camera, self._frames[frame]["T"], lm.location[None], lm.R[None],
                    lm.dims[None], self.config.min_depth, unclipped=False,
                )  # fmt: skip
                iou = paired_iou(proj.boxes, own[None])[0] if proj.visible[0] else 0.0
                lm.derived[key] = bool(iou >= self.config.observed_iou)
        return lm.derived[key]

    def _hypothesis_cost(self, T, det_boxes, rows, cam_world, poses, dims, sim) -> np.ndarray:
        """(N, M) association costs of detections vs landmarks at the given (loc, R) poses."""
        loc_w = np.array([p[0] for p in poses])
        R_w = np.array([p[1] for p in poses])
        proj = reproj.project_landmarks(self.camera, T, loc_w, R_w, dims, 0.1, unclipped=False)
        iou = iou_2d(det_boxes, np.where(proj.visible[:, None], proj.boxes, np.nan))
        iou = np.where(proj.visible[None, :], iou, np.nan)  # NaN: no 2D evidence
        gate_a, gate_p = self._gates(rows[:, OBS["depth"]])
        dist = assoc.normalised_distances(rows[:, OBS["loc"]], cam_world, loc_w, gate_a, gate_p)
        return assoc.association_costs(iou, dist, sim, self._weights)

    def _refuse(self, lid: int) -> None:
        lm = self._landmarks[lid]
        if lm.n_obs == 0:
            del self._landmarks[lid]
            self._hash.remove(lid)
            self._dirty_landmarks.discard(lid)
            self._deleted_landmarks.add(lid)
            return
        lm.fuse(self.config)
        self._hash.insert(lid, lm.anchor)
        self._dirty_landmarks.add(lid)

    def _try_merge(self, lid: int, update: FrameUpdate, in_frame: set[int]) -> None:
        """Merges ``lid`` with a never co-observed static landmark at the same place.

        ``in_frame``: the landmarks observed in the frame being added (``lid`` among them);
        they are never merge candidates, and a landmark that absorbs ``lid`` joins them.
        """
        c = self.config
        lm = self._landmarks[lid]
        if lm.status == "moving":
            return
        radius = c.merge_distance_abs + c.merge_distance_rel * lm.mean_depth
        others = [self._landmarks[i] for i in self._hash.query(lm.anchor, radius)]
        others = [o for o in others if o.id not in in_frame and o.status != "moving"]
        if not others:
            return
        distance = np.linalg.norm(np.array([o.location for o in others]) - lm.location, axis=1)
        for other, d in zip(others, distance.tolist(), strict=True):
            if d > radius or other.shares_frames(lm):
                continue
            if abs(float(other.R[:, 0] @ lm.R[:, 0])) < math.cos(math.radians(45.0)):
                continue
            keep, gone = (other, lm) if other.n_obs >= lm.n_obs else (lm, other)
            # Only frames where ``gone`` was observed can name it (each frame's ids are
            # the landmarks holding its observations), so no scan of the whole map.
            gone_frames = [int(i) for i in gone.observed_frames]
            keep.absorb(gone, c.max_descriptors)
            del self._landmarks[gone.id]
            self._hash.remove(gone.id)
            self._dirty_landmarks.discard(gone.id)
            self._deleted_landmarks.add(gone.id)
            for fi in gone_frames:
                f = self._frames.get(fi)
                if f is None or gone.id not in f["update"].landmark_ids:
                    continue
                ids = f["update"].landmark_ids
                f["update"].landmark_ids = [keep.id if x == gone.id else x for x in ids]
                self._dirty_frames.add(fi)
            update.landmark_ids = [keep.id if x == gone.id else x for x in update.landmark_ids]
            in_frame.add(keep.id)
            self._refuse(keep.id)
            return

    def _remove_frame_observations(self, index: int) -> None:
        ids = self._frames[index]["update"].landmark_ids
        for lid in sorted({x for x in ids if x is not None}):
            lm = self._landmarks.get(lid)
            if lm is not None and lm.observed_in(index):
                lm.remove_frame(index)
                self._refuse(lid)


def _rescaled(location: np.ndarray, origin: np.ndarray, scale: float) -> np.ndarray:
    """``location`` with its distance from ``origin`` divided by ``scale``."""
    return location if scale == 1.0 else origin + (np.asarray(location) - origin) / scale
