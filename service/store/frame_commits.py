"""Frame commits of the :class:`~service.store.Store`: one transaction per batch of
concurrent requests (group commit), each in a savepoint with its own version check."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

from sqlalchemy import Connection, bindparam, delete, select, update

from mapping.map.delta import MapDelta

from . import tables as t
from .blobs import BlobDir, DatabaseBlobs
from .engine import lock_blobs, upsert
from .maps import map_columns, write_map_delta
from .records import BlobMissing, FrameRecord, NotFound, VersionConflict

__all__ = ["FrameCommits"]


_LOCK_VERSION = (
    select(t.sessions.c.version).where(t.sessions.c.id == bindparam("sid")).with_for_update()
)
_BUMP = {"version": t.sessions.c.version + 1, "updated": bindparam("now")}
# The session row of a commit whose delta carries no header, nor is full (most of them).
_NEXT_VERSION = (
    update(t.sessions)
    .where(t.sessions.c.id == bindparam("sid"))
    .values(**_BUMP, map_revision=bindparam("rev"), map_next_id=bindparam("next_id"))
)


def _frame_row(f: FrameRecord) -> dict[str, Any]:
    return {
        "session_id": f.session_id,
        "idx": f.index,
        "timestamp": f.timestamp,
        "T_world_cam": json.dumps(f.T_world_cam),
        "image_sha": f.image_sha,
        "image_ext": f.image_ext,
        "detections": json.dumps(f.detections),
        "source": f.source,
        "model_version": f.model_version,
        "request_hash": f.request_hash,
        "created": f.created,
    }


class _CommitRequest:
    """One caller's :meth:`Store.commit_frames` waiting to be written (group commit)."""

    __slots__ = ("args", "done", "error", "version")

    def __init__(self, args: tuple):
        self.args = args
        self.done = False
        self.version: int | None = None
        self.error: BaseException | None = None


def _commit_one(
    conn: Connection,
    session_id: str,
    expected_version: int,
    frames: list[FrameRecord],
    map_delta: MapDelta,
    replace_all: bool,
) -> int:
    """The writes of one :meth:`Store.commit_frames` request, inside the caller's transaction.

    The session row is locked (``FOR UPDATE``; on SQLite the writer lock is held already)
    before its version is checked: commits of one session are ordered by the database.
    """
    version = conn.execute(_LOCK_VERSION, {"sid": session_id}).scalar()
    if version is None:
        raise NotFound(session_id)
    if version != expected_version:
        raise VersionConflict(f"{session_id}: version {version} != {expected_version}")
    if replace_all:
        conn.execute(delete(t.frames).where(t.frames.c.session_id == session_id))
    upsert(conn, t.frames, [{**_frame_row(f), "session_id": session_id} for f in frames])
    version = expected_version + 1
    write_map_delta(conn, session_id, map_delta, version)
    now = time.time()
    if map_delta.header is None and not map_delta.full:
        conn.execute(_NEXT_VERSION, {"sid": session_id, "now": now, "rev": map_delta.revision,
                                     "next_id": map_delta.next_id})  # fmt: skip
    else:
        conn.execute(
            update(t.sessions)
            .where(t.sessions.c.id == session_id)
            .values(**_BUMP, **map_columns(map_delta, version)),
            {"now": now},
        )
    return version


class FrameCommits:
    """``commit_frames``; mixed into the Store (needs its ``_write()`` and ``blobs``)."""

    # Provided by the Store this is mixed into (declared for the type checker only).
    _write: Callable[[], AbstractContextManager[Connection]]
    blobs: BlobDir | DatabaseBlobs

    def _init_group_commit(self) -> None:
        self._group = threading.Condition()
        self._queue: list[_CommitRequest] = []  # waiting for the next transaction
        self._writing = False  # a transaction is being written

    def commit_frames(
        self,
        session_id: str,
        expected_version: int,
        frames: list[FrameRecord],
        map_delta: MapDelta,
        *,
        replace_all: bool = False,
    ) -> int:
        """Writes frames and the map update they produced in ONE transaction.

        Group commit: commits that threads of this process request while another one is
        being written are written together, in the next transaction — each inside its own
        savepoint, with its own version check, so one conflicting request does not affect
        the others — and share its commit (one fsync for all of them). Every caller
        returns only once the transaction holding its rows has committed. This also keeps
        the threads of one process from queueing on SQLite's writer lock (whose busy
        handler sleeps in steps of milliseconds).

        Args:
            session_id: the session.
            expected_version: the session version the map update was computed from.
            frames: rows to insert or replace.
            map_delta: the map's ``take_delta()`` for these frames (``full`` when the map
                was rebuilt: its stored parts are replaced); its revision is the session's
                ``map_revision`` after these frames.
            replace_all: delete the session's other frames first (a re-run rewrites them all).

        Returns:
            The new session version.

        Raises:
            VersionConflict: the session's version is no longer ``expected_version``.
            NotFound: the session does not exist (deleted meanwhile).
        """
        request = _CommitRequest((session_id, expected_version, frames, map_delta, replace_all))
        batch: list[_CommitRequest] = []
        with self._group:
            self._queue.append(request)
            while self._writing and not request.done:
                self._group.wait()
            if not request.done:  # lead: write everything queued, this request included
                self._writing = True
                batch, self._queue = self._queue, []
        if batch:
            try:
                self._write_batch(batch)
            finally:
                with self._group:
                    for r in batch:
                        r.done = True
                    self._writing = False
                    self._group.notify_all()
        if request.error is not None:
            raise request.error
        assert request.version is not None  # set by _write_batch wherever no error is
        return request.version

    def _write_batch(self, batch: list[_CommitRequest]) -> None:
        """One transaction for ``batch``; sets each request's version or error.

        Blob locks first, then session rows in session order (stable, so one session's
        requests keep theirs): two processes' batches never wait on each other in a cycle.
        """
        try:
            with self._write() as conn:
                lock_blobs(conn, [f.image_sha for r in batch for f in r.args[2]
                                  if f.image_sha is not None], exclusive=False)  # fmt: skip
                if len(batch) == 1:  # alone: its failure is the transaction's, no savepoint
                    self._check_blobs(conn, batch[0].args[2])
                    batch[0].version = _commit_one(conn, *batch[0].args)
                    return
                for r in sorted(batch, key=lambda r: r.args[0]):
                    savepoint = conn.begin_nested()
                    try:
                        self._check_blobs(conn, r.args[2])
                        r.version = _commit_one(conn, *r.args)
                    except Exception as exc:  # this request only; the others go on
                        savepoint.rollback()
                        r.error = exc
                    else:
                        savepoint.commit()
        except BaseException as exc:  # the transaction failed: nothing of it is durable
            for r in batch:
                if r.error is None:
                    r.version, r.error = None, exc
            if not isinstance(exc, Exception):
                raise

    def _check_blobs(self, conn: Connection, frames: list[FrameRecord]) -> None:
        """Every image the frames name is stored (a deletion may have removed it)."""
        for f in frames:
            if f.image_sha is not None and not self.blobs.exists_in(conn, f.image_sha):
                raise BlobMissing(f.image_sha)
