"""The store's tables, declared once (SQLAlchemy Core); the same on SQLite and PostgreSQL.

JSON documents (camera, options, frame poses ``T_world_cam``, detections, job) are TEXT; map
parts are the map's own bytes (``mapping.map.delta``), kept as they are. Times are seconds
since the epoch. These declarations are the current head of the Alembic revisions in
``migrations/versions``.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Column,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    Table,
    Text,
)

__all__ = [
    "active_models",
    "blobs",
    "corrections",
    "frames",
    "jobs",
    "map_frames",
    "map_landmarks",
    "map_observations",
    "metadata",
    "model_activations",
    "model_failures",
    "models",
    "sessions",
]

metadata = MetaData()

sessions = Table(
    "sessions",
    metadata,
    Column("id", Text, primary_key=True),
    Column("tenant", Text, nullable=False),
    Column("name", Text, nullable=False),
    Column("kind", Text, nullable=False),  # 'stream' | 'drive_log'
    Column("status", Text, nullable=False),  # 'open' | 'processing' | 'closed' | 'failed'
    Column("camera", Text, nullable=False),  # JSON Camera.as_dict()
    Column("options", Text, nullable=False),  # JSON session options
    Column("created", Double, nullable=False),
    Column("updated", Double, nullable=False),
    # advances on every committed change of frames/map
    Column("version", Integer, nullable=False, server_default="0"),
    Column("map_header", LargeBinary),  # the map's header bytes (MapDelta.header)
    # version of the last full map write (readers older than it reload)
    Column("map_base", Integer, nullable=False, server_default="0"),
    # the map's counters (MapDelta.revision, MapDelta.next_id), with every commit
    Column("map_revision", Integer, nullable=False, server_default="0"),
    Column("map_next_id", Integer, nullable=False, server_default="0"),
    # version that wrote map_header (readers at it or later hold that header)
    Column("map_header_version", Integer, nullable=False, server_default="0"),
    Column("frames_expected", Integer),  # drive logs: frames in the log
    Column("job", Text),  # JSON description of a pending background job
    Column("error", Text),
    Index("sessions_tenant", "tenant", "created"),
)

frames = Table(
    "frames",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("idx", Integer, primary_key=True),
    Column("timestamp", Double, nullable=False),
    # JSON 16 numbers, row-major (4, 4): the one stored copy of the frame's pose (map_frames
    # parts omit it, see maps.py). Mixed case, so hand-written PostgreSQL SQL quotes it.
    Column("T_world_cam", Text, nullable=False),
    Column("image_sha", Text),  # blob name of the image bytes, NULL if none
    Column("image_ext", Text),  # 'png' | 'jpg'
    Column("detections", Text, nullable=False),  # JSON list of Detection.as_dict()
    Column("source", Text, nullable=False),  # 'model' | 'precomputed'
    Column("model_version", Text),
    Column("request_hash", Text, nullable=False),  # identifies the request (idempotent retries)
    Column("created", Double, nullable=False),
    Index("frames_image", "image_sha"),
)

map_frames = Table(  # the map's record of each frame
    "map_frames",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("idx", Integer, primary_key=True),
    Column("version", Integer, nullable=False),  # the session version that wrote it
    Column("state", LargeBinary, nullable=False),  # FramePart.record (no pose: see maps.py)
    Index("map_frames_version", "session_id", "version"),
    sqlite_with_rowid=False,
)

map_landmarks = Table(
    "map_landmarks",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("landmark_id", Integer, primary_key=True),
    Column("version", Integer, nullable=False),  # the session version that wrote it
    # LandmarkPart.fused: its fields without its observation rows (those are in
    # map_observations); NULL: merged away
    Column("state", LargeBinary),
    Index("map_landmarks_version", "session_id", "version"),
    sqlite_with_rowid=False,
)

map_observations = Table(  # a landmark's observation rows, in appended runs (see maps.py)
    "map_observations",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("landmark_id", Integer, primary_key=True),
    Column("first_row", Integer, primary_key=True),  # the run's first row in the landmark's
    Column("version", Integer, nullable=False),  # the session version that wrote it
    Column("rows", LargeBinary, nullable=False),  # LandmarkPart.rows() from first_row on
    Index("map_observations_version", "session_id", "version"),
    sqlite_with_rowid=False,
)

models = Table(
    "models",
    metadata,
    Column("tenant", Text, primary_key=True),  # '' = shared by every tenant (the builtin)
    Column("version", Text, primary_key=True),
    Column("name", Text, nullable=False),
    Column("sha256", Text, nullable=False),
    Column("size", BigInteger, nullable=False),
    Column("created", Double, nullable=False),
)

active_models = Table(
    "active_models",
    metadata,
    Column("tenant", Text, primary_key=True),
    Column("version", Text, nullable=False),
)

model_activations = Table(  # every activation, for falling back
    "model_activations",
    metadata,
    Column("tenant", Text, nullable=False),
    Column("version", Text, nullable=False),
    Column("at", Double, nullable=False),
    Index("model_activations_tenant", "tenant", "at"),
)

model_failures = Table(  # models that failed at run time
    "model_failures",
    metadata,
    Column("version", Text, primary_key=True),
    Column("error", Text, nullable=False),
    Column("at", Double, nullable=False),
)

blobs = Table(  # blob bytes when SELFSUP3D_BLOB_STORE=postgres (else in the blob directory)
    "blobs",
    metadata,
    Column("sha", Text, primary_key=True),  # SHA-256 of data, hex
    Column("size", BigInteger, nullable=False),
    Column("data", LargeBinary, nullable=False),
)

jobs = Table(  # the queue of background jobs (the job itself is described in sessions.job)
    "jobs",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("state", Text, nullable=False),  # 'queued' | 'running'
    Column("owner", Text),  # the replica holding the lease (NULL: queued)
    Column("lease_until", Double),  # the lease's expiry: past it, another replica may claim
    # When the job's tenant was last served (the claims serve the least recent first): the
    # claim, its owner's renewals, a yield; when a job ends, its tenant's queued jobs.
    Column("heartbeat", Double),
    Column("attempts", Integer, nullable=False, server_default="0"),  # claims so far
    Column("created", Double, nullable=False),
    Index("jobs_claim", "state", "lease_until"),
)

corrections = Table(  # a person's corrections of a session's labels, in the order made
    "corrections",
    metadata,
    Column("session_id", Text, ForeignKey("sessions.id", ondelete="CASCADE"), primary_key=True),
    Column("seq", Integer, primary_key=True),  # 1, 2, … per session
    Column("id", Text, nullable=False),  # "c" + seq, six digits
    Column("op", Text, nullable=False),
    Column("reviewer", Text, nullable=False),
    Column("body", Text, nullable=False),  # JSON mapping.review.Correction.as_dict()
    Column("version", Integer, nullable=False),  # the session version it committed
    Column("undone", Integer),  # the session version that undid it (NULL: live)
    Column("created", Double, nullable=False),
)
