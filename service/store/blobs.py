"""Content-addressed blobs (images, models): in a directory, ``blobs/<sha[:2]>/<sha>`` (the
default; a shared volume for replicas), or in the database's ``blobs`` table.

Directory: bytes are written to a temporary file, fsynced and renamed into place (then the
directory is fsynced) *before* the transaction that names them commits. A deletion renames a
blob aside (``<sha>.trash-<pid>-<ns>``) inside its transaction and unlinks it after the
commit; :meth:`BlobDir.sweep` restores or removes what a killed process left. Database: a
blob is a row committed before the frame that names it; a deletion deletes the row in the
deleting transaction. Both offer ``put``, ``get``, ``path``, ``exists_in(conn, sha)`` (inside
a commit's transaction), ``remove(conn, sha)`` (inside a deletion's) and ``sweep``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import Connection, Engine, delete, select

from .engine import insert_ignore
from .tables import blobs

__all__ = ["BlobDir", "DatabaseBlobs", "blob_store"]

BLOB_STORES = ("directory", "postgres")


def blob_store(
    kind: str, root: Path, fsync: bool, writer: Engine, reader: Engine
) -> BlobDir | DatabaseBlobs:
    """The blob store ``kind`` names: ``directory`` (``root``, the default) or ``postgres``
    (rows of the store's PostgreSQL database; ``root`` only caches files).

    Raises:
        ValueError: an unknown kind, or ``postgres`` on another engine.
    """
    if kind not in BLOB_STORES:
        raise ValueError(f"blob_store: expected one of {BLOB_STORES}, got {kind!r}")
    if kind == "directory":
        return BlobDir(root, fsync)
    if writer.dialect.name != "postgresql":
        raise ValueError("blob_store: 'postgres' needs the PostgreSQL engine (database_url)")
    return DatabaseBlobs(writer, reader, root.parent / "blob-cache")


class BlobDir:
    """The blob directory ``root``; ``fsync=False`` skips the fsyncs (crash-safe only)."""

    def __init__(self, root: Path, fsync: bool):
        self.root, self.fsync = root, fsync
        root.mkdir(parents=True, exist_ok=True)

    def path(self, sha: str) -> Path:
        return self.root / sha[:2] / sha

    def exists_in(self, conn: Connection, sha: str) -> bool:
        return self.path(sha).exists()

    def remove(self, conn: Connection, sha: str) -> _Removal | None:
        """Sets the blob aside; ``done()`` unlinks it, ``undo()`` puts it back."""
        trash = self.set_aside(sha)
        if trash is None:
            return None
        return _Removal(done=lambda: trash.unlink(missing_ok=True),
                        undo=lambda: self.restore(trash))  # fmt: skip

    def get(self, sha: str) -> bytes:
        return self.path(sha).read_bytes()

    def put(self, data: bytes) -> str:
        """Writes bytes durably (fsync + atomic rename) under their SHA-256; returns the hash."""
        sha = hashlib.sha256(data).hexdigest()
        path = self.path(sha)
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
        if self.fsync:
            dir_fd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        return sha

    def set_aside(self, sha: str) -> Path | None:
        """Renames the blob aside (a deletion not yet committed); None if it is not there."""
        path = self.path(sha)
        trash = path.with_name(f"{sha}.trash-{os.getpid()}-{time.time_ns()}")
        try:
            os.replace(path, trash)
        except FileNotFoundError:
            return None
        return trash

    def restore(self, trash: Path) -> None:
        """Puts a blob set aside back (its deletion did not commit)."""
        os.replace(trash, self.path(trash.name.split(".trash-")[0]))

    def sweep(self, cutoff: float, referenced: Callable[[str], bool]) -> None:
        """Removes temporary files older than ``cutoff`` (a live write's are seconds old);
        blobs set aside by a deletion that never committed go back where ``referenced(sha)``,
        else they are removed."""
        for path in self.root.glob("*/.tmp-*"):
            try:
                if path.stat().st_mtime < cutoff:
                    path.unlink()
            except FileNotFoundError:
                pass
        for path in self.root.glob("*/*.trash-*"):
            if referenced(path.name.split(".trash-")[0]):
                self.restore(path)
            else:
                path.unlink(missing_ok=True)


class _Removal:
    """A blob deleted inside a transaction not yet committed: ``done()`` after the commit,
    ``undo()`` after a rollback."""

    def __init__(self, done: Callable[[], None], undo: Callable[[], None]):
        self.done, self.undo = done, undo


class DatabaseBlobs:
    """Blobs as rows of the ``blobs`` table (``SELFSUP3D_BLOB_STORE=postgres``): replicas
    share them through the database, and a deletion is part of the deleting transaction.

    :meth:`path` materialises a blob as a file under ``cache_dir`` for readers that need one
    (onnxruntime loads models from paths); the cache is content-addressed like the
    directory, so a cached file is never stale.
    """

    def __init__(self, writer: Engine, reader: Engine, cache_dir: Path):
        self._writer, self._reader = writer, reader
        self._files = BlobDir(cache_dir, fsync=False)  # a cache: rebuilt from the rows

    def put(self, data: bytes) -> str:
        """Inserts the bytes under their SHA-256 (committed when this returns)."""
        sha = hashlib.sha256(data).hexdigest()
        if self._has(sha):
            return sha
        with self._writer.begin() as conn:
            insert_ignore(conn, blobs, {"sha": sha, "size": len(data), "data": data})
        return sha

    def get(self, sha: str) -> bytes:
        with self._reader.connect() as conn:
            data = conn.execute(select(blobs.c.data).where(blobs.c.sha == sha)).scalar()
        if data is None:
            raise FileNotFoundError(f"blob {sha}")
        return bytes(data)

    def path(self, sha: str) -> Path:
        path = self._files.path(sha)
        if not path.exists():
            try:
                written = self._files.put(self.get(sha))
            except FileNotFoundError:
                return path  # (a missing blob: the caller's read fails as for a directory)
            assert written == sha, "a blob row holds other bytes than its hash"
        return path

    def _has(self, sha: str) -> bool:
        with self._reader.connect() as conn:
            return self.exists_in(conn, sha)

    def exists_in(self, conn: Connection, sha: str) -> bool:
        return conn.execute(select(1).where(blobs.c.sha == sha)).first() is not None

    def remove(self, conn: Connection, sha: str) -> _Removal | None:
        if conn.execute(delete(blobs).where(blobs.c.sha == sha)).rowcount == 0:
            return None
        return _Removal(done=lambda: self._files.path(sha).unlink(missing_ok=True), undo=_noop)

    def sweep(self, cutoff: float, referenced: Callable[[str], bool]) -> None:
        self._files.sweep(cutoff, referenced)


def _noop() -> None:
    pass
