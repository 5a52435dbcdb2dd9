"""Adding frames to a session — one frame or a batch — in one transaction.

A request's frames are all checked first (:func:`~service.frame_step.check_frame`: a bad
frame is a 422 naming it, and nothing is done); frames the store holds already are answered
from it (``replayed``; a different frame under a stored index is a 409); the others go, in
order, through the per-frame step (:class:`~service.frame_step.FrameStep`) under the
session's lock and are committed together — their rows, detections and the map delta they
made, in one transaction — before any of them is answered. A commit that loses a race to
another process redoes the map update on the fresh map (the detections are kept).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from mapping.contracts.detections import Detection
from mapping.geometry.camera import Camera
from mapping.landmark_map import LandmarkMap
from mapping.map.config import MapConfig
from service.errors import Conflict, InvalidInput, NotReady, ResourceNotFound, ServiceError
from service.frame_step import (
    CheckedFrame,
    Detected,
    FrameInput,
    FrameStep,
    Prepared,
    check_frame,
)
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

__all__ = ["FrameResult", "SessionFrames", "defers_labels"]

_MAX_COMMIT_RETRIES = 20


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


@contextmanager
def _naming(prefix: str) -> Iterator[None]:
    """Errors raised inside name their field under ``prefix`` (``frames[3].``)."""
    try:
        yield
    except ServiceError as exc:
        if prefix:
            exc.field = f"{prefix}{exc.field}" if exc.field else prefix.rstrip(".")
        raise


def _labels_of(
    landmark_map: LandmarkMap, indices: list[int]
) -> tuple[dict[int, list[Detection]], float]:
    """({index: labels}, seconds it took)."""
    start = time.perf_counter()
    labels = {i: landmark_map.labels_for_frame(i) for i in indices}
    return labels, time.perf_counter() - start


class SessionFrames:
    """The frame writes of :class:`~service.sessions.SessionService` (see module doc).

    Args:
        store: the store.
        registry: the model registry (the tenant's active model, its fallback).
        metrics: where frames and stage times are counted.
        maps: the sessions' cached maps and locks.
        io: threads for blob writes and the labels computed beside a commit.
    """

    def __init__(
        self,
        store: Store,
        registry: ModelRegistry,
        metrics: Metrics,
        maps: SessionMaps,
        io: ThreadPoolExecutor,
    ):
        self.store, self.registry, self.metrics = store, registry, metrics
        self._maps, self._io = maps, io

    def add(
        self, record: SessionRecord, frames: Sequence[FrameInput], background: bool, batch: bool
    ) -> list[FrameResult]:
        """Adds ``frames`` (in order) to the session of ``record``; answers each, in order.

        Args:
            background: a drive-log job's frames: committed without their labels.
            batch: errors name a frame's fields ``frames[i].…`` (else as a single frame's).
        """
        start = time.perf_counter()
        camera = Camera.from_dict(record.camera)
        options = SessionOptions.from_store(record.options)
        names = [f"frames[{i}]." if batch else "" for i in range(len(frames))]
        checked = self._checked(frames, camera, names)
        stored = self._stored(record.id, names, checked)
        new = [(n, c) for n, c in zip(names, checked, strict=True) if c.index not in stored]
        results: dict[int, FrameResult] = {}
        if new:
            step = FrameStep(
                camera, lambda image: self._detect(record.tenant, image, camera, options)
            )
            results = self._commit(record.id, new, step, not background, start)
        missing = [c.index for c in checked if c.index not in results]
        if missing:  # stored before, or by a concurrent identical request meanwhile
            results.update(self._replayed(record.id, options, missing))
        return [results[c.index] for c in checked]

    def _checked(
        self, frames: Sequence[FrameInput], camera: Camera, names: list[str]
    ) -> list[CheckedFrame]:
        checked: list[CheckedFrame] = []
        first: dict[int, int] = {}
        for position, (name, frame) in enumerate(zip(names, frames, strict=True)):
            with _naming(name):
                checked.append(check_frame(frame, camera))
                if frame.index in first:
                    raise InvalidInput(f"repeats frames[{first[frame.index]}].index", "index")
            first[frame.index] = position
        return checked

    def _stored(
        self, session_id: str, names: list[str], frames: list[CheckedFrame]
    ) -> dict[int, FrameRecord]:
        """The stored frames among ``frames``, each the same request (else a 409)."""
        stored = self.store.get_frames(session_id, [f.index for f in frames])
        for name, frame in zip(names, frames, strict=True):
            existing = stored.get(frame.index)
            if existing is not None and existing.request_hash != frame.request_hash:
                raise Conflict(
                    f"frame {frame.index} already exists with different content "
                    "(retries must repeat the same request)",
                    f"{name}index",
                )
        return stored

    def _detect(
        self, tenant: str, image: np.ndarray, camera: Camera, options: SessionOptions
    ) -> Detected:
        """The tenant's active model on ``image``.

        The detector is held to the end: a swap cannot drop the frame. A model that fails
        at run time is marked failed (the tenant's previous model becomes active again) and
        the frame is detected once more with that one; NotReady when none is left.
        """
        for _ in range(3):
            detector = self.registry.get(tenant)
            try:
                detections, run_s, wait_s = detector.detect(
                    image, camera, options.score_threshold, options.nms_iou
                )
            except Exception as exc:  # the image was validated: the model is at fault
                self.registry.fail(detector.version, exc)
                self.metrics.model_failures.inc()
                continue
            spans = {"model_run": run_s, "inference_wait": wait_s}
            return Detected(detections, "model", detector.version, spans)
        raise NotReady("the tenant's models failed at run time; upload or activate another")

    def _commit(
        self,
        session_id: str,
        new: list[tuple[str, CheckedFrame]],
        step: FrameStep,
        with_labels: bool,
        start: float,
    ) -> dict[int, FrameResult]:
        """The step for each of ``new`` (named ``(prefix, frame)``) on the session's map,
        then ONE commit; retried on a newer map when another process committed first.

        Returns:
            The committed frames' answers by index: none of them when a concurrent
            identical request committed them all first.
        """
        known: dict[int, Detected] = {}
        blobs: dict[int, Future] = {}  # each image's durable write, started once it decoded
        with self._maps.lock(session_id):
            for _ in range(_MAX_COMMIT_RETRIES):
                stored = self._stored(session_id, [n for n, _ in new], [f for _, f in new])
                todo = [(n, f) for n, f in new if f.index not in stored]
                pending = [f for _, f in todo]
                if not pending:
                    return {}
                version, landmark_map = self._maps.get(session_id)
                self._maps.drop(session_id)  # mutated below: only re-cached on success
                for (name, frame), prepared in zip(
                    todo, self._prepared(step, todo, known), strict=True
                ):
                    with _naming(name):
                        known[frame.index] = step.advance(landmark_map, frame, prepared.result())
                    if frame.image is not None and frame.index not in blobs:
                        blobs[frame.index] = self._io.submit(self.store.put_blob, frame.image)
                try:
                    return self._write(
                        session_id, version, landmark_map, pending, known, blobs, with_labels,
                        start,
                    )  # fmt: skip
                except VersionConflict:  # the map is dropped; redo on fresh state
                    self.metrics.conflicts.inc()
                except BlobMissing:  # a deletion removed one of the images meanwhile
                    blobs = {f.index: self._io.submit(self.store.put_blob, f.image)
                             for f in pending if f.image is not None}  # fmt: skip
                except NotFound:
                    raise ResourceNotFound(
                        f"unknown session {session_id!r}", "session_id"
                    ) from None
            raise Conflict("the session is too busy; retry the frame", "session_id")

    def _prepared(
        self, step: FrameStep, todo: list[tuple[str, CheckedFrame]], known: dict[int, Detected]
    ) -> Iterator[Future[Prepared]]:
        """Each frame's :meth:`FrameStep.prepare` (decode, detect), started one frame ahead
        in another thread: the next frame is decoded and detected while the map takes this
        one (onnxruntime and OpenCV release the GIL), at most one decoded image ahead. A
        frame without an image has nothing to decode or detect: it is prepared here (a
        thread would only take the GIL from the map)."""

        def start(frame: CheckedFrame) -> Future[Prepared]:
            if frame.image is not None:
                return self._io.submit(step.prepare, frame, known.get(frame.index))
            done: Future[Prepared] = Future()
            done.set_result(step.prepare(frame, known.get(frame.index)))
            return done

        ahead: Future[Prepared] | None = None
        for i, (_, frame) in enumerate(todo):
            current = ahead or start(frame)
            ahead = start(todo[i + 1][1]) if i + 1 < len(todo) else None
            yield current

    def _write(
        self,
        session_id: str,
        version: int,
        landmark_map: LandmarkMap,
        frames: list[CheckedFrame],
        known: dict[int, Detected],
        blobs: dict[int, Future],
        with_labels: bool,
        start: float,
    ) -> dict[int, FrameResult]:
        """The commit of ``frames`` (their map update done) and their answers.

        The images are durable before the rows that name them; the frames' labels are
        computed in another thread while the commit is written (they only read the map).
        """
        delta = landmark_map.take_delta()  # only what these frames changed
        t_map = time.perf_counter()
        for blob in blobs.values():
            blob.result()
        t_durable = time.perf_counter()
        rows = [FrameStep.row(session_id, f, known[f.index]) for f in frames]
        deferred = with_labels and defers_labels(landmark_map.config)
        labels_job = None
        if with_labels and not deferred:
            labels_job = self._io.submit(_labels_of, landmark_map, [f.index for f in frames])
        try:
            new_version = self.store.commit_frames(session_id, version, rows, delta)
        except BaseException:
            if labels_job is not None:
                labels_job.result()  # not left reading a map that is dropped
            raise
        labels, labels_s = labels_job.result() if labels_job is not None else ({}, None)
        t_end = time.perf_counter()
        self._maps.put(session_id, new_version, landmark_map)
        shared = {"durable_wait": t_durable - t_map, "commit": t_end - t_durable,
                  "total": t_end - start}  # fmt: skip
        if labels_s is not None:
            shared["labels"] = labels_s
        self._observe(frames, known, shared)
        return {
            f.index: FrameResult(
                session_id,
                f.index,
                landmark_map.revision,
                list(known[f.index].detections),
                labels.get(f.index, []),
                known[f.index].source,
                known[f.index].model_version,
                replayed=False,
                labels_deferred=deferred,
            )
            for f in frames
        }

    def _observe(
        self, frames: list[CheckedFrame], known: dict[int, Detected], shared: dict[str, float]
    ) -> None:
        """Stage times per frame: each frame's own, and its share of the request's."""
        stages = self.metrics.frame_stage_seconds
        for f in frames:
            detected = known[f.index]
            for stage, seconds in detected.spans.items():
                stages.labels(stage).observe(seconds)
            for stage, seconds in shared.items():
                stages.labels(stage).observe(seconds / len(frames))
            self.metrics.frames.labels(detected.source, "committed").inc()

    def _replayed(
        self, session_id: str, options: SessionOptions, indices: list[int]
    ) -> dict[int, FrameResult]:
        """Stored frames answered from the store, with their labels now."""
        rows = self.store.get_frames(session_id, indices)
        if len(rows) < len(indices):  # the session was deleted meanwhile
            raise ResourceNotFound(f"unknown session {session_id!r}", "session_id")
        deferred = defers_labels(options.map_config())
        if deferred:
            revision, labels = self.store.get_session(session_id).map_revision, {}
        else:
            with self._maps.lock(session_id):
                _, landmark_map = self._maps.get(session_id)
                revision = landmark_map.revision
                labels = {i: landmark_map.labels_for_frame(i) for i in indices}
        results = {}
        for i in indices:
            row = rows[i]
            self.metrics.frames.labels(row.source, "replayed").inc()
            results[i] = FrameResult(
                session_id,
                i,
                revision,
                [Detection.from_dict(d) for d in row.detections],
                labels.get(i, []),
                row.source,
                row.model_version,
                replayed=True,
                labels_deferred=deferred,
            )
        return results
