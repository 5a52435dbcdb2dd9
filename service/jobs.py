"""Background jobs: processing uploaded drive logs and re-running sessions with a new model.

A job is described in the session row (``sessions.job``), so it survives a restart: the runner
resumes every pending job at start-up, and a drive log skips the frames already committed.
The session stays ``processing`` while its job runs; frames from clients are refused then.
"""

from __future__ import annotations

import logging
import shutil
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from mapping.detections import Detection
from mapping.geometry import Camera
from mapping.landmarks import LandmarkMap
from service.drive_logs import extract_archive, find_image, read_drive_log
from service.errors import Conflict, ServiceError
from service.images import decode_image
from service.sessions import FrameInput, SessionService, build_map_config
from service.store import NotFound, SessionRecord, VersionConflict

__all__ = ["JobRunner"]

log = logging.getLogger("selfsup3d.service.jobs")
_PROGRESS_EVERY = 10


class JobRunner:
    """Runs session jobs on a small thread pool.

    Args:
        sessions: the session service (its store holds the job descriptions).
        workers: concurrent jobs.
    """

    def __init__(self, sessions: SessionService, workers: int = 1):
        self.sessions = sessions
        self.store = sessions.store
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="selfsup3d-job")
        self._stop = threading.Event()
        self._active: set[str] = set()
        self._guard = threading.Lock()

    def submit(self, session_id: str) -> None:
        with self._guard:
            if session_id in self._active:
                return
            self._active.add(session_id)
        self.sessions.metrics.jobs.inc()
        self._pool.submit(self._run, session_id)

    def rerun(self, tenant: str, session_id: str, model_version: str | None) -> SessionRecord:
        """Queues a re-run of a session with ``model_version`` (default: the active model).

        Raises:
            ResourceNotFound: unknown session or model version.
            Conflict: the session is already being processed.
            NotReady: no model at all.
        """
        record = self.sessions.get(tenant, session_id)
        if record.status == "processing":
            raise Conflict("the session is already being processed", "session_id")
        version = self.sessions.registry.get(tenant, model_version).version
        job = {"type": "rerun", "model_version": version, "resume_status": record.status}
        record = self.store.update_session(session_id, status="processing", job=job)
        self.submit(session_id)
        return record

    def resume_pending(self) -> int:
        """Re-queues the jobs of every session that still has one; returns how many."""
        pending = self.store.sessions_with_jobs()
        for record in pending:
            self.submit(record.id)
        return len(pending)

    def shutdown(self) -> None:
        self._stop.set()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def _run(self, session_id: str) -> None:
        job: dict[str, Any] = {}
        try:
            record = self.store.get_session(session_id)
            job = record.job or {}
            if job.get("type") == "drive_log":
                self._drive_log(record.tenant, session_id, job)
            elif job.get("type") == "rerun":
                self._rerun(record.tenant, session_id, job)
            else:
                self.store.update_session(session_id, job=None)
        except NotFound:  # deleted while queued or running: its drive log goes too
            if job.get("dir"):
                shutil.rmtree(Path(job["dir"]), ignore_errors=True)
        except ServiceError as exc:
            where = f"{exc.field}: " if exc.field else ""
            self._fail(session_id, f"{where}{exc.message}")
        except Exception as exc:  # a job must never die silently
            log.exception("job of session %s failed", session_id)
            # The tenant sees the error class only: messages of OS errors name server paths.
            self._fail(session_id, f"internal error ({type(exc).__name__})")
        finally:
            with self._guard:
                self._active.discard(session_id)
            self.sessions.metrics.jobs.dec()

    def _fail(self, session_id: str, message: str) -> None:
        """Marks the session failed and removes its job's extracted drive log, if any."""
        try:
            job = self.store.get_session(session_id).job or {}
        except NotFound:
            return
        # The folder goes first: whoever sees the session failed finds it gone (a process
        # killed in between resumes the job, which fails again on the missing log).
        if job.get("dir"):
            shutil.rmtree(Path(job["dir"]), ignore_errors=True)
        try:
            self.store.update_session(session_id, status="failed", job=None, error=message)
        except NotFound:
            pass

    def _drive_log(self, tenant: str, session_id: str, job: dict[str, Any]) -> None:
        root = Path(job["root"])
        drive_log = read_drive_log(root)
        done = set(self.store.frame_indices(session_id))
        for i in range(len(drive_log)):
            if self._stop.is_set():
                return  # the job stays in the row: resumed at the next start
            if i in done:
                continue
            path = find_image(root, i)
            assert path is not None  # read_drive_log checked every image exists
            frame = FrameInput(
                index=i,
                timestamp=float(drive_log.times[i]),
                T_world_cam=drive_log.T_world_cam[i].ravel().tolist(),
                image=path.read_bytes(),
            )
            try:
                self.sessions.add_frame(tenant, session_id, frame, background=True)
            except ServiceError as exc:
                exc.field = f"image_2/{path.name}" if exc.field == "image" else exc.field
                raise
        self.store.update_session(session_id, status="closed", job=None)
        shutil.rmtree(Path(job["dir"]), ignore_errors=True)

    def _rerun(self, tenant: str, session_id: str, job: dict[str, Any]) -> None:
        detector = self.sessions.registry.get(tenant, job.get("model_version"))
        for _ in range(5):
            record = self.store.get_session(session_id)
            expected = record.version
            camera = Camera.from_dict(record.camera)
            landmark_map = LandmarkMap(camera, build_map_config(record.options))
            frames = list(self.store.iter_frames(session_id))
            rows = []
            for k, frame in enumerate(frames):
                if self._stop.is_set():
                    return
                image = None
                if frame.image_sha is not None:
                    blob = self.store.get_blob(frame.image_sha)
                    image, _ = decode_image(blob, (camera.width, camera.height))
                if frame.source == "model" and image is not None:
                    detections, *_ = detector.detect(
                        image,
                        camera,
                        float(record.options.get("score_threshold", 0.3)),
                        float(record.options.get("nms_iou", 0.5)),
                    )
                    frame = replace(
                        frame,
                        detections=[d.as_dict() for d in detections],
                        model_version=detector.version,
                    )
                else:
                    detections = [Detection.from_dict(d) for d in frame.detections]
                T = np.asarray(frame.pose, dtype=np.float64).reshape(4, 4)
                landmark_map.add_frame(frame.index, T, detections, image)
                rows.append(frame)
                if k % _PROGRESS_EVERY == 0:
                    self.store.update_session(session_id, job=dict(job, done=k, total=len(frames)))
            try:
                self.sessions.replace_all(session_id, expected, rows, landmark_map)
            except VersionConflict:
                continue
            self.store.update_session(session_id, status=job.get("resume_status", "open"), job=None)
            return
        raise ServiceError("the session kept changing during the re-run", "session_id")


def ingest_drive_log(
    runner: JobRunner,
    tenant: str,
    archive: Path,
    work_dir: Path,
    name: str,
    options: dict[str, Any],
    max_extracted_bytes: int,
) -> Any:
    """Extracts and validates an uploaded drive log, creates its session, queues its job.

    Args:
        runner: the job runner.
        tenant: the owner.
        archive: the uploaded archive file (deleted afterwards).
        work_dir: a fresh folder for the extracted log (removed when the job finishes).
        name: session name.
        options: session options (see :class:`service.schemas.SessionOptions`).
        max_extracted_bytes: limit on the extracted size.

    Returns:
        The new session's :class:`~service.store.SessionRecord` (status ``processing``).

    Raises:
        InvalidInput / TooLarge: naming the archive member or file at fault.
    """
    try:
        root = extract_archive(archive, work_dir, max_extracted_bytes)
        drive_log = read_drive_log(root)
    except BaseException:
        shutil.rmtree(work_dir, ignore_errors=True)
        raise
    finally:
        archive.unlink(missing_ok=True)
    job = {"type": "drive_log", "root": str(root), "dir": str(work_dir)}
    record = runner.sessions.create(
        tenant,
        name,
        drive_log.camera,
        options,
        kind="drive_log",
        status="processing",
        frames_expected=len(drive_log),
        job=job,
    )
    runner.submit(record.id)
    return record
