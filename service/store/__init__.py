"""The store: rows on one SQLAlchemy Engine — SQLite (WAL) under the data directory by
default, PostgreSQL when ``SELFSUP3D_DATABASE_URL=postgresql://…`` — and content-addressed
blobs in a directory.

Durability: blob bytes (images, models) are written to a temporary file, fsynced and renamed
into place *before* the transaction that references them commits; SQLite runs
``synchronous=FULL`` (PostgreSQL: ``synchronous_commit=on``). With ``fsync=False`` (setting
``SELFSUP3D_FSYNC=false``) nothing is fsynced and SQLite runs ``synchronous=NORMAL``
(PostgreSQL ``synchronous_commit=off``): still safe against process crashes, not against
power loss. A committed frame therefore survives ``kill -9`` together with its image, its
detections and the map state it produced — all written in one transaction.

The landmark map is stored in parts (see :meth:`mapping.landmark_map.LandmarkMap.take_delta`,
:mod:`mapping.map.delta` and :mod:`.maps`), the map's own bytes kept as they are: a small
header and the map's counters on the session row, one row per map frame (``map_frames``)
one per landmark (``map_landmarks``) and the landmarks' observation rows in appended runs
(``map_observations``). A frame commit upserts only what that frame changed — the rows a
landmark gained, not all of its rows — and deletes merged-away landmarks (a tombstone row),
so its cost grows neither with the length of the session nor with that of a track. Map rows carry the session version that wrote them: a reader whose
cached map is at version ``v`` catches up with the rows written after ``v``
(:meth:`Store.load_map_changes`) instead of reloading everything
(:meth:`Store.load_map_parts`, one snapshot).

Schema: Alembic revisions, applied at open (:mod:`.migrate`); stores made before Alembic
(SQLite ``PRAGMA user_version`` 0 or 1) are upgraded in place; a newer schema is refused.

Concurrency: a frame commit is one transaction that locks the session row (SQLite: ``BEGIN
IMMEDIATE``, the writer lock; PostgreSQL: ``SELECT … FOR UPDATE``) and checks its
``version`` against the one the caller read before it did the map update: if another worker
or process committed in between, the commit raises :class:`VersionConflict` and the caller
redoes the update on fresh state. Heavy work (image decoding, inference, the map update)
happens outside the transaction. Within a process, concurrent frame commits are
group-committed (:meth:`Store.commit_frames`): those that arrive while one transaction is
being written share the next one and its fsync, each in its own savepoint with its own
version check.
"""

from .core import Store
from .job_rows import LeaseLost
from .migrate import HEAD, SCHEMA_VERSION, SchemaTooNew
from .records import (
    BlobMissing,
    FrameRecord,
    NotFound,
    SessionRecord,
    VersionConflict,
    decode_state,
    encode_state,
)

__all__ = [
    "HEAD",
    "SCHEMA_VERSION",
    "BlobMissing",
    "FrameRecord",
    "LeaseLost",
    "NotFound",
    "SchemaTooNew",
    "SessionRecord",
    "Store",
    "VersionConflict",
    "decode_state",
    "encode_state",
]
