"""The :class:`Store`: sessions, frames, the map in parts and models on one SQLAlchemy Engine
(SQLite or PostgreSQL, see :mod:`.engine`), bytes in a blob store (:mod:`.blobs`)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pydantic import SecretStr
from sqlalchemy import Connection, Row, bindparam, delete, func, insert, select, update

from mapping.map.delta import MapDelta

from . import tables as t
from .blobs import blob_store as make_blob_store
from .correction_rows import CorrectionRows
from .engine import (
    WRITE,
    lock_blobs,
    make_engine,
    redacted,
    single_reads,
    snapshot,
)
from .engine import database_url as resolve_url
from .frame_commits import FrameCommits
from .job_rows import JobRows
from .maps import Poses, map_columns, read_map_changes, read_map_parts, write_map_delta
from .migrate import upgrade_schema
from .model_rows import ModelRows
from .records import FrameRecord, NotFound, SessionRecord

__all__ = ["Store"]

# Seconds after which a temporary file of a blob write or an upload is a leftover of a killed
# process, not a live write (those take seconds) of this or another process.
_STALE_S = 3600.0

_frame_count = (
    select(func.count())
    .where(t.frames.c.session_id == t.sessions.c.id)
    .correlate(t.sessions)
    .scalar_subquery()
)
_SESSION = select(
    *(t.sessions.c[name] for name in (
        "id", "tenant", "name", "kind", "status", "camera", "options", "created", "updated",
        "version", "map_revision", "frames_expected", "job", "error")),
    _frame_count.label("frame_count"),
)  # fmt: skip
_FRAME_COLUMNS = (
    "session_id", "idx", "timestamp", "T_world_cam", "image_sha", "image_ext", "detections", "source",
    "model_version", "request_hash", "created",
)  # fmt: skip
_FRAME = select(*(t.frames.c[name] for name in _FRAME_COLUMNS))
# The hot reads of a frame request, built once.
_SESSION_BY_ID = _SESSION.where(t.sessions.c.id == bindparam("sid"))
_VERSION = select(t.sessions.c.version).where(t.sessions.c.id == bindparam("sid"))
_FRAME_BY_KEY = _FRAME.where(
    t.frames.c.session_id == bindparam("sid"), t.frames.c.idx == bindparam("idx")
)


def _session(row: Row) -> SessionRecord:
    return SessionRecord(
        **{
            **row._asdict(),
            "camera": json.loads(row.camera),
            "options": json.loads(row.options),
            "job": json.loads(row.job) if row.job else None,
        }
    )


def _frame(row: Row) -> FrameRecord:
    return FrameRecord(
        session_id=row.session_id,
        index=row.idx,
        timestamp=row.timestamp,
        T_world_cam=json.loads(row.T_world_cam),
        image_sha=row.image_sha,
        image_ext=row.image_ext,
        detections=json.loads(row.detections),
        source=row.source,
        model_version=row.model_version,
        request_hash=row.request_hash,
        created=row.created,
    )


def _blob_referenced(conn: Connection, sha: str) -> bool:
    """Whether a frame or a model still names blob ``sha``."""
    return any(
        conn.execute(select(1).where(column == sha).limit(1)).first()
        for column in (t.frames.c.image_sha, t.models.c.sha256)
    )


class Store(FrameCommits, JobRows, ModelRows, CorrectionRows):
    """Rows in SQLite (WAL) under ``data_dir`` or in PostgreSQL (``database_url``), blobs
    under ``data_dir/blobs`` or (``blob_store="postgres"``) in the database; safe to share
    between threads (one Engine, a pool of connections). Opening migrates the schema to this
    code's head (:mod:`.migrate`) or raises :class:`~.migrate.SchemaTooNew`."""

    def __init__(
        self,
        data_dir: str | os.PathLike,
        timeout_s: float = 30.0,
        fsync: bool = True,
        database_url: str | SecretStr | None = None,
        blob_store: str = "directory",
    ):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.blob_dir = self.data_dir / "blobs"
        url = resolve_url(self.data_dir, database_url)
        self.url = redacted(url)  # for logs: never the password
        sqlite_file = url.database if url.get_backend_name() == "sqlite" else None
        self.db_path = Path(sqlite_file) if sqlite_file is not None else None
        self.engine = make_engine(url, timeout_s, fsync)
        self._writer = self.engine.execution_options(**WRITE)
        self._snapshot = snapshot(self.engine)
        self._reader = single_reads(self.engine)
        self.blobs = make_blob_store(blob_store, self.blob_dir, fsync, self._writer, self._reader)
        self._init_group_commit()
        try:
            with self._write() as conn:
                upgrade_schema(conn)
            self._sweep()
        except BaseException:
            self.engine.dispose()
            raise

    def close(self) -> None:
        """Closes the pooled connections (the store is unusable afterwards)."""
        self.engine.dispose()

    def _sweep(self) -> None:
        """Cleans up after processes killed mid-write (see :meth:`delete_session`).

        Temporary blob files and upload archives older than :data:`_STALE_S` are removed
        (a live writer's are seconds old; other processes may share this store). A blob
        set aside by a deletion that did not commit is put back where rows still name it,
        else removed. Extracted drive logs no session's job names any more are removed.
        """
        cutoff = time.time() - _STALE_S
        for path in (self.data_dir / "uploads").glob("*.archive"):
            try:
                if path.stat().st_mtime < cutoff:
                    path.unlink()
            except FileNotFoundError:
                pass
        with self._reader.connect() as conn:
            jobs = conn.execute(select(t.sessions.c.job).where(t.sessions.c.job.is_not(None)))
            live = {Path(d).name for d in (json.loads(j).get("dir") for j in jobs.scalars()) if d}
            for folder in (self.data_dir / "logs").glob("*"):
                try:
                    stale = folder.stat().st_mtime < cutoff
                except FileNotFoundError:
                    continue
                if stale and folder.name not in live:
                    shutil.rmtree(folder, ignore_errors=True)
            self.blobs.sweep(cutoff, lambda sha: _blob_referenced(conn, sha))

    # -- transactions -----------------------------------------------------------------------

    @contextmanager
    def _write(self) -> Iterator[Connection]:
        """A write transaction (SQLite: writer-locked from the start), committed on success."""
        with self._writer.begin() as conn:
            yield conn

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        """A read transaction: one snapshot for all its statements."""
        with self._snapshot.connect() as conn:
            yield conn

    # -- blobs ------------------------------------------------------------------------------

    def blob_path(self, sha: str) -> Path:
        return self.blobs.path(sha)

    def put_blob(self, data: bytes) -> str:
        """Writes bytes durably (fsync + atomic rename) under their SHA-256; returns the hash."""
        return self.blobs.put(data)

    def get_blob(self, sha: str) -> bytes:
        return self.blobs.get(sha)

    # -- sessions ---------------------------------------------------------------------------

    def create_session(
        self,
        session_id: str,
        tenant: str,
        name: str,
        kind: str,
        status: str,
        camera: dict[str, Any],
        options: dict[str, Any],
        map_delta: MapDelta,
        frames_expected: int | None = None,
        job: dict[str, Any] | None = None,
    ) -> SessionRecord:
        """Inserts a session with its initial map (``LandmarkMap.take_delta(full=True)``);
        with a ``job``, the job is queued in the same transaction."""
        now = time.time()
        initial = dataclasses.replace(map_delta, full=True)
        with self._write() as conn:
            conn.execute(
                insert(t.sessions).values(
                    id=session_id, tenant=tenant, name=name, kind=kind, status=status,
                    camera=json.dumps(camera), options=json.dumps(options), created=now,
                    updated=now, version=0, frames_expected=frames_expected,
                    job=json.dumps(job) if job else None, **map_columns(initial, 0),
                )
            )  # fmt: skip
            write_map_delta(conn, session_id, initial, 0)
            if job:
                conn.execute(
                    insert(t.jobs).values(session_id=session_id, state="queued", created=now)
                )
        return self.get_session(session_id)

    def get_session(self, session_id: str) -> SessionRecord:
        with self._reader.connect() as conn:
            row = conn.execute(_SESSION_BY_ID, {"sid": session_id}).first()
        if row is None:
            raise NotFound(session_id)
        return _session(row)

    def list_sessions(self, tenant: str) -> list[SessionRecord]:
        query = _SESSION.where(t.sessions.c.tenant == tenant).order_by(t.sessions.c.created)
        with self._reader.connect() as conn:
            return [_session(r) for r in conn.execute(query)]

    def update_session(self, session_id: str, **fields: Any) -> SessionRecord:
        """Sets ``status``, ``job``, ``error`` or ``frames_expected`` (no version change).

        ``job=None`` also removes the session's job from the queue; a job is queued only by
        :meth:`create_session` and :meth:`queue_job` (a job's progress updates its ``job``)."""
        allowed = {"status", "job", "error", "frames_expected"}
        if not fields or set(fields) - allowed:
            raise ValueError(f"update_session: fields must be among {sorted(allowed)}")
        values = {k: json.dumps(v) if k == "job" and v is not None else v
                  for k, v in fields.items()}  # fmt: skip
        with self._write() as conn:
            result = conn.execute(
                update(t.sessions)
                .where(t.sessions.c.id == session_id)
                .values(**values, updated=time.time())
            )
            if result.rowcount == 0:
                raise NotFound(session_id)
            if "job" in fields and fields["job"] is None:
                conn.execute(delete(t.jobs).where(t.jobs.c.session_id == session_id))
        return self.get_session(session_id)

    def delete_session(self, session_id: str) -> int:
        """Deletes the session, its frames and map, and the image blobs no row names any more.

        Returns:
            The number of blobs removed.

        Each orphaned blob is renamed aside inside the deleting transaction and unlinked after
        it commits. A frame commit checks its image blob exists inside ITS transaction
        (:class:`BlobMissing` → the writer writes the bytes again), and the two are ordered
        (SQLite: the writer lock; PostgreSQL: :func:`.engine.lock_blobs`), so a concurrent
        frame of another session with the same image never ends up naming a removed blob; a
        process killed before the commit leaves the renamed blob for :meth:`_sweep` to restore.
        """
        removed: list = []
        try:
            with self._write() as conn:
                shas = conn.execute(
                    select(t.frames.c.image_sha)
                    .distinct()
                    .where(t.frames.c.session_id == session_id, t.frames.c.image_sha.is_not(None))
                ).scalars().all()  # fmt: skip
                lock_blobs(conn, shas, exclusive=True)  # before any row lock (no cycles)
                for table in (t.jobs, t.frames, t.map_frames, t.map_landmarks, t.map_observations,
                              t.corrections):  # fmt: skip
                    conn.execute(delete(table).where(table.c.session_id == session_id))
                gone = conn.execute(delete(t.sessions).where(t.sessions.c.id == session_id))
                if gone.rowcount == 0:
                    raise NotFound(session_id)
                for sha in shas:
                    if not _blob_referenced(conn, sha) and (
                        removal := self.blobs.remove(conn, sha)
                    ):
                        removed.append(removal)
        except BaseException:
            for removal in removed:  # not deleted after all: put the blobs back
                removal.undo()
            raise
        for removal in removed:
            removal.done()
        return len(removed)

    def load_map_parts(self, session_id: str) -> tuple[int, MapDelta, Poses]:
        """(version, every part of a session's map as one full delta, the poses of its
        frames: the 16 numbers of each frame row, by index); for ``LandmarkMap.from_parts``.

        Read in one transaction, so the parts are one consistent snapshot.
        """
        with self._read() as conn:
            return read_map_parts(conn, session_id)

    def load_map_changes(self, session_id: str, since: int) -> tuple[int, MapDelta, Poses] | None:
        """What a reader holding the map at version ``since`` lacks, as one map delta.

        Returns:
            (version, delta, poses): the latest counters, the header when it was written
            after ``since``, every frame and landmark part written after ``since``, the
            landmarks merged away since, and the poses of the delta's frames (``delta`` and
            ``poses`` suit ``LandmarkMap.apply_delta``), read in one snapshot; None when a
            full rewrite (a re-run) happened after ``since``: then reload with
            :meth:`load_map_parts`.

        Raises:
            NotFound: no such session.
        """
        with self._read() as conn:
            return read_map_changes(conn, session_id, since)

    def session_version(self, session_id: str) -> int:
        with self._reader.connect() as conn:
            version = conn.execute(_VERSION, {"sid": session_id}).scalar()
        if version is None:
            raise NotFound(session_id)
        return int(version)

    # -- frames -----------------------------------------------------------------------------

    def get_frame(self, session_id: str, index: int) -> FrameRecord:
        with self._reader.connect() as conn:
            row = conn.execute(_FRAME_BY_KEY, {"sid": session_id, "idx": index}).first()
        if row is None:
            raise NotFound((session_id, index))
        return _frame(row)

    def get_frames(self, session_id: str, indices: Sequence[int]) -> dict[int, FrameRecord]:
        """The stored frames among ``indices``, by index (one query; absent ones left out)."""
        if not indices:
            return {}
        query = _FRAME.where(
            t.frames.c.session_id == session_id, t.frames.c.idx.in_(sorted(set(indices)))
        )
        with self._reader.connect() as conn:
            return {row.idx: _frame(row) for row in conn.execute(query)}

    def iter_frames(self, session_id: str) -> Iterator[FrameRecord]:
        """All frames of a session in index order (read in one snapshot)."""
        query = _FRAME.where(t.frames.c.session_id == session_id).order_by(t.frames.c.idx)
        with self._reader.connect() as conn:
            rows = conn.execute(query).all()
        for row in rows:
            yield _frame(row)

    def frame_indices(self, session_id: str) -> list[int]:
        query = select(t.frames.c.idx).where(t.frames.c.session_id == session_id)
        with self._reader.connect() as conn:
            return list(conn.execute(query.order_by(t.frames.c.idx)).scalars())
