"""The ``jobs`` queue: one row per pending background job, leased by the replica running it.

Sessions that already hold a job (``sessions.job``, resumed by every process until now) are
queued, so an upgraded store resumes them exactly once.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import time

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "jobs",
        sa.Column(
            "session_id",
            sa.Text,
            sa.ForeignKey("sessions.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column("state", sa.Text, nullable=False),
        sa.Column("owner", sa.Text),
        sa.Column("lease_until", sa.Double),
        sa.Column("heartbeat", sa.Double),
        sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
        sa.Column("created", sa.Double, nullable=False),
    )
    op.create_index("jobs_claim", "jobs", ["state", "lease_until"])
    op.execute(
        sa.text(
            "INSERT INTO jobs (session_id, state, attempts, created) "
            "SELECT id, 'queued', 0, :now FROM sessions WHERE job IS NOT NULL"
        ).bindparams(now=time.time())
    )
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 4")


def downgrade() -> None:
    op.drop_index("jobs_claim", "jobs")
    op.drop_table("jobs")
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 3")
