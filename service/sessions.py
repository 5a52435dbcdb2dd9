"""Sessions: the domain logic of the labeling service (no FastAPI here).

A session is one camera's stream of frames and its landmark map. Adding a frame — or a batch
of frames — runs the detector (or takes the fleet's precomputed detections), updates the map
and commits the frames, their detections and the map delta they produced (the parts of the
map they changed) in one store transaction; only then are they acknowledged
(:mod:`service.session_frames`, through the one per-frame step of :mod:`service.frame_step`).

Workers keep no session state that is not in the store: the in-memory map of a session is a
cache keyed by the session's store version and is reloaded whenever another worker (thread or
process) has committed since. Frames of one session are serialised by a per-session lock in this
process and, across processes, by the store's version check (:class:`~service.store.
VersionConflict` → refresh and redo the map update). A cached map that another worker has
moved on is brought up to date with the map rows written since its version (cost: what
changed, not the session size); only a first touch or a re-run reloads the whole map.
"""

from __future__ import annotations

import builtins  # "list" in the class below names SessionService.list
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.landmark_map import LandmarkMap
from mapping.review.review import Review
from service.errors import Conflict, ResourceNotFound
from service.frame_step import FrameInput
from service.metrics import Metrics
from service.models import ModelRegistry
from service.schemas import SessionOptions
from service.session_frames import FrameResult, SessionFrames
from service.session_maps import SessionMaps
from service.session_reviews import SessionReviews
from service.store import FrameRecord, NotFound, SessionRecord, Store

__all__ = ["FrameInput", "FrameResult", "SessionService"]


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
        self._frames = SessionFrames(store, registry, self.metrics, self._maps, self._io)
        self.reviews = SessionReviews(store, self._maps)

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
            background: True for the drive-log worker (allowed while ``processing``; the
                answer has no labels: nobody reads it, they are computed when asked for).

        Raises:
            ResourceNotFound: unknown session.
            Conflict: the session is closed/processing, or this index already holds a
                different frame (an identical retry is answered from the store instead).
            InvalidInput: naming the field (pose, image, detections, index).
            NotReady: no model is available and no detections were given.
        """
        return self.add_frames(tenant, session_id, [frame], background, batch=False)[0]

    def add_frames(
        self,
        tenant: str,
        session_id: str,
        frames: Sequence[FrameInput],
        background: bool = False,
        batch: bool = True,
    ) -> builtins.list[FrameResult]:
        """Adds a batch of frames in ONE commit (:mod:`service.session_frames`): all of them
        durable, or none; each answered as :meth:`add_frame` answers it, in order.

        Args:
            batch: errors name a frame's fields ``frames[i].…`` (False: a lone frame's).

        Raises:
            As :meth:`add_frame`; InvalidInput and Conflict name the frame
            (``frames[3].T_world_cam``, ``frames[0].index``), and then nothing is committed.
        """
        record = self.get(tenant, session_id)
        allowed = {"open", "processing"} if background else {"open"}
        if record.status not in allowed:
            raise Conflict(f"session is {record.status}; frames are not accepted", "session_id")
        results = self._frames.add(record, frames, background, batch)
        if background or all(r.labels_deferred or not r.labels for r in results):
            return results
        return self.reviews.corrected(session_id, results)

    def frame(self, tenant: str, session_id: str, index: int) -> FrameRecord:
        self.get(tenant, session_id)
        try:
            return self.store.get_frame(session_id, index)
        except NotFound:
            raise ResourceNotFound(f"unknown frame {index}", "index") from None

    def frame_indices(self, tenant: str, session_id: str) -> builtins.list[int]:
        self.get(tenant, session_id)
        return self.store.frame_indices(session_id)

    def labels(
        self, tenant: str, session_id: str, index: int
    ) -> tuple[int, int, builtins.list[Detection]]:
        """(review revision, map revision, labels) of a frame, corrections applied."""
        self.frame(tenant, session_id, index)
        return self.reviews.read(
            session_id, lambda version, review: (version, review.map.revision, review.labels(index))
        )

    def all_labels(
        self, tenant: str, session_id: str
    ) -> tuple[int, int, builtins.list[FrameRecord], dict[int, builtins.list[Detection]], Review]:
        """One consistent snapshot: (review revision, map revision, frames, labels of every
        frame with the corrections applied, the review)."""
        self.get(tenant, session_id)

        def read(version: int, review: Review) -> tuple:
            frames = list(self.store.iter_frames(session_id))
            labels = {f.index: review.labels(f.index) for f in frames}
            return version, review.map.revision, frames, labels, review

        return self.reviews.read(session_id, read)

    def landmarks(self, tenant: str, session_id: str) -> tuple[int, builtins.list[dict[str, Any]]]:
        """(map revision, the landmark map as JSON-ready dicts)."""
        self.get(tenant, session_id)
        with self._maps.lock(session_id):
            _, landmark_map = self._maps.get(session_id)
            return landmark_map.revision, landmark_map.landmarks_json()

    def replace_all(
        self,
        session_id: str,
        expected_version: int,
        rows: builtins.list[FrameRecord],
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
                replace_all=True,
            )
            self._maps.put(session_id, new_version, landmark_map)

    def iter_frame_images(
        self, frames: Sequence[FrameRecord]
    ) -> Iterator[tuple[FrameRecord, bytes]]:
        for frame in frames:
            if frame.image_sha is not None:
                yield frame, self.store.get_blob(frame.image_sha)
