"""The layout of PRAGMA user_version 1: the map in parts (``map_frames``, ``map_landmarks``).

Creates the tables of that layout that are missing. A version-0 SQLite database (the whole
map state as zlib(JSON) in ``sessions.map_state``) is migrated in place: the column becomes
the map header, and each stored state is split into its frame and landmark rows, stamped
with the session's version (a full write: ``map_base`` = that version).

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import json
import zlib

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def _encode(state: dict) -> bytes:
    return zlib.compress(json.dumps(state, separators=(",", ":")).encode(), level=1)


def _decode(blob: bytes) -> dict:
    state: dict = json.loads(zlib.decompress(blob))  # encoded from a dict
    return state


def _create_missing(existing: set[str]) -> None:

    def session_fk() -> sa.ForeignKey:
        return sa.ForeignKey("sessions.id", ondelete="CASCADE")

    if "sessions" not in existing:
        op.create_table(
            "sessions",
            sa.Column("id", sa.Text, primary_key=True),
            sa.Column("tenant", sa.Text, nullable=False),
            sa.Column("name", sa.Text, nullable=False),
            sa.Column("kind", sa.Text, nullable=False),
            sa.Column("status", sa.Text, nullable=False),
            sa.Column("camera", sa.Text, nullable=False),
            sa.Column("options", sa.Text, nullable=False),
            sa.Column("created", sa.Double, nullable=False),
            sa.Column("updated", sa.Double, nullable=False),
            sa.Column("version", sa.Integer, nullable=False, server_default="0"),
            sa.Column("map_header", sa.LargeBinary),
            sa.Column("map_base", sa.Integer, nullable=False, server_default="0"),
            sa.Column("map_revision", sa.Integer, nullable=False, server_default="0"),
            sa.Column("frames_expected", sa.Integer),
            sa.Column("job", sa.Text),
            sa.Column("error", sa.Text),
        )
        op.create_index("sessions_tenant", "sessions", ["tenant", "created"])
    if "frames" not in existing:
        op.create_table(
            "frames",
            sa.Column("session_id", sa.Text, session_fk(), primary_key=True),
            sa.Column("idx", sa.Integer, primary_key=True),
            sa.Column("timestamp", sa.Double, nullable=False),
            sa.Column("pose", sa.Text, nullable=False),
            sa.Column("image_sha", sa.Text),
            sa.Column("image_ext", sa.Text),
            sa.Column("detections", sa.Text, nullable=False),
            sa.Column("source", sa.Text, nullable=False),
            sa.Column("model_version", sa.Text),
            sa.Column("request_hash", sa.Text, nullable=False),
            sa.Column("created", sa.Double, nullable=False),
        )
    for name, key in (("map_frames", "idx"), ("map_landmarks", "landmark_id")):
        if name in existing:
            continue
        op.create_table(
            name,
            sa.Column("session_id", sa.Text, session_fk(), primary_key=True),
            sa.Column(key, sa.Integer, primary_key=True),
            sa.Column("version", sa.Integer, nullable=False),
            sa.Column("state", sa.LargeBinary, nullable=name == "map_landmarks"),
            sqlite_with_rowid=False,
        )
        op.create_index(f"{name}_version", name, ["session_id", "version"])
    if "models" not in existing:
        op.create_table(
            "models",
            sa.Column("tenant", sa.Text, primary_key=True),
            sa.Column("version", sa.Text, primary_key=True),
            sa.Column("name", sa.Text, nullable=False),
            sa.Column("sha256", sa.Text, nullable=False),
            sa.Column("size", sa.BigInteger, nullable=False),
            sa.Column("created", sa.Double, nullable=False),
        )
    if "active_models" not in existing:
        op.create_table(
            "active_models",
            sa.Column("tenant", sa.Text, primary_key=True),
            sa.Column("version", sa.Text, nullable=False),
        )


def _split_legacy_states() -> None:
    """Every ``sessions.map_header`` (still a whole state) → header + frame/landmark rows."""
    bind = op.get_bind()
    sessions = sa.table(
        "sessions", sa.column("id"), sa.column("map_header"), sa.column("version"),
        sa.column("map_base"),
    )  # fmt: skip
    parts = {
        "map_frames": sa.table("map_frames", sa.column("session_id"), sa.column("idx"),
                               sa.column("version"), sa.column("state")),
        "map_landmarks": sa.table("map_landmarks", sa.column("session_id"),
                                  sa.column("landmark_id"), sa.column("version"),
                                  sa.column("state")),
    }  # fmt: skip
    rows = bind.execute(sa.select(sessions.c.id, sessions.c.map_header, sessions.c.version))
    for session_id, blob, version in rows.all():
        state = _decode(blob)
        header = {k: v for k, v in state.items() if k not in ("frames", "landmarks")}
        frames = [{"session_id": session_id, "idx": int(f["index"]), "version": version,
                   "state": _encode(f)} for f in state.get("frames", [])]  # fmt: skip
        landmarks = [{"session_id": session_id, "landmark_id": int(lm["id"]),
                      "version": version, "state": _encode(lm)}
                     for lm in state.get("landmarks", [])]  # fmt: skip
        for table, values in ((parts["map_frames"], frames), (parts["map_landmarks"], landmarks)):
            if values:
                bind.execute(sa.insert(table), values)
        bind.execute(
            sa.update(sessions)
            .where(sessions.c.id == session_id)
            .values(map_header=_encode(header), map_base=version)
        )


def upgrade() -> None:
    bind = op.get_bind()
    inspector = sa.inspect(bind)
    existing = set(inspector.get_table_names())
    legacy = "sessions" in existing and "map_state" in {
        c["name"] for c in inspector.get_columns("sessions")
    }
    if legacy:  # only ever SQLite: version 0 predates PostgreSQL support
        op.execute("ALTER TABLE sessions RENAME COLUMN map_state TO map_header")
        op.execute("ALTER TABLE sessions ADD COLUMN map_base INTEGER NOT NULL DEFAULT 0")
    _create_missing(existing)
    if legacy:
        _split_legacy_states()
    if bind.dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 1")


def downgrade() -> None:
    for name in ("active_models", "models", "map_landmarks", "map_frames", "frames", "sessions"):
        op.drop_table(name)
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 0")
