"""The incremental landmark map: detections in, consistent labels for any frame out.

Usage::

    m = LandmarkMap(camera, MapConfig())
    for k, (T_world_cam, dets) in enumerate(frames):
        m.add_frame(k, T_world_cam, dets)      # associate → fuse → merge → revision += 1
    labels = m.labels_for_frame(12)            # at any time, for any added frame

This module holds the map itself: adding a frame, associating its detections with the
landmarks (:mod:`mapping.map.association`), fusing them (:class:`mapping.map.landmark.Landmark`) and
merging duplicate landmarks. Which landmarks can take part in a frame is
:mod:`mapping.map.landmark_index`; which of them label it, and how, :mod:`mapping.labels.labeling`;
what the map measures of its drive (depth and score scales, existence, the road heading
prior), :mod:`mapping.labels.drive_calibration`; state, deltas and parts,
:mod:`mapping.map.state`; the settings, :mod:`mapping.map.config`.

Semantics:

* Frames may arrive in any order. Adding an index again REPLACES that frame: its previous
  observations are removed from their landmarks (landmarks left with none are deleted) and the
  new ones associated. Re-adding identical input is a no-op that leaves the revision unchanged,
  so retries are idempotent. Descriptor banks (appearance memory) are not rolled back.
* ``revision`` advances by one on every ``add_frame`` that changes the map. Labels carry the
  revision they were computed at and their landmark id (``Detection.track_id``).
* A landmark is labelled in a frame only when the run of its observations around the frame is
  confirmed, it is visible there, and its observations support it there
  (:mod:`mapping.labels.labeling`).
* What the map measures of its drive comes from the stored observations and frames (nothing
  more to persist), once per revision when labels are asked for: existence
  (``existence.enabled``, :meth:`LandmarkMap.existence`); the detector's depth factor from its
  triangulated parked cars (``calibration.depth_scale_landmarks`` > 0,
  :meth:`LandmarkMap.depth_scale`; labels at the corrected distance, with the fused size); the
  score scale that the label thresholds follow where the drive's top score runs below
  ``score_reference`` (``calibration.score_scale_landmarks``, default 3,
  :meth:`LandmarkMap.score_scale`); and, with ``calibration.road_heading_prior``, parked cars
  that line up with the road heading along it, vouched for (:meth:`LandmarkMap.road_headings`).
* The world frame is any fixed frame; poses are ``T_world_cam`` of KITTI's reference camera,
  detections are KITTI camera-frame boxes, images are camera 2's (see :mod:`mapping.geometry`).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.boxes import box_to_world, iou_2d
from mapping.geometry.camera import Camera
from mapping.geometry.reprojection import project_landmarks
from mapping.geometry.transforms import is_rigid, transform_points
from mapping.labels import existence as exist
from mapping.labels import road_heading
from mapping.labels.drive_calibration import DriveCalibration
from mapping.labels.labeling import FrameLabeler
from mapping.map import association as assoc
from mapping.map import landmark_record
from mapping.map.config import MapConfig
from mapping.map.delta import MapDelta, decode_part
from mapping.map.estimate import FusionSettings
from mapping.map.landmark import Landmark
from mapping.map.landmark_index import LandmarkIndex
from mapping.map.observations import N_COLUMNS, OBS, ObservationNoise
from mapping.map.state import FrameRecord, FrameUpdate, MapState, Pose, Reindex, check_header

__all__ = [
    "FrameUpdate",
    "LandmarkMap",
    "MapConfig",
    "fusion_settings",
    "intake_refusal",
]


def fusion_settings(config: MapConfig) -> FusionSettings:
    """The landmarks' :class:`~mapping.map.estimate.FusionSettings` from the map's settings."""
    f, motion = config.fusion, config.motion
    noise = ObservationNoise(f.weighting, f.depth_sigma_abs, f.depth_sigma_rel,
                             f.perp_sigma_abs, f.perp_sigma_rel, f.sigma_floor)  # fmt: skip
    return FusionSettings(
        noise=noise,
        outlier_threshold=f.outlier_threshold,
        axis_tolerance_deg=f.axis_tolerance_deg,
        min_observations=config.labels.min_observations,
        min_obs_motion=motion.min_observations,
        motion_min_displacement=motion.min_displacement,
        motion_scale_tolerance=motion.scale_tolerance,
        motion_z=motion.z,
        moving_window=motion.window,
        motion_heading=motion.heading,
        motion_heading_sigma_deg=motion.heading_sigma_deg,
        motion_heading_min_ratio=motion.heading_min_ratio,
    )


def intake_refusal(det: Detection, config: MapConfig) -> str | None:
    """Why the map does not take ``det`` in, in words (None: it does); the first rule it
    breaks (its class, its score, finite values, positive dimensions, in front of the camera)."""
    c = config.association
    score = 1.0 if det.score is None else det.score
    if det.type not in c.classes:
        return f"of types other than association.classes ({', '.join(c.classes)})"
    if score < c.score_threshold:
        return f"scoring below association.score_threshold ({c.score_threshold})"
    if not det.is_finite():
        return "non-finite"
    if not all(v > 0 for v in det.dims):
        return "with non-positive dimensions"
    if not det.location[2] > 0:  # in front of the camera (camera frame, z ahead)
        return "behind the camera (location z <= 0)"
    return None


def _digest(
    T_world_cam: np.ndarray, detections: Sequence[Detection], image: np.ndarray | None
) -> str:
    h = hashlib.sha1(np.ascontiguousarray(T_world_cam, dtype="<f8").tobytes())
    for d in detections:
        h.update(repr((d.type, d.bbox, d.dims, d.location, d.rotation_y, d.score)).encode())
        h.update(repr((d.sigma_depth, d.sigma_alpha)).encode())
    h.update(b"image" if image is not None else b"-")
    return h.hexdigest()


class LandmarkMap:
    """The incremental map (see the module docstring for its semantics)."""

    # Normalised distance within which a detection's descriptors are compared with a
    # landmark's: beyond it no evidence admits the pair (association_costs).
    descriptor_reach = assoc.RESCUE_REACH

    def __init__(self, camera: Camera, config: MapConfig | None = None):
        self.camera = camera
        self.config = config or MapConfig()
        self._settings = fusion_settings(self.config)
        # The map's data and its persistence; the indexes below are kept in step with it.
        self._state = MapState(self.camera, self.config)
        self._calibration = DriveCalibration(
            self.camera, self.config, self._settings, self._state.frames, self._state.landmarks
        )
        c = self.config
        self._index = LandmarkIndex(
            c.association.max_range,
            max(c.motion.max_gap, c.labels.extrapolate_frames),
        )
        self._labeler = FrameLabeler(self.camera, self.config, self._settings, self._state.frames)
        a = self.config.association
        self._weights = assoc.AssociationWeights(
            a.iou_weight, a.distance_weight, a.descriptor_weight, a.iou_min, a.iou_rescue,
            a.descriptor_rescue, a.max_cost,
        )  # fmt: skip

    @property
    def state(self) -> MapState:
        """The map's data (frames, landmarks by id, revision): to read, not to change."""
        return self._state

    @property
    def revision(self) -> int:
        """Advances by one with every change of the map."""
        return self._state.revision

    # ------------------------------------------------------------------ state and deltas

    def to_state(self) -> dict:
        """The complete map state, JSON-serialisable (see :meth:`MapState.to_state`)."""
        return self._state.to_state()

    @classmethod
    def from_state(cls, state: dict) -> LandmarkMap:
        """Rebuilds a map from :meth:`to_state`; the result behaves identically (its first
        delta carries the header).

        Raises:
            ValueError: not a landmark-map state, or an unsupported version.
        """
        m = cls._for_header(state)
        m._reindex(m._state.load_state(state))
        return m

    @classmethod
    def from_parts(cls, parts: MapDelta, poses: Mapping[int, Pose]) -> LandmarkMap:
        """Rebuilds a map from its stored parts (see :meth:`take_delta`).

        Args:
            parts: every part, as one delta: the header, the latest counters, every frame
                and every landmark with all its observation rows.
            poses: each frame's pose by index, (4, 4) or its 16 numbers (a frame record that
                holds its own, as stores kept some before, may be left out).

        Raises:
            ValueError: no header, not a landmark-map header, or an unsupported version; a
                frame without a pose.
        """
        if parts.header is None:
            raise ValueError("parts: no header")
        m = cls._for_header(decode_part(parts.header))
        m._reindex(m._state.apply_delta(parts, poses))
        m._state.header_stored = True  # it came with the parts
        return m

    @classmethod
    def _for_header(cls, header: dict) -> LandmarkMap:
        """An empty map of a header's camera and settings."""
        check_header(header)
        return cls(Camera.from_dict(header["camera"]), MapConfig.from_dict(header["config"]))

    def take_delta(self, full: bool = False) -> MapDelta:
        """What changed since the previous call, then forgets it (see
        :meth:`MapState.take_delta`)."""
        return self._state.take_delta(full)

    def apply_delta(self, delta: MapDelta, poses: Mapping[int, Pose]) -> None:
        """Brings this map up to date with a later :meth:`take_delta` of another copy, with
        the poses of its frames (see :meth:`MapState.apply_delta`).

        Raises:
            ValueError: a bad header, or one of another camera or configuration; a frame
                without a pose; a landmark that continues rows this map lacks.
        """
        self._reindex(self._state.apply_delta(delta, poses))

    # ------------------------------------------------------------------ public API

    def frame_indices(self) -> list[int]:
        """Indices of the frames added so far, ascending."""
        return self._state.frames.indices()

    def __len__(self) -> int:
        return len(self._state.landmarks)

    def assignments(self, index: int) -> list[int | None]:
        """Current landmark id of each detection of an added frame (None = ignored).

        Unlike the :class:`FrameUpdate` returned when the frame was added, this follows later
        merges of duplicate landmarks.
        """
        return list(self._state.frames[self._check_index(index)].update.landmark_ids)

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
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        if T_world_cam.shape != (4, 4) or not is_rigid(T_world_cam, tol=1e-3):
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
        digest = _digest(T_world_cam, detections, image)
        old = self._state.frames.get(index)
        if old is not None and old.digest == digest:
            u = old.update
            return FrameUpdate(index, self.revision, u.associated, u.new, u.rejected,
                               list(u.landmark_ids), replaced=False, changed=False)  # fmt: skip
        if old is not None:
            self._remove_frame_observations(index)
        update = self._associate_and_fuse(index, T_world_cam, detections, image)
        update.replaced = old is not None
        self._state.revision += 1
        update.revision = self._state.revision
        self._state.frames.put(index, FrameRecord(T_world_cam.copy(), digest, update))
        self._state.changes.frames.add(index)
        return update

    def labels_for_frame(self, index: int, fates: dict[int, str] | None = None) -> list[Detection]:
        """Labels for an added frame from every landmark visible there (see
        :mod:`mapping.labels.labeling`); ``fates``, when given, is filled with what became of each
        landmark near the frame (by id: labelled, or why not, :data:`mapping.labels.labeling.FATES`).

        Raises:
            KeyError: the frame has not been added.
        """
        index = self._check_index(index)
        if index not in self._state.frames:
            raise KeyError(f"frame {index} has not been added to the map")
        frame = self._labeler.context(index, self.revision, self._calibration.at(self.revision))
        ids = self._index.in_frame(index, frame.T_world_cam, frame.cam_world)
        nearby = [self._state.landmarks[i] for i in ids]
        return self._labeler.labels(frame, nearby, fates)

    def existence(self) -> exist.ExistenceView:
        """Every landmark's existence and the detector's calibration on this drive, from the
        map's own evidence (see :mod:`mapping.labels.existence`). Cached per revision."""
        return self._calibration.existence(self.revision)

    def road_headings(self) -> road_heading.RoadHeadings:
        """The road heading prior on this drive: which parked cars line up with the road, and
        the calibration behind it (see :mod:`mapping.labels.road_heading`; empty while
        ``calibration.road_heading_prior`` is off). Cached per revision."""
        return self._calibration.road_headings(self.revision)

    def depth_scale(self) -> float:
        """The detector's depth scale on this drive, self-calibrated from the poses (1.0: off;
        see :mod:`mapping.labels.depth_scale`). Cached per revision."""
        return self._calibration.depth_scale(self.revision)

    def score_scale(self) -> float:
        """The factor on the label policy's score thresholds on this drive, self-calibrated
        from the established landmarks' scores (1.0: off, or the detector's scores suit the
        thresholds; see :mod:`mapping.labels.score_scale`). Cached per revision."""
        return self._calibration.score_scale(self.revision)

    def landmarks_json(self) -> list[dict]:
        """The landmarks as JSON-ready dicts (world frame), ordered by id."""
        return [
            landmark_record.summary(self._state.landmarks[i]) for i in sorted(self._state.landmarks)
        ]

    # ------------------------------------------------------------------ the landmark index

    def _file(self, lm: Landmark) -> None:
        """Files a new or re-fused landmark: in the neighbour index, and among the established
        landmarks whose best scores measure the drive's score scale."""
        self._index.file(lm)
        self._calibration.file(lm)

    def _forget_landmark(self, lid: int) -> None:
        """Drops a landmark from the map and from both indexes (nothing recorded)."""
        self._state.landmarks.pop(lid, None)
        self._index.remove(lid)
        self._calibration.forget(lid)

    def _reindex(self, reindex: Reindex) -> None:
        """Keeps both indexes in step with what a load or a delta did to the landmarks."""
        if reindex.cleared:
            self._index.clear()
            self._calibration.clear()
        for lid in reindex.forgotten:
            self._index.remove(lid)
            self._calibration.forget(lid)
        for lm in reindex.put:
            self._file(lm)

    def _delete_landmark(self, lid: int) -> None:
        """Deletes a landmark of this map's history (recorded for the next delta)."""
        self._forget_landmark(lid)
        self._state.changes.landmark_deleted(lid)

    @staticmethod
    def _check_index(index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
            raise ValueError(f"frame index: expected an integer ≥ 0, got {index!r}")
        return int(index)

    # ------------------------------------------------------------------ association

    def _gates(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config.association
        z = np.abs(depth)
        return c.gate_along_abs + c.gate_along_rel * z, c.gate_perp_abs + c.gate_perp_rel * z

    def _observations(
        self, index: int, T_world_cam: np.ndarray, dets: list[Detection], cam_world: np.ndarray
    ) -> np.ndarray:
        """(N, N_COLUMNS) observation rows of accepted detections."""
        n = len(dets)
        rows = np.full((n, N_COLUMNS), np.nan)
        if n == 0:
            return rows
        loc_cam = np.array([d.location for d in dets], dtype=np.float64)
        loc_w, R_w = box_to_world(T_world_cam, loc_cam, np.array([d.rotation_y for d in dets]))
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
        """Whether the map takes ``det`` in (:func:`intake_refusal` says why not)."""
        return intake_refusal(det, self.config) is None

    def _associate_and_fuse(
        self,
        index: int,
        T_world_cam: np.ndarray,
        detections: Sequence[Detection],
        image: np.ndarray | None,
    ) -> FrameUpdate:
        c = self.config.association
        update = FrameUpdate(index, self.revision, landmark_ids=[None] * len(detections))
        accepted = [i for i, d in enumerate(detections) if self._accept(d)]
        update.rejected = len(detections) - len(accepted)
        dets = [detections[i] for i in accepted]
        cam_world = transform_points(T_world_cam, self.camera.center)
        rows = self._observations(index, T_world_cam, dets, cam_world)
        descs = None
        if image is not None:
            descs = [assoc.orb_descriptors(image, d.bbox, c.orb_features) for d in dets]
        candidates = [
            lid
            for lid in self._index.in_frame(index, T_world_cam, cam_world)
            if not self._state.landmarks[lid].observed_in(index)
        ]
        pairs: list[tuple[int, int]] = []
        if dets and candidates:
            pairs = self._match(index, T_world_cam, dets, rows, cam_world, candidates, descs)
        matched = dict(pairs)
        touched: list[int] = []
        for k, i in enumerate(accepted):
            if k in matched:
                lm = self._state.landmarks[candidates[matched[k]]]
                update.associated += 1
            else:
                lm = self._state.new_landmark(dets[k].type)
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
            if lid in self._state.landmarks:
                self._try_merge(lid, update, in_frame)
        return update

    def _match(
        self,
        index: int,
        T_world_cam: np.ndarray,
        dets: list[Detection],
        rows: np.ndarray,
        cam_world: np.ndarray,
        candidates: list[int],
        descs: list[np.ndarray] | None,
    ) -> list[tuple[int, int]]:
        """Global assignment of detections to candidate landmarks.

        Each landmark is tried under two hypotheses and the cheaper one counts: its fused
        pose (a static landmark, or a moving one's local motion fit) and the pose of its
        observation nearest in time. The second keeps a moving car associated while it has
        too few observations for the motion test to flag it.
        """
        lms = [self._state.landmarks[lid] for lid in candidates]
        det_boxes = np.array([d.bbox for d in dets], dtype=np.float64)
        dims = np.array([lm.dims for lm in lms])
        fused = [lm.predict(index, self._settings) for lm in lms]
        nearest = [lm.nearest_pose(index) for lm in lms]
        # The second hypothesis only matters where it differs from the first.
        apart = np.array([a[0] for a in fused]) - np.array([b[0] for b in nearest])
        differs = np.flatnonzero(np.sqrt(np.einsum("mi,mi->m", apart, apart)) > 0.5).tolist()
        # Both hypotheses' poses in one projection: the first M columns, then ``differs``.
        m = len(lms)
        iou, dist = self._evidence(
            T_world_cam, det_boxes, rows, cam_world,
            fused + [nearest[i] for i in differs], np.concatenate([dims, dims[differs]]),
        )  # fmt: skip
        evidence = [(iou[:, :m], dist[:, :m])]
        reach = np.any(evidence[0][1] <= self.descriptor_reach, axis=0)
        if differs:
            evidence.append((iou[:, m:], dist[:, m:]))
            reach[differs] |= (evidence[1][1] <= self.descriptor_reach).any(axis=0)
        sim = None
        if descs is not None:
            # Descriptors only decide pairs within reach; the others are infeasible anyway.
            sim = np.full((len(dets), len(lms)), np.nan)
            near = np.flatnonzero(reach)
            if near.size:
                banks = [lms[j].descriptors for j in near]
                sim[:, near] = assoc.descriptor_similarity_matrix(list(descs), banks)
        cost = assoc.association_costs(*evidence[0], sim, self._weights)
        if differs:
            sub_sim = None if sim is None else sim[:, differs]
            alt = assoc.association_costs(*evidence[1], sub_sim, self._weights)
            cost[:, differs] = np.minimum(cost[:, differs], alt)
        return assoc.assign(cost, self.config.association.max_cost)

    def _evidence(
        self,
        T_world_cam: np.ndarray,
        det_boxes: np.ndarray,
        rows: np.ndarray,
        cam_world: np.ndarray,
        poses: list[tuple[np.ndarray, np.ndarray]],
        dims: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(IoU, normalised 3D distance), both (N, M), of detections vs landmarks at the given
        (loc, R) poses (see :func:`~mapping.map.association.association_costs`).

        Only the landmarks within :data:`~mapping.map.association.RESCUE_REACH` of some
        detection are projected: no IoU admits a pair farther apart, so the others' IoU is
        left NaN (no 2D evidence), which leaves their costs as they were.
        """
        loc_w = np.array([p[0] for p in poses])
        gate_a, gate_p = self._gates(rows[:, OBS["depth"]])
        dist = assoc.normalised_distances(rows[:, OBS["loc"]], cam_world, loc_w, gate_a, gate_p)
        iou = np.full(dist.shape, np.nan)  # NaN: no 2D evidence
        near = np.flatnonzero((dist <= assoc.RESCUE_REACH).any(axis=0))
        if near.size:
            R_w = np.array([poses[j][1] for j in near.tolist()])
            proj = project_landmarks(
                self.camera, T_world_cam, loc_w[near], R_w, dims[near], 0.1, unclipped=False
            )
            seen = iou_2d(det_boxes, np.where(proj.visible[:, None], proj.boxes, np.nan))
            iou[:, near] = np.where(proj.visible[None, :], seen, np.nan)
        return iou, dist

    # ------------------------------------------------------------------ fusion and merging

    def _refuse(self, lid: int) -> None:
        lm = self._state.landmarks[lid]
        if lm.n_obs == 0:
            self._delete_landmark(lid)
            return
        lm.fuse(self._settings)
        self._file(lm)
        self._state.changes.landmarks.add(lid)

    def _try_merge(self, lid: int, update: FrameUpdate, in_frame: set[int]) -> None:
        """Merges ``lid`` with a never co-observed static landmark at the same place.

        ``in_frame``: the landmarks observed in the frame being added (``lid`` among them);
        they are never merge candidates, and a landmark that absorbs ``lid`` joins them.
        """
        c = self.config.association
        lm = self._state.landmarks[lid]
        if lm.status == "moving":
            return
        radius = c.merge_distance_abs + c.merge_distance_rel * lm.mean_depth
        others = [self._state.landmarks[i] for i in self._index.near(lm.anchor, radius)]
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
            self._delete_landmark(gone.id)
            for fi in gone_frames:
                f = self._state.frames.get(fi)
                if f is None or gone.id not in f.update.landmark_ids:
                    continue
                ids = f.update.landmark_ids
                f.update.landmark_ids = [keep.id if x == gone.id else x for x in ids]
                self._state.changes.frames.add(fi)
            update.landmark_ids = [keep.id if x == gone.id else x for x in update.landmark_ids]
            in_frame.add(keep.id)
            self._refuse(keep.id)
            return

    def _remove_frame_observations(self, index: int) -> None:
        ids = self._state.frames[index].update.landmark_ids
        for lid in sorted({x for x in ids if x is not None}):
            lm = self._state.landmarks.get(lid)
            if lm is not None and lm.observed_in(index):
                lm.remove_frame(index)
                self._refuse(lid)
