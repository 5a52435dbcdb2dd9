"""Content-addressed blobs (images, models) in a directory: ``blobs/<sha[:2]>/<sha>``.

Bytes are written to a temporary file, fsynced and renamed into place (then the directory
is fsynced) *before* the transaction that names them commits. A deletion renames a blob
aside (``<sha>.trash-<pid>-<ns>``) inside its transaction and unlinks it after the commit;
:meth:`BlobDir.sweep` restores or removes what a killed process left.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["BlobDir"]


class BlobDir:
    """The blob directory ``root``; ``fsync=False`` skips the fsyncs (crash-safe only)."""

    def __init__(self, root: Path, fsync: bool):
        self.root, self.fsync = root, fsync
        root.mkdir(parents=True, exist_ok=True)

    def path(self, sha: str) -> Path:
        return self.root / sha[:2] / sha

    def exists(self, sha: str) -> bool:
        return self.path(sha).exists()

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
