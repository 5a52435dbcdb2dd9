"""Background jobs: processing uploaded drive logs and re-running sessions with a new model.

A job is described in the session row (``sessions.job``, with its progress) and queued in the
store's ``jobs`` table (:mod:`service.store.job_rows`). Every replica (process) runs a
:class:`JobRunner`: it claims queued jobs under a lease, renews the lease while it works, and
only the owner finishes a job. A replica that dies stops renewing; once its lease expires
another replica claims the job and resumes it: a drive log skips the frames already committed
(and a frame committed meanwhile is an idempotent replay of the same request), a re-run
starts again. The session stays ``processing`` while its job runs; frames from clients are
refused then. On SQLite the same queue runs in the one process that holds the store.

Every tenant is served: the claims go round the tenants (:mod:`service.store.job_rows`), and
a drive log gives its worker back after a slice (``slice_frames`` frames, or ``budget_s``
seconds) when another tenant's job is waiting, re-queued to resume at its next frame. A
re-run, which starts again when resumed, cannot yield: past ``budget_s`` it fails, saying so.
A job's frame takes an admission slot (:class:`service.admission.ThreadGate`) as a request
does, so background decodes and inference wait in the same line as requests.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mapping.geometry.camera import Camera
from mapping.landmark_map import LandmarkMap
from service.admission import ThreadGate
from service.cameras import check_pixels
from service.drive_logs import extract_archive, find_image, read_drive_log
from service.errors import Conflict, ResourceNotFound, ServiceError
from service.frame_step import CheckedFrame, Detect, Detected, FrameStep
from service.inference import Detector
from service.schemas import SessionOptions
from service.sessions import FrameInput, SessionService
from service.store import LeaseLost, NotFound, SessionRecord, VersionConflict

__all__ = ["JobRunner"]

log = logging.getLogger("selfsup3d.service.jobs")
_PROGRESS_EVERY = 10
# A job claimed this many times without finishing (its replica died each time) fails.
_MAX_ATTEMPTS = 5


def _dead_local_owner(owner: str, me: str) -> bool:
    """Whether lease owner ``owner`` (``host:pid:nonce``) was a process of this host that no
    longer runs: its pid is gone, or it is this process's pid under another nonce (a
    restarted container reuses its pid). Owners on other hosts wait for their lease."""
    try:
        host, pid, _ = owner.rsplit(":", 2)
        pid_n = int(pid)
    except ValueError:
        return False
    if owner == me or host != socket.gethostname():
        return False
    if pid_n == os.getpid():
        return True
    try:
        os.kill(pid_n, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # someone else's live process
        return False
    return False


class _Stopped(Exception):
    """The job stops here: this replica shuts down or lost the job's lease."""


class _Yielded(Exception):
    """The job's slice is over and another tenant's job waits: it goes back in the queue."""


@dataclass
class _Claim:
    """What this replica knows of one job it holds."""

    lost: threading.Event = field(default_factory=threading.Event)  # lease lost to another
    kind: str = ""  # 'drive_log' | 'rerun'
    started: float = field(default_factory=time.monotonic)  # the slice's start
    frames: int = 0  # frames begun in the slice
    slot: float | None = None  # when its admission slot was granted (None: holds none)


class JobRunner:
    """Claims and runs queued session jobs on a small thread pool.

    Args:
        sessions: the session service (its store holds the queue and the job descriptions).
        workers: concurrent jobs in this replica.
        lease_s: how long a claim holds without renewal; renewed every ``lease_s / 3``.
        poll_s: how often the queue is polled for jobs queued by other replicas (a job
            queued through this replica is claimed at once).
        slice_frames: frames of a drive log after which it yields to another tenant's job.
        budget_s: seconds a claim runs before a drive log yields to another tenant's job,
            or a re-run fails.

    Attributes:
        gate: admission slots a job's frame takes (set by the app; None: none taken).
    """

    def __init__(
        self,
        sessions: SessionService,
        workers: int = 1,
        lease_s: float = 30.0,
        poll_s: float = 1.0,
        slice_frames: int = 50,
        budget_s: float = 3600.0,
    ):
        self.sessions = sessions
        self.store = sessions.store
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.lease_s, self.poll_s = lease_s, poll_s
        self.slice_frames, self.budget_s = slice_frames, budget_s
        self.gate: ThreadGate | None = None
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="selfsup3d-job")
        self._free = threading.Semaphore(workers)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._active: dict[str, _Claim] = {}  # session id → the job held
        self._guard = threading.Lock()
        self._loop_thread: threading.Thread | None = None

    def submit(self, session_id: str) -> None:
        """Wakes the claim loop (starting it if need be): ``session_id``'s job is queued in
        the store already."""
        self._start()
        self._wake.set()

    def rerun(self, tenant: str, session_id: str, model_version: str | None) -> SessionRecord:
        """Queues a re-run of a session with ``model_version`` (default: the active model).

        Raises:
            ResourceNotFound: unknown session or model version.
            Conflict: the session is already being processed.
            NotReady: no model at all.
        """
        record = self.sessions.get(tenant, session_id)
        try:
            version = self.sessions.registry.get(tenant, model_version).version
        except ResourceNotFound as exc:  # named as the request names it
            raise ResourceNotFound(exc.message, "model_version") from None
        job = {"type": "rerun", "model_version": version, "resume_status": record.status}
        if record.status == "processing" or not self.store.queue_job(session_id, job):
            raise Conflict("the session is already being processed", "session_id")
        self.submit(session_id)
        return self.store.get_session(session_id)

    def resume_pending(self) -> int:
        """Starts claiming jobs (this replica's share of the queue); returns how many jobs
        the queue holds now, on every replica.

        Jobs leased by a process of this host that is gone (killed, or this container's
        previous run) go back to the queue at once instead of waiting out their lease."""
        for session_id, owner in self.store.leased_jobs():
            if _dead_local_owner(owner, self.owner):
                log.info(
                    "job of session %s: its process %s is gone; queued again", session_id, owner
                )
                self.store.release_job(session_id, owner)
        self._start()
        return self.store.pending_jobs()

    def _start(self) -> None:
        with self._guard:
            if self._loop_thread is None and not self._stop.is_set():
                self._loop_thread = threading.Thread(
                    target=self._loop, name="selfsup3d-job-claims", daemon=True
                )
                self._loop_thread.start()

    def shutdown(self) -> None:
        """Stops claiming, stops the running jobs at their next frame and puts them back in
        the queue, so another replica (or this one's next start) resumes them."""
        with self._guard:
            self._stop.set()
            thread = self._loop_thread
        self._wake.set()
        if thread is not None:
            thread.join()
        self._pool.shutdown(wait=True, cancel_futures=True)

    # -- the claim loop ---------------------------------------------------------------------

    def _loop(self) -> None:
        renewed = time.monotonic()
        while not self._stop.is_set():
            try:
                if time.monotonic() - renewed >= self.lease_s / 3:
                    self._renew()
                    renewed = time.monotonic()
                self._claim()
            except Exception:  # the database may be away for a while: keep trying
                log.exception("job queue: claim or renewal failed")
            self._wake.wait(min(self.poll_s, self.lease_s / 3))
            self._wake.clear()

    def _renew(self) -> None:
        with self._guard:
            held = list(self._active)
        for session_id in self.store.renew_jobs(self.owner, held, self.lease_s):
            log.warning("job of session %s: lease lost to another replica; stopping", session_id)
            with self._guard:
                if session_id in self._active:
                    self._active[session_id].lost.set()

    def _claim(self) -> None:
        while not self._stop.is_set() and self._free.acquire(blocking=False):
            try:
                claimed = self.store.claim_job(self.owner, self.lease_s)
            except BaseException:
                self._free.release()
                raise
            if claimed is None:
                self._free.release()
                return
            session_id, attempts = claimed
            with self._guard:
                self._active[session_id] = _Claim()
            self.sessions.metrics.jobs.inc()
            self._pool.submit(self._run, session_id, attempts)

    def _check(self, session_id: str) -> None:
        """Called before each frame of a job: gives back the last frame's admission slot,
        ends the slice (a drive log yields, a re-run past its budget fails) and waits for a
        slot for this frame.

        Raises:
            _Stopped: this job must stop (shutdown, lease lost).
            _Yielded: a drive log's slice is over and another tenant's job waits.
            ServiceError: a re-run ran past ``budget_s``.
        """
        claim = self._active[session_id]
        self._release_slot(claim)
        if self._stop.is_set() or claim.lost.is_set():
            raise _Stopped
        elapsed = time.monotonic() - claim.started
        if claim.kind == "drive_log" and (
            claim.frames >= self.slice_frames or elapsed >= self.budget_s
        ):
            if self.store.other_tenant_waiting(session_id):
                raise _Yielded
            claim.frames, claim.started = 0, time.monotonic()  # nobody waits: a new slice
        elif claim.kind == "rerun" and elapsed >= self.budget_s:
            raise ServiceError(
                f"the re-run ran past its budget of {self.budget_s:g} s after "
                f"{claim.frames} frames (SELFSUP3D_JOB_BUDGET_S); a re-run starts again "
                "when resumed, so it cannot yield"
            )
        claim.frames += 1
        if self.gate is not None:
            claim.slot = self.gate.acquire(lambda: self._stop.is_set() or claim.lost.is_set())
            if claim.slot is None:
                raise _Stopped

    def _release_slot(self, claim: _Claim) -> None:
        if claim.slot is not None and self.gate is not None:
            self.gate.release(claim.slot)
        claim.slot = None

    # -- one job ----------------------------------------------------------------------------

    def _run(self, session_id: str, attempts: int) -> None:
        job: dict[str, Any] = {}
        claim = self._active[session_id]
        try:
            record = self.store.get_session(session_id)
            job = record.job or {}
            claim.kind, claim.started = str(job.get("type", "")), time.monotonic()
            if attempts > _MAX_ATTEMPTS:
                self._fail(session_id, f"the job was interrupted {_MAX_ATTEMPTS} times")
            elif job.get("type") == "drive_log":
                self._drive_log(record.tenant, session_id, job)
            elif job.get("type") == "rerun":
                self._rerun(record.tenant, session_id, job)
            else:
                self._finish(session_id)
        except _Yielded:
            self._release_slot(claim)
            if self.store.yield_job(session_id, self.owner):
                log.info("job of session %s: yields after %d frames", session_id, claim.frames)
        except _Stopped:
            self._release_slot(claim)
            if not claim.lost.is_set():  # shutting down: let another resume
                self.store.release_job(session_id, self.owner)
        except LeaseLost:
            log.warning("job of session %s: finished by another replica", session_id)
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
            self._release_slot(claim)
            with self._guard:
                self._active.pop(session_id, None)
            self._free.release()
            self.sessions.metrics.jobs.dec()
            self._wake.set()  # claim the next one

    def _finish(self, session_id: str, **fields: Any) -> None:
        """Ends the job in the store, its last frame's admission slot given back first: the
        slot is a frame's, and whoever sees the session done finds it free."""
        claim = self._active.get(session_id)
        if claim is not None:
            self._release_slot(claim)
        self.store.finish_job(session_id, self.owner, **fields)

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
            self._finish(session_id, status="failed", error=message)
        except (NotFound, LeaseLost):
            pass

    def _drive_log(self, tenant: str, session_id: str, job: dict[str, Any]) -> None:
        root = Path(job["root"])
        drive_log = read_drive_log(root)
        done = set(self.store.frame_indices(session_id))
        for i in range(len(drive_log)):
            if i in done:
                continue
            self._check(session_id)  # stopped or yielded: queued, resumed at this frame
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
        self._finish(session_id, status="closed")
        shutil.rmtree(Path(job["dir"]), ignore_errors=True)

    def _rerun(self, tenant: str, session_id: str, job: dict[str, Any]) -> None:
        """Every frame again through the per-frame step, on a new map: the images the model
        detected with ``job['model_version']``, the fleet's frames with their detections."""
        detector = self.sessions.registry.get(tenant, job.get("model_version"))
        for _ in range(5):
            record = self.store.get_session(session_id)
            expected = record.version
            camera = Camera.from_dict(record.camera)
            options = SessionOptions.from_store(record.options)
            landmark_map = LandmarkMap(camera, options.map_config())
            step = FrameStep(camera, _detect_with(detector, camera, options))
            frames = list(self.store.iter_frames(session_id))
            rows = []
            for k, frame in enumerate(frames):
                self._check(session_id)
                image = None if frame.image_sha is None else self.store.get_blob(frame.image_sha)
                redetect = frame.source == "model" and image is not None
                checked = CheckedFrame.of_record(frame, image, redetect)
                detected = step(landmark_map, checked)
                if redetect:
                    frame = replace(
                        frame,
                        detections=[d.as_dict() for d in detected.detections],
                        model_version=detected.model_version,
                    )
                rows.append(frame)
                if k % _PROGRESS_EVERY == 0:
                    self.store.update_session(session_id, job=dict(job, done=k, total=len(frames)))
            try:
                self.sessions.replace_all(session_id, expected, rows, landmark_map)
            except VersionConflict:
                continue
            self._finish(session_id, status=job.get("resume_status", "open"))
            return
        raise ServiceError("the session kept changing during the re-run", "session_id")


def _detect_with(detector: Detector, camera: Camera, options: SessionOptions) -> Detect:
    """The re-run's detection: ``detector`` itself, no fallback (the job names its model)."""

    def detect(image: np.ndarray) -> Detected:
        detections, run_s, wait_s = detector.detect(
            image, camera, options.score_threshold, options.nms_iou
        )
        spans = {"model_run": run_s, "inference_wait": wait_s}
        return Detected(detections, "model", detector.version, spans)

    return detect


def ingest_drive_log(
    runner: JobRunner,
    tenant: str,
    archive: Path,
    work_dir: Path,
    name: str,
    options: SessionOptions,
    max_extracted_bytes: int,
    max_image_pixels: int | None = None,
) -> Any:
    """Extracts and validates an uploaded drive log, creates its session, queues its job.

    Args:
        runner: the job runner.
        tenant: the owner.
        archive: the uploaded archive file (deleted afterwards).
        work_dir: a fresh folder for the extracted log (removed when the job finishes).
        name: session name.
        options: the session's options.
        max_extracted_bytes: limit on the extracted size.
        max_image_pixels: the most pixels its images may have (None: no limit).

    Returns:
        The new session's :class:`~service.store.SessionRecord` (status ``processing``).

    Raises:
        InvalidInput / TooLarge: naming the archive member or file at fault.
    """
    try:
        root = extract_archive(archive, work_dir, max_extracted_bytes)
        drive_log = read_drive_log(root)
        if max_image_pixels is not None:
            first = find_image(root, 0)
            assert first is not None  # read_drive_log checked every image exists
            camera = drive_log.camera
            check_pixels(camera.width, camera.height, max_image_pixels, f"image_2/{first.name}")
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
