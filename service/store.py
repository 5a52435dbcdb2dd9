"""The embedded store: SQLite in WAL mode for rows, a content-addressed blob directory for bytes.

Durability: blob bytes (images, models) are written to a temporary file, fsynced and renamed
into place *before* the transaction that references them commits; the database runs with
``synchronous=FULL``. With ``fsync=False`` (setting ``SELFSUP3D_FSYNC=false``) nothing is
fsynced and SQLite runs ``synchronous=NORMAL``: still safe against process crashes (the
page cache survives ``kill -9``), not against power loss. A committed frame therefore survives ``kill -9`` together with its image,
its detections and the map state it produced — all written in one transaction.

The landmark map is stored in parts (see :meth:`mapping.landmarks.LandmarkMap.take_delta`):
a small header on the session row, one row per map frame (``map_frames``) and one per
landmark (``map_landmarks``). A frame commit upserts only what that frame changed (its own
record, the few landmarks it touched, frames a merge renamed) and deletes merged-away
landmarks (a tombstone row), so its cost does not grow with the length of the session.
Map rows carry the session version that wrote them: a reader whose cached map is at version
``v`` catches up with the rows written after ``v`` (:meth:`Store.load_map_changes`) instead
of reloading everything (:meth:`Store.load_map_parts`, one snapshot).

Schema versions (``PRAGMA user_version``): 0 — the pre-release layout with the whole map
state in ``sessions.map_state``; 1 — the current one. Opening a version-0 database migrates
it in place, in one transaction (each stored state is split into its parts).

Concurrency: each thread gets its own connection. A frame commit is ``BEGIN IMMEDIATE`` (the
SQLite writer lock) plus a check of the session row's ``version`` that the caller read before
it did the map update: if another worker or process committed in between, the commit raises
:class:`VersionConflict` and the caller retries on fresh state. Heavy work (image decoding,
inference, the map update) happens outside the transaction, so different sessions proceed in
parallel and only the short writes are serialised. Within a process, concurrent frame commits
are group-committed (:meth:`Store.commit_frames`): those that arrive while one transaction is
being written share the next one and its fsync, each in its own savepoint with its own
version check.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sqlite3
import tempfile
import threading
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "SCHEMA_VERSION",
    "BlobMissing",
    "FrameRecord",
    "NotFound",
    "SessionRecord",
    "Store",
    "VersionConflict",
    "decode_state",
    "encode_state",
]

SCHEMA_VERSION = 1
# Seconds after which a temporary file of a blob write or an upload is a leftover of a killed
# process, not a live write (those take seconds) of this or another process.
_STALE_S = 3600.0

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY,
    tenant TEXT NOT NULL,
    name TEXT NOT NULL,
    kind TEXT NOT NULL,                 -- 'stream' | 'drive_log'
    status TEXT NOT NULL,               -- 'open' | 'processing' | 'closed' | 'failed'
    camera TEXT NOT NULL,               -- JSON Camera.as_dict()
    options TEXT NOT NULL,              -- JSON session options (map config, thresholds)
    created REAL NOT NULL,
    updated REAL NOT NULL,
    version INTEGER NOT NULL DEFAULT 0, -- advances on every committed change of frames/map
    map_header BLOB,                    -- zlib(JSON) header of the map (take_delta()["header"])
    map_base INTEGER NOT NULL DEFAULT 0,  -- version of the last full map write (see map rows)
    map_revision INTEGER NOT NULL DEFAULT 0,
    frames_expected INTEGER,            -- drive logs: frames in the log
    job TEXT,                           -- JSON description of a pending background job
    error TEXT
);
CREATE INDEX IF NOT EXISTS sessions_tenant ON sessions (tenant, created);
CREATE TABLE IF NOT EXISTS frames (
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    timestamp REAL NOT NULL,
    pose TEXT NOT NULL,                 -- JSON 16 numbers, row-major T_world_cam
    image_sha TEXT,                     -- blob name of the image bytes, NULL if none
    image_ext TEXT,                     -- 'png' | 'jpg'
    detections TEXT NOT NULL,           -- JSON list of Detection.as_dict()
    source TEXT NOT NULL,               -- 'model' | 'precomputed'
    model_version TEXT,
    request_hash TEXT NOT NULL,         -- identifies the request for idempotent retries
    created REAL NOT NULL,
    PRIMARY KEY (session_id, idx)
);
CREATE INDEX IF NOT EXISTS frames_image ON frames (image_sha);
CREATE TABLE IF NOT EXISTS map_frames (      -- the map's record of each frame
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    version INTEGER NOT NULL,           -- the session version that wrote it
    state BLOB NOT NULL,                -- zlib(JSON) frame record of take_delta()["frames"]
    PRIMARY KEY (session_id, idx)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS map_frames_version ON map_frames (session_id, version);
CREATE TABLE IF NOT EXISTS map_landmarks (
    session_id TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    landmark_id INTEGER NOT NULL,
    version INTEGER NOT NULL,           -- the session version that wrote it
    state BLOB,                         -- zlib(JSON) Landmark.to_dict(), NULL: merged away
    PRIMARY KEY (session_id, landmark_id)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS map_landmarks_version ON map_landmarks (session_id, version);
CREATE TABLE IF NOT EXISTS models (
    tenant TEXT NOT NULL,               -- '' = shared by every tenant (the builtin model)
    version TEXT NOT NULL,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    size INTEGER NOT NULL,
    created REAL NOT NULL,
    PRIMARY KEY (tenant, version)
);
CREATE TABLE IF NOT EXISTS active_models (
    tenant TEXT PRIMARY KEY,
    version TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS model_activations (   -- every activation, for falling back
    tenant TEXT NOT NULL,
    version TEXT NOT NULL,
    at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS model_activations_tenant ON model_activations (tenant, at);
CREATE TABLE IF NOT EXISTS model_failures (      -- models that failed at run time
    version TEXT PRIMARY KEY,
    error TEXT NOT NULL,
    at REAL NOT NULL
);
"""


class VersionConflict(RuntimeError):
    """The session changed between reading its state and committing an update."""


class BlobMissing(RuntimeError):
    """A frame to commit names an image blob that is not on disk (a session deletion removed
    it meanwhile): write the bytes again and retry. ``sha`` is the blob."""

    def __init__(self, sha: str):
        super().__init__(f"blob {sha} is missing")
        self.sha = sha


class NotFound(KeyError):
    """No such row (the caller maps it to its own domain error)."""


def encode_state(state: dict[str, Any]) -> bytes:
    """Map state → compact zlib-compressed JSON bytes."""
    return zlib.compress(json.dumps(state, separators=(",", ":")).encode(), level=1)


def decode_state(blob: bytes) -> dict[str, Any]:
    """Inverse of :func:`encode_state`."""
    return json.loads(zlib.decompress(blob))


@dataclass(frozen=True)
class SessionRecord:
    """One row of ``sessions`` (map not included; see :meth:`Store.load_map_parts`)."""

    id: str
    tenant: str
    name: str
    kind: str
    status: str
    camera: dict[str, Any]
    options: dict[str, Any]
    created: float
    updated: float
    version: int
    map_revision: int
    frames_expected: int | None
    job: dict[str, Any] | None
    error: str | None
    frame_count: int


@dataclass(frozen=True)
class FrameRecord:
    """One row of ``frames``."""

    session_id: str
    index: int
    timestamp: float
    pose: list[float]
    image_sha: str | None
    image_ext: str | None
    detections: list[dict[str, Any]]
    source: str
    model_version: str | None
    request_hash: str
    created: float


_SESSION_COLUMNS = (
    "s.id, s.tenant, s.name, s.kind, s.status, s.camera, s.options, s.created, s.updated, "
    "s.version, s.map_revision, s.frames_expected, s.job, s.error, "
    "(SELECT COUNT(*) FROM frames f WHERE f.session_id = s.id)"
)
_FRAME_COLUMNS = (
    "session_id, idx, timestamp, pose, image_sha, image_ext, detections, source, model_version, "
    "request_hash, created"
)


def _session(row: tuple) -> SessionRecord:
    return SessionRecord(
        id=row[0],
        tenant=row[1],
        name=row[2],
        kind=row[3],
        status=row[4],
        camera=json.loads(row[5]),
        options=json.loads(row[6]),
        created=row[7],
        updated=row[8],
        version=row[9],
        map_revision=row[10],
        frames_expected=row[11],
        job=json.loads(row[12]) if row[12] else None,
        error=row[13],
        frame_count=row[14],
    )


def _write_map_delta(
    conn: sqlite3.Connection, session_id: str, delta: dict[str, Any], version: int
) -> None:
    """Applies a map delta (``LandmarkMap.take_delta()``) inside the caller's transaction.

    Rows are stamped with ``version`` (the session version being committed); a merged-away
    landmark keeps a tombstone (NULL state) so that readers catching up see the deletion.
    A full delta replaces every row and moves ``map_base``: readers older than that reload.
    """
    if delta.get("full"):
        conn.execute("DELETE FROM map_frames WHERE session_id = ?", (session_id,))
        conn.execute("DELETE FROM map_landmarks WHERE session_id = ?", (session_id,))
        conn.execute("UPDATE sessions SET map_base = ? WHERE id = ?", (version, session_id))
    conn.executemany(
        "INSERT OR REPLACE INTO map_landmarks (session_id, landmark_id, version, state) "
        "VALUES (?, ?, ?, NULL)",
        [(session_id, int(lid), version) for lid in delta["deleted_landmarks"]],
    )
    conn.executemany(
        "INSERT OR REPLACE INTO map_frames (session_id, idx, version, state) VALUES (?, ?, ?, ?)",
        [(session_id, int(f["index"]), version, encode_state(f)) for f in delta["frames"]],
    )
    conn.executemany(
        "INSERT OR REPLACE INTO map_landmarks (session_id, landmark_id, version, state) "
        "VALUES (?, ?, ?, ?)",
        [(session_id, int(lm["id"]), version, encode_state(lm)) for lm in delta["landmarks"]],
    )
    conn.execute(
        "UPDATE sessions SET map_header = ? WHERE id = ?",
        (encode_state(delta["header"]), session_id),
    )


def _frame(row: tuple) -> FrameRecord:
    return FrameRecord(
        session_id=row[0],
        index=row[1],
        timestamp=row[2],
        pose=json.loads(row[3]),
        image_sha=row[4],
        image_ext=row[5],
        detections=json.loads(row[6]),
        source=row[7],
        model_version=row[8],
        request_hash=row[9],
        created=row[10],
    )


class _CommitRequest:
    """One caller's :meth:`Store.commit_frames` waiting to be written (group commit)."""

    __slots__ = ("args", "done", "error", "version")

    def __init__(self, args: tuple):
        self.args = args
        self.done = False
        self.version: int | None = None
        self.error: BaseException | None = None


def _blob_referenced(conn: sqlite3.Connection, sha: str) -> bool:
    """Whether a frame or a model still names blob ``sha``."""
    return any(
        conn.execute(query, (sha,)).fetchone()
        for query in (
            "SELECT 1 FROM frames WHERE image_sha = ? LIMIT 1",
            "SELECT 1 FROM models WHERE sha256 = ? LIMIT 1",
        )
    )


def _commit_one(
    conn: sqlite3.Connection,
    session_id: str,
    expected_version: int,
    frames: list[FrameRecord],
    map_delta: dict[str, Any],
    map_revision: int,
    replace_all: bool,
) -> int:
    """The writes of one :meth:`Store.commit_frames` request, inside the caller's transaction."""
    row = conn.execute("SELECT version FROM sessions WHERE id = ?", (session_id,)).fetchone()
    if row is None:
        raise NotFound(session_id)
    if row[0] != expected_version:
        raise VersionConflict(f"{session_id}: version {row[0]} != {expected_version}")
    if replace_all:
        conn.execute("DELETE FROM frames WHERE session_id = ?", (session_id,))
    conn.executemany(
        f"INSERT OR REPLACE INTO frames ({_FRAME_COLUMNS}) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [
            (
                session_id,
                f.index,
                f.timestamp,
                json.dumps(f.pose),
                f.image_sha,
                f.image_ext,
                json.dumps(f.detections),
                f.source,
                f.model_version,
                f.request_hash,
                f.created,
            )
            for f in frames
        ],
    )
    _write_map_delta(conn, session_id, map_delta, expected_version + 1)
    conn.execute(
        "UPDATE sessions SET version = version + 1, map_revision = ?, updated = ? WHERE id = ?",
        (map_revision, time.time(), session_id),
    )
    return expected_version + 1


class Store:
    """SQLite (WAL) + blob directory under ``data_dir``; safe to share between threads."""

    def __init__(self, data_dir: str | os.PathLike, timeout_s: float = 30.0, fsync: bool = True):
        self.data_dir = Path(data_dir)
        self.fsync = fsync
        self.blob_dir = self.data_dir / "blobs"
        self.blob_dir.mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / "selfsup3d.sqlite"
        self._timeout_s = timeout_s
        self._local = threading.local()
        self._group = threading.Condition()  # group commit (see commit_frames)
        self._queue: list[_CommitRequest] = []
        self._writing = False
        conn = self._connect()
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            self._open_schema(conn)
            self._sweep(conn)
        finally:
            conn.close()

    def _sweep(self, conn: sqlite3.Connection) -> None:
        """Cleans up after processes killed mid-write (see :meth:`delete_session`).

        Temporary blob files and upload archives older than :data:`_STALE_S` are removed
        (a live writer's are seconds old; other processes may share this store). A blob
        set aside by a deletion that did not commit is put back where rows still name it,
        else removed.
        """
        cutoff = time.time() - _STALE_S
        leftovers = [
            *self.blob_dir.glob("*/.tmp-*"),
            *(self.data_dir / "uploads").glob("*.archive"),
        ]
        for path in leftovers:
            try:
                if path.stat().st_mtime < cutoff:
                    path.unlink()
            except FileNotFoundError:
                pass
        # Extracted drive logs whose session is gone or has no job naming them any more.
        jobs = [r[0] for r in conn.execute("SELECT job FROM sessions WHERE job IS NOT NULL")]
        live = {Path(d).name for d in (json.loads(j).get("dir") for j in jobs) if d}
        for folder in (self.data_dir / "logs").glob("*"):
            try:
                stale = folder.stat().st_mtime < cutoff
            except FileNotFoundError:
                continue
            if stale and folder.name not in live:
                shutil.rmtree(folder, ignore_errors=True)
        for path in self.blob_dir.glob("*/*.trash-*"):
            sha = path.name.split(".trash-")[0]
            if _blob_referenced(conn, sha):
                os.replace(path, self.blob_path(sha))
            else:
                path.unlink(missing_ok=True)

    @staticmethod
    def _open_schema(conn: sqlite3.Connection) -> None:
        """Creates the schema, or migrates an older one (see the module docstring)."""
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            columns = {r[1] for r in conn.execute("PRAGMA table_info(sessions)")}
            if version > SCHEMA_VERSION:
                raise RuntimeError(
                    f"store schema version {version} is newer than this service's "
                    f"({SCHEMA_VERSION}); upgrade the service"
                )
            legacy = version == 0 and "map_state" in columns
            if legacy:
                conn.execute("ALTER TABLE sessions RENAME COLUMN map_state TO map_header")
                conn.execute("ALTER TABLE sessions ADD COLUMN map_base INTEGER NOT NULL DEFAULT 0")
            for statement in _SCHEMA.split(";"):  # (no ";" inside the schema's comments)
                if statement.strip():
                    conn.execute(statement)
            if legacy:
                rows = conn.execute("SELECT id, map_header, version FROM sessions").fetchall()
                for session_id, blob, version in rows:
                    state = decode_state(blob)
                    parts = {
                        "header": {k: v for k, v in state.items()
                                   if k not in ("frames", "landmarks")},
                        "frames": state.get("frames", []),
                        "landmarks": state.get("landmarks", []),
                        "deleted_landmarks": [],
                        "full": True,
                    }  # fmt: skip
                    _write_map_delta(conn, session_id, parts, version)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    # -- connections and transactions ---------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.db_path, timeout=self._timeout_s, isolation_level=None)
        # FULL: a commit is on disk when it returns (power-loss safe). NORMAL in WAL mode
        # survives process crashes (kill -9) but may lose the last commits on power loss.
        conn.execute(f"PRAGMA synchronous={'FULL' if self.fsync else 'NORMAL'}")
        conn.execute("PRAGMA foreign_keys=ON")
        return conn

    @property
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self._local.conn = self._connect()
        return conn

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """An immediate (writer-locked) transaction, committed on success."""
        conn = self._conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:  # (a failed COMMIT may leave it open)
                conn.execute("ROLLBACK")
            raise

    # -- blobs ------------------------------------------------------------------------------

    def blob_path(self, sha: str) -> Path:
        return self.blob_dir / sha[:2] / sha

    def put_blob(self, data: bytes) -> str:
        """Writes bytes durably (fsync + atomic rename) under their SHA-256; returns the hash."""
        sha = hashlib.sha256(data).hexdigest()
        path = self.blob_path(sha)
        if path.exists() and path.stat().st_size == len(data):
            return sha
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                if self.fsync:
                    os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        if not self.fsync:
            return sha
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return sha

    def get_blob(self, sha: str) -> bytes:
        return self.blob_path(sha).read_bytes()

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
        map_delta: dict[str, Any],
        frames_expected: int | None = None,
        job: dict[str, Any] | None = None,
    ) -> SessionRecord:
        """Inserts a session with its initial map (``LandmarkMap.take_delta(full=True)``)."""
        now = time.time()
        with self._write() as conn:
            conn.execute(
                "INSERT INTO sessions (id, tenant, name, kind, status, camera, options, created, "
                "updated, version, map_revision, frames_expected, job) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 0, 0, ?, ?)",
                (
                    session_id,
                    tenant,
                    name,
                    kind,
                    status,
                    json.dumps(camera),
                    json.dumps(options),
                    now,
                    now,
                    frames_expected,
                    json.dumps(job) if job else None,
                ),
            )
            _write_map_delta(conn, session_id, {**map_delta, "full": True}, 0)
        return self.get_session(session_id)

    def get_session(self, session_id: str) -> SessionRecord:
        row = self._conn.execute(
            f"SELECT {_SESSION_COLUMNS} FROM sessions s WHERE s.id = ?", (session_id,)
        ).fetchone()
        if row is None:
            raise NotFound(session_id)
        return _session(row)

    def list_sessions(self, tenant: str) -> list[SessionRecord]:
        rows = self._conn.execute(
            f"SELECT {_SESSION_COLUMNS} FROM sessions s WHERE s.tenant = ? ORDER BY s.created",
            (tenant,),
        ).fetchall()
        return [_session(r) for r in rows]

    def sessions_with_jobs(self) -> list[SessionRecord]:
        rows = self._conn.execute(
            f"SELECT {_SESSION_COLUMNS} FROM sessions s WHERE s.job IS NOT NULL ORDER BY s.created"
        ).fetchall()
        return [_session(r) for r in rows]

    def update_session(self, session_id: str, **fields: Any) -> SessionRecord:
        """Sets ``status``, ``job``, ``error`` or ``frames_expected`` (no version change)."""
        allowed = {"status", "job", "error", "frames_expected"}
        if not fields or set(fields) - allowed:
            raise ValueError(f"update_session: fields must be among {sorted(allowed)}")
        values = [json.dumps(v) if k == "job" and v is not None else v for k, v in fields.items()]
        sets = ", ".join(f"{k} = ?" for k in fields)
        with self._write() as conn:
            cur = conn.execute(
                f"UPDATE sessions SET {sets}, updated = ? WHERE id = ?",
                (*values, time.time(), session_id),
            )
            if cur.rowcount == 0:
                raise NotFound(session_id)
        return self.get_session(session_id)

    def delete_session(self, session_id: str) -> int:
        """Deletes the session, its frames and map, and the image blobs no row names any more.

        Returns:
            The number of blobs removed.

        Each orphaned blob is renamed aside inside the deleting transaction and unlinked after
        it commits. A frame commit checks its image blob exists inside ITS transaction
        (:class:`BlobMissing` → the writer writes the bytes again), so a concurrent frame of
        another session with the same image never ends up naming a removed blob; a process
        killed before the commit leaves the renamed blob for :meth:`_sweep` to restore.
        """
        aside: list[Path] = []
        try:
            with self._write() as conn:
                shas = [r[0] for r in conn.execute(
                    "SELECT DISTINCT image_sha FROM frames "
                    "WHERE session_id = ? AND image_sha IS NOT NULL", (session_id,),
                )]  # fmt: skip
                for table in ("frames", "map_frames", "map_landmarks"):
                    conn.execute(f"DELETE FROM {table} WHERE session_id = ?", (session_id,))
                if conn.execute("DELETE FROM sessions WHERE id = ?", (session_id,)).rowcount == 0:
                    raise NotFound(session_id)
                for sha in shas:
                    if _blob_referenced(conn, sha):
                        continue
                    path = self.blob_path(sha)
                    trash = path.with_name(f"{sha}.trash-{os.getpid()}-{time.time_ns()}")
                    try:
                        os.replace(path, trash)
                    except FileNotFoundError:
                        continue
                    aside.append(trash)
        except BaseException:
            for trash in aside:  # not deleted after all: put the blobs back
                os.replace(trash, self.blob_path(trash.name.split(".trash-")[0]))
            raise
        for trash in aside:
            trash.unlink(missing_ok=True)
        return len(aside)

    def load_map_parts(
        self, session_id: str
    ) -> tuple[int, dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
        """(version, header, frame records, landmark records) of a session's map.

        Read in one transaction, so the parts are one consistent snapshot.
        """
        conn = self._conn
        conn.execute("BEGIN")
        try:
            row = conn.execute(
                "SELECT version, map_header FROM sessions WHERE id = ?", (session_id,)
            ).fetchone()
            if row is None:
                raise NotFound(session_id)
            frames = conn.execute(
                "SELECT state FROM map_frames WHERE session_id = ? ORDER BY idx", (session_id,)
            ).fetchall()
            landmarks = conn.execute(
                "SELECT state FROM map_landmarks WHERE session_id = ? AND state IS NOT NULL "
                "ORDER BY landmark_id",
                (session_id,),
            ).fetchall()
        finally:
            conn.execute("COMMIT")
        return (
            row[0],
            decode_state(row[1]),
            [decode_state(r[0]) for r in frames],
            [decode_state(r[0]) for r in landmarks],
        )

    def load_map_changes(self, session_id: str, since: int) -> tuple[int, dict[str, Any]] | None:
        """What a reader holding the map at version ``since`` lacks, as one map delta.

        Returns:
            (version, delta) with the latest header, every frame and landmark row written
            after ``since`` and the landmarks merged away since (``delta`` suits
            ``LandmarkMap.apply_delta``), read in one snapshot; None when a full rewrite
            (a re-run) happened after ``since``: then reload with :meth:`load_map_parts`.

        Raises:
            NotFound: no such session.
        """
        conn = self._conn
        conn.execute("BEGIN")
        try:
            row = conn.execute(
                "SELECT version, map_header, map_base FROM sessions WHERE id = ?", (session_id,)
            ).fetchone()
            if row is None:
                raise NotFound(session_id)
            if row[2] > since or row[0] < since:
                return None
            frames = conn.execute(
                "SELECT state FROM map_frames WHERE session_id = ? AND version > ? ORDER BY idx",
                (session_id, since),
            ).fetchall()
            landmarks = conn.execute(
                "SELECT landmark_id, state FROM map_landmarks WHERE session_id = ? "
                "AND version > ? ORDER BY landmark_id",
                (session_id, since),
            ).fetchall()
        finally:
            conn.execute("COMMIT")
        delta = {
            "header": decode_state(row[1]),
            "frames": [decode_state(r[0]) for r in frames],
            "landmarks": [decode_state(r[1]) for r in landmarks if r[1] is not None],
            "deleted_landmarks": [r[0] for r in landmarks if r[1] is None],
            "full": False,
        }
        return row[0], delta

    def session_version(self, session_id: str) -> int:
        row = self._conn.execute(
            "SELECT version FROM sessions WHERE id = ?", (session_id,)
        ).fetchone()
        if row is None:
            raise NotFound(session_id)
        return int(row[0])

    # -- frames -----------------------------------------------------------------------------

    def commit_frames(
        self,
        session_id: str,
        expected_version: int,
        frames: list[FrameRecord],
        map_delta: dict[str, Any],
        map_revision: int,
        replace_all: bool = False,
    ) -> int:
        """Writes frames and the map update they produced in ONE transaction.

        Group commit: commits that threads of this process request while another one is
        being written are written together, in the next transaction — each inside its own
        savepoint, with its own version check, so one conflicting request does not affect
        the others — and share its commit (one WAL fsync for all of them). Every caller
        returns only once the transaction holding its rows has committed. This also keeps
        the threads of one process from queueing on SQLite's writer lock (whose busy
        handler sleeps in steps of milliseconds).

        Args:
            session_id: the session.
            expected_version: the session version the map update was computed from.
            frames: rows to insert or replace.
            map_delta: the map's ``take_delta()`` for these frames (``full=True`` when the
                map was rebuilt: its stored parts are replaced).
            map_revision: the map's revision after these frames.
            replace_all: delete the session's other frames first (a re-run rewrites them all).

        Returns:
            The new session version.

        Raises:
            VersionConflict: the session's version is no longer ``expected_version``.
            NotFound: the session does not exist (deleted meanwhile).
        """
        request = _CommitRequest(
            (session_id, expected_version, frames, map_delta, map_revision, replace_all)
        )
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
        return request.version

    def _write_batch(self, batch: list[_CommitRequest]) -> None:
        """One transaction for ``batch``; sets each request's version or error."""
        try:
            with self._write() as conn:
                for r in batch:
                    conn.execute("SAVEPOINT frame_commit")
                    try:
                        for f in r.args[2]:
                            if f.image_sha is not None and not self.blob_path(f.image_sha).exists():
                                raise BlobMissing(f.image_sha)
                        r.version = _commit_one(conn, *r.args)
                    except Exception as exc:  # this request only; the others go on
                        conn.execute("ROLLBACK TO frame_commit")
                        r.error = exc
                    conn.execute("RELEASE frame_commit")
        except BaseException as exc:  # the transaction failed: nothing of it is durable
            for r in batch:
                if r.error is None:
                    r.version, r.error = None, exc
            if not isinstance(exc, Exception):
                raise

    def get_frame(self, session_id: str, index: int) -> FrameRecord:
        row = self._conn.execute(
            f"SELECT {_FRAME_COLUMNS} FROM frames WHERE session_id = ? AND idx = ?",
            (session_id, index),
        ).fetchone()
        if row is None:
            raise NotFound((session_id, index))
        return _frame(row)

    def iter_frames(self, session_id: str) -> Iterator[FrameRecord]:
        """All frames of a session in index order (read in one snapshot)."""
        rows = self._conn.execute(
            f"SELECT {_FRAME_COLUMNS} FROM frames WHERE session_id = ? ORDER BY idx",
            (session_id,),
        ).fetchall()
        for row in rows:
            yield _frame(row)

    def frame_indices(self, session_id: str) -> list[int]:
        rows = self._conn.execute(
            "SELECT idx FROM frames WHERE session_id = ? ORDER BY idx", (session_id,)
        ).fetchall()
        return [r[0] for r in rows]

    # -- models -----------------------------------------------------------------------------

    def add_model(self, tenant: str, version: str, name: str, sha256: str, size: int) -> None:
        with self._write() as conn:
            conn.execute(
                "INSERT OR IGNORE INTO models (tenant, version, name, sha256, size, created) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (tenant, version, name, sha256, size, time.time()),
            )

    def list_models(self, tenant: str) -> list[dict[str, Any]]:
        """Models visible to ``tenant`` (its own and the shared ones), oldest first."""
        rows = self._conn.execute(
            "SELECT tenant, version, name, sha256, size, created FROM models "
            "WHERE tenant IN ('', ?) ORDER BY created",
            (tenant,),
        ).fetchall()
        keys = ("tenant", "version", "name", "sha256", "size", "created")
        return [dict(zip(keys, r, strict=True)) for r in rows]

    def get_model(self, tenant: str, version: str) -> dict[str, Any]:
        for model in self.list_models(tenant):
            if model["version"] == version:
                return model
        raise NotFound(version)

    def set_active_model(self, tenant: str, version: str) -> None:
        with self._write() as conn:
            conn.execute(
                "INSERT INTO active_models (tenant, version) VALUES (?, ?) "
                "ON CONFLICT (tenant) DO UPDATE SET version = excluded.version",
                (tenant, version),
            )
            conn.execute(
                "INSERT INTO model_activations (tenant, version, at) VALUES (?, ?, ?)",
                (tenant, version, time.time()),
            )

    def fail_model(self, version: str, error: str) -> None:
        """Records that ``version`` failed at run time; every tenant that had it active goes
        back to its latest earlier activation of a model that has not failed (or, with none,
        to the shared default)."""
        with self._write() as conn:
            conn.execute(
                "INSERT OR IGNORE INTO model_failures (version, error, at) VALUES (?, ?, ?)",
                (version, error, time.time()),
            )
            tenants = [r[0] for r in conn.execute(
                "SELECT tenant FROM active_models WHERE version = ?", (version,)
            )]  # fmt: skip
            for tenant in tenants:
                row = conn.execute(
                    "SELECT version FROM model_activations WHERE tenant = ? AND version NOT IN "
                    "(SELECT version FROM model_failures) ORDER BY at DESC LIMIT 1",
                    (tenant,),
                ).fetchone()
                if row is None:
                    conn.execute("DELETE FROM active_models WHERE tenant = ?", (tenant,))
                else:
                    conn.execute(
                        "UPDATE active_models SET version = ? WHERE tenant = ?", (row[0], tenant)
                    )

    def clear_model_failure(self, version: str) -> None:
        with self._write() as conn:
            conn.execute("DELETE FROM model_failures WHERE version = ?", (version,))

    def model_failure(self, version: str) -> str | None:
        """Why ``version`` failed at run time, or None if it has not."""
        row = self._conn.execute(
            "SELECT error FROM model_failures WHERE version = ?", (version,)
        ).fetchone()
        return row[0] if row else None

    def failed_models(self) -> set[str]:
        return {r[0] for r in self._conn.execute("SELECT version FROM model_failures")}

    def active_model(self, tenant: str) -> str | None:
        row = self._conn.execute(
            "SELECT version FROM active_models WHERE tenant = ?", (tenant,)
        ).fetchone()
        return row[0] if row else None
