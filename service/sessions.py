"""Sessions: the domain logic of the labeling service (no FastAPI here).

A session is one camera's stream of frames and its landmark map. Adding a frame runs the
detector (or takes the fleet's precomputed detections), updates the map and commits the frame,
its detections and the map delta it produced (the parts of the map it changed) in one store
transaction; only then is it acknowledged.

Workers keep no session state that is not in the store: the in-memory map of a session is a
cache keyed by the session's store version and is reloaded whenever another worker (thread or
process) has committed since. Frames of one session are serialised by a per-session lock in this
process and, across processes, by the store's version check (:class:`~service.store.
VersionConflict` → refresh and redo the map update). A cached map that another worker has
moved on is brought up to date with the map rows written since its version (cost: what
changed, not the session size); only a first touch or a re-run reloads the whole map.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.geometry.transforms import is_rigid
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.errors import Conflict, InvalidInput, NotReady, ResourceNotFound
from service.images import decode_image
from service.metrics import Metrics
from service.models import ModelRegistry
from service.schemas import SessionOptions
from service.session_maps import SessionMaps
from service.store import (
    BlobMissing,
    FrameRecord,
    NotFound,
    SessionRecord,
    Store,
    VersionConflict,
)

__all__ = [
    "FrameInput",
    "FrameResult",
    "SessionService",
    "parse_pose",
]

_MAX_COMMIT_RETRIES = 20
_MAX_TRANSLATION = 1e7  # metres: beyond this a pose is garbage, not a drive


def parse_pose(values: Sequence[float], field: str = "T_world_cam") -> np.ndarray:
    """12 (row-major 3×4) or 16 (row-major 4×4) numbers → a rigid (4, 4) transform.

    Raises:
        InvalidInput: naming ``field`` for a wrong count, NaN/Inf or a non-rigid matrix.
    """
    array = np.asarray(values, dtype=np.float64).ravel()
    if array.size not in (12, 16):
        raise InvalidInput(f"expected 12 or 16 numbers, got {array.size}", field)
    if not np.all(np.isfinite(array)):
        raise InvalidInput("contains NaN or Inf", field)
    T = np.eye(4)
    T[: array.size // 4] = array.reshape(-1, 4)
    if not is_rigid(T, tol=1e-3):
        raise InvalidInput("not a rigid transform (R must be a rotation, last row 0 0 0 1)", field)
    if np.abs(T[:3, 3]).max() > _MAX_TRANSLATION:
        raise InvalidInput(f"translation beyond ±{_MAX_TRANSLATION:g} m", field)
    return T


@dataclass(frozen=True)
class FrameInput:
    """One frame as received.

    Attributes:
        index: frame index (≥ 0) in the session.
        timestamp: seconds.
        T_world_cam: 12 or 16 numbers (validated by :func:`parse_pose`).
        image: JPEG/PNG bytes or None.
        detections: precomputed (fleet-side) detections, or None to run the model.
    """

    index: int
    timestamp: float
    T_world_cam: Sequence[float]
    image: bytes | None = None
    detections: Sequence[Detection] | None = None


@dataclass(frozen=True)
class FrameResult:
    """What a frame request returns: its detections and its labels at ``revision``."""

    session_id: str
    index: int
    revision: int
    detections: list[Detection]
    labels: list[Detection]
    source: str
    model_version: str | None
    replayed: bool  # True: an identical earlier request had already committed this frame
    labels_deferred: bool = False  # True: not computed with the frame (see defers_labels)


def defers_labels(config: MapConfig) -> bool:
    """Whether a streamed frame's answer leaves its labels out (``labels_deferred``).

    With ``existence.enabled`` every revision's labels re-collect each landmark's evidence
    over every frame of the session, so computing them with each frame would make a frame
    cost more the longer the session (727 ms of CPU at frame 600 of
    ``bench/track_length.py``'s drive, against 8.5 without). Such a session's frames are
    committed with the map update alone; their labels are computed when asked for
    (``GET …/labels``), once per map revision.
    """
    return config.existence.enabled


def _timed(fn, *args):
    """(fn(*args), seconds it took)."""
    start = time.perf_counter()
    return fn(*args), time.perf_counter() - start


def _request_hash(index: int, timestamp: float, T: np.ndarray, image_sha: str | None, dets) -> str:
    # The keys are part of every stored request hash: renaming one ("pose") would turn an
    # identical retry of a frame committed before into a 409.
    payload = {
        "index": index,
        "timestamp": timestamp,
        "pose": T.ravel().tolist(),
        "image": image_sha,
        "detections": None if dets is None else [d.as_dict() for d in dets],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def _checked(
    frame: FrameInput, camera: Camera
) -> tuple[np.ndarray, np.ndarray | None, str | None, str | None]:
    """Validates a frame against its session camera.

    Returns:
        (T_world_cam (4, 4), decoded image (H, W, 3) or None, 'png'/'jpg' or None, SHA-256 of
        the image bytes or None).

    Raises:
        InvalidInput: naming the field at fault.
    """
    if frame.index < 0:
        raise InvalidInput("must be ≥ 0", "index")
    if not np.isfinite(frame.timestamp):
        raise InvalidInput("must be finite", "timestamp")
    T_world_cam = parse_pose(frame.T_world_cam)
    for i, det in enumerate(frame.detections or ()):
        if not det.is_finite():
            raise InvalidInput("contains NaN or Inf", f"detections[{i}]")
    if frame.image is None:
        if frame.detections is None:
            raise InvalidInput("an image is required when no detections are given", "image")
        return T_world_cam, None, None, None
    # The header's size is checked before decoding: a pixel bomb is never allocated.
    image, ext = decode_image(frame.image, (camera.width, camera.height))
    return T_world_cam, image, ext, hashlib.sha256(frame.image).hexdigest()


class SessionService:
    """Create/list/close/delete sessions, add frames, read labels and maps.

    Args:
        store: the embedded store.
        registry: the model registry (hot-swappable active model per tenant).
        metrics: where to count frames and stage latencies.
        map_cache_size: session maps kept in memory (a cache; the store is the truth).
        lock_timeout_s: longest wait for a session's lock before a request gives up (Busy).
    """

    def __init__(
        self,
        store: Store,
        registry: ModelRegistry,
        metrics: Metrics | None = None,
        map_cache_size: int = 64,
        lock_timeout_s: float = 30.0,
    ):
        self.store = store
        self.registry = registry
        self.metrics = metrics or Metrics()
        self._maps = SessionMaps(store, self.metrics, map_cache_size, lock_timeout_s)
        self._io = ThreadPoolExecutor(max_workers=8, thread_name_prefix="selfsup3d-blob")

    # -- sessions ---------------------------------------------------------------------------

    def create(
        self,
        tenant: str,
        name: str,
        camera: Camera,
        options: SessionOptions | None = None,
        kind: str = "stream",
        status: str = "open",
        frames_expected: int | None = None,
        job: dict[str, Any] | None = None,
    ) -> SessionRecord:
        """Creates a session (``options``: default :class:`SessionOptions`).

        Raises:
            InvalidInput: on ``options.map``, for settings the map's checks refuse.
        """
        options = options or SessionOptions()
        config = options.map_config()
        initial = LandmarkMap(camera, config).take_delta(full=True)
        return self.store.create_session(
            uuid.uuid4().hex,
            tenant,
            name,
            kind,
            status,
            camera.as_dict(),
            options.as_store(config),
            initial,
            frames_expected,
            job,
        )

    def get(self, tenant: str, session_id: str) -> SessionRecord:
        """The session, or ResourceNotFound — also for another tenant's session."""
        try:
            record = self.store.get_session(session_id)
        except NotFound:
            record = None
        if record is None or record.tenant != tenant:
            raise ResourceNotFound(f"unknown session {session_id!r}", "session_id")
        return record

    def list(self, tenant: str) -> list[SessionRecord]:
        return self.store.list_sessions(tenant)

    def close(self, tenant: str, session_id: str) -> SessionRecord:
        record = self.get(tenant, session_id)
        if record.status == "processing":
            raise Conflict("session is being processed in the background", "session_id")
        return self.store.update_session(session_id, status="closed")

    def delete(self, tenant: str, session_id: str) -> None:
        self.get(tenant, session_id)
        with self._maps.lock(session_id):
            self.store.delete_session(session_id)
            self._maps.drop(session_id)

    # -- frames -----------------------------------------------------------------------------

    def add_frame(
        self, tenant: str, session_id: str, frame: FrameInput, background: bool = False
    ) -> FrameResult:
        """Detects (or takes the given detections), updates the map, commits; see module doc.

        Args:
            tenant: the caller's tenant.
            session_id: the session.
            frame: the frame.
            background: True for the drive-log worker (allowed while ``processing``).

        Raises:
            ResourceNotFound: unknown session.
            Conflict: the session is closed/processing, or this index already holds a
                different frame (an identical retry is answered from the store instead).
            InvalidInput: naming the field (pose, image, detections, index).
            NotReady: no model is available and no detections were given.
        """
        t_start = time.perf_counter()
        record = self.get(tenant, session_id)
        allowed = {"open", "processing"} if background else {"open"}
        if record.status not in allowed:
            raise Conflict(f"session is {record.status}; frames are not accepted", "session_id")
        camera = Camera.from_dict(record.camera)
        T_world_cam, image, ext, image_sha = _checked(frame, camera)
        request_hash = _request_hash(
            frame.index, frame.timestamp, T_world_cam, image_sha, frame.detections
        )
        replay = self._replay(tenant, session_id, frame.index, request_hash)
        if replay is not None:
            return replay
        t_decoded = time.perf_counter()
        # The image's durable write (fsync) is I/O: overlap it with inference; the commit
        # below waits for it, so the bytes are on disk before the row that references them.
        blob = self._io.submit(self.store.put_blob, frame.image) if frame.image else None

        run_s = wait_s = 0.0
        if frame.detections is not None:
            detections, source, version = list(frame.detections), "precomputed", None
        else:
            detector, (detections, run_s, wait_s) = self._detect(tenant, image, camera, record)
            source, version = "model", detector.version
        t_inferred = time.perf_counter()
        if blob is not None:
            blob.result()
        t_durable = time.perf_counter()
        row = FrameRecord(
            session_id=session_id,
            index=frame.index,
            timestamp=float(frame.timestamp),
            T_world_cam=T_world_cam.ravel().tolist(),
            image_sha=image_sha,
            image_ext=ext,
            detections=[d.as_dict() for d in detections],
            source=source,
            model_version=version,
            request_hash=request_hash,
            created=time.time(),
        )
        # A background job's frames need no labels in their answer (nobody reads it): they are
        # computed when asked for, once per map revision, not at every frame of the drive.
        result, spans = self._commit(session_id, row, T_world_cam, detections, image, frame.image,
                                     with_labels=not background)  # fmt: skip
        if result.replayed:
            return result
        t_end = time.perf_counter()
        stages = self.metrics.frame_stage_seconds
        stages.labels("decode").observe(t_decoded - t_start)
        stages.labels("inference").observe(t_inferred - t_decoded)
        if source == "model":
            stages.labels("model_run").observe(run_s)  # onnxruntime alone
            stages.labels("inference_wait").observe(wait_s)  # for an inference slot
        stages.labels("durable_wait").observe(t_durable - t_inferred)
        for stage, seconds in spans.items():
            stages.labels(stage).observe(seconds)
        stages.labels("total").observe(t_end - t_start)
        self.metrics.frames.labels(source, "committed").inc()
        return result

    def _detect(self, tenant: str, image: np.ndarray, camera: Camera, record: SessionRecord):
        """(detector, its detect() result) with the tenant's active model.

        The detector is held to the end: a swap cannot drop the frame. A model that fails
        at run time is marked failed (the tenant's previous model becomes active again) and
        the frame is detected once more with that one; NotReady when none is left.
        """
        options = SessionOptions.from_store(record.options)
        for _ in range(3):
            detector = self.registry.get(tenant)
            try:
                return detector, detector.detect(
                    image, camera, options.score_threshold, options.nms_iou
                )
            except Exception as exc:  # the image was validated: the model is at fault
                self.registry.fail(detector.version, exc)
                self.metrics.model_failures.inc()
        raise NotReady("the tenant's models failed at run time; upload or activate another")

    def _replay(self, tenant: str, session_id: str, index: int, request_hash: str):
        try:
            existing = self.store.get_frame(session_id, index)
        except NotFound:
            return None
        if existing.request_hash != request_hash:
            raise Conflict(
                f"frame {index} already exists with different content "
                "(retries must repeat the same request)",
                "index",
            )
        record = self.get(tenant, session_id)
        deferred = defers_labels(SessionOptions.from_store(record.options).map_config())
        if deferred:
            revision, labels = record.map_revision, []
        else:
            revision, labels = self.labels(tenant, session_id, index)
        self.metrics.frames.labels(existing.source, "replayed").inc()
        return FrameResult(
            session_id,
            index,
            revision,
            [Detection.from_dict(d) for d in existing.detections],
            labels,
            existing.source,
            existing.model_version,
            replayed=True,
            labels_deferred=deferred,
        )

    def _commit(
        self, session_id, row, T_world_cam, detections, image, image_bytes=None, with_labels=True
    ):
        """Map update + durable commit under the session lock.

        Returns:
            (result, {stage: seconds}) with the stages ``map`` (association, fusion, delta),
            ``commit`` (until the transaction is durable) and ``labels`` (the frame's labels,
            computed in another thread while the commit is written; with ``with_labels``
            false none are computed, and the result has no labels).
        """
        with self._maps.lock(session_id):
            for _ in range(_MAX_COMMIT_RETRIES):
                try:
                    existing = self.store.get_frame(session_id, row.index)
                except NotFound:
                    existing = None
                if existing is not None:  # a concurrent identical request won the race
                    break
                version, landmark_map = self._maps.get(session_id)
                self._maps.drop(session_id)  # mutated below: only re-cached on success
                t0 = time.perf_counter()
                try:
                    landmark_map.add_frame(row.index, T_world_cam, detections, image)
                except ValueError as exc:
                    raise InvalidInput(f"rejected by the landmark map: {exc}", "frame") from None
                # Only what this frame changed (the cached map's earlier changes are stored).
                delta = landmark_map.take_delta()
                t1 = time.perf_counter()
                # The frame's labels only read the updated map: compute them while this
                # thread writes the commit (SQLite and the fsync release the GIL).
                labels_job = None
                deferred = with_labels and defers_labels(landmark_map.config)
                if with_labels and not deferred:
                    labels_job = self._io.submit(_timed, landmark_map.labels_for_frame, row.index)
                try:
                    new_version = self.store.commit_frames(
                        session_id, version, [row], delta, landmark_map.revision
                    )
                except VersionConflict:  # the map is dropped; redo on fresh state
                    self.metrics.conflicts.inc()
                    continue
                except BlobMissing:  # a deletion removed the same image meanwhile
                    if labels_job is not None:
                        labels_job.result()
                    self.store.put_blob(image_bytes)
                    continue
                except NotFound:
                    raise ResourceNotFound(
                        f"unknown session {session_id!r}", "session_id"
                    ) from None
                labels, labels_s = labels_job.result() if labels_job is not None else ([], None)
                t2 = time.perf_counter()
                self._maps.put(session_id, new_version, landmark_map)
                result = FrameResult(
                    session_id,
                    row.index,
                    landmark_map.revision,
                    list(detections),
                    labels,
                    row.source,
                    row.model_version,
                    replayed=False,
                    labels_deferred=deferred,
                )
                spans = {"map": t1 - t0, "commit": t2 - t1}
                if labels_s is not None:
                    spans["labels"] = labels_s
                return result, spans
            else:
                raise Conflict("the session is too busy; retry the frame", "session_id")
        tenant = self.store.get_session(session_id).tenant
        result = self._replay(tenant, session_id, row.index, row.request_hash)
        return result, {}

    def frame(self, tenant: str, session_id: str, index: int) -> FrameRecord:
        self.get(tenant, session_id)
        try:
            return self.store.get_frame(session_id, index)
        except NotFound:
            raise ResourceNotFound(f"unknown frame {index}", "index") from None

    def frame_indices(self, tenant: str, session_id: str) -> list[int]:
        self.get(tenant, session_id)
        return self.store.frame_indices(session_id)

    def labels(self, tenant: str, session_id: str, index: int) -> tuple[int, list[Detection]]:
        """(map revision, labels) of a frame at the session's current map."""
        self.frame(tenant, session_id, index)
        with self._maps.lock(session_id):
            _, landmark_map = self._maps.get(session_id)
            return landmark_map.revision, landmark_map.labels_for_frame(index)

    def all_labels(
        self, tenant: str, session_id: str
    ) -> tuple[int, list[FrameRecord], dict[int, list[Detection]]]:
        """One consistent snapshot: (revision, frames, labels of every frame)."""
        self.get(tenant, session_id)
        with self._maps.lock(session_id):
            _, landmark_map = self._maps.get(session_id)
            frames = list(self.store.iter_frames(session_id))
            labels = {f.index: landmark_map.labels_for_frame(f.index) for f in frames}
            return landmark_map.revision, frames, labels

    def landmarks(self, tenant: str, session_id: str) -> tuple[int, list[dict[str, Any]]]:
        """(map revision, the landmark map as JSON-ready dicts)."""
        self.get(tenant, session_id)
        with self._maps.lock(session_id):
            _, landmark_map = self._maps.get(session_id)
            return landmark_map.revision, landmark_map.landmarks_json()

    def replace_all(
        self,
        session_id: str,
        expected_version: int,
        rows: list[FrameRecord],
        landmark_map: LandmarkMap,
    ) -> None:
        """Commits a re-run: every frame's new detections and the rebuilt map, atomically."""
        with self._maps.lock(session_id):
            self._maps.drop(session_id)
            new_version = self.store.commit_frames(
                session_id,
                expected_version,
                rows,
                landmark_map.take_delta(full=True),
                landmark_map.revision,
                replace_all=True,
            )
            self._maps.put(session_id, new_version, landmark_map)

    def iter_frame_images(
        self, frames: Sequence[FrameRecord]
    ) -> Iterator[tuple[FrameRecord, bytes]]:
        for frame in frames:
            if frame.image_sha is not None:
                yield frame, self.store.get_blob(frame.image_sha)
