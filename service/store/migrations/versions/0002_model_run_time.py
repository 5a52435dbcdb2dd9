"""Run-time model tables (``model_activations``, ``model_failures``) and ``frames_image``.

Stores of user_version 1 made before these existed lack them; later ones have them (the
old code created them with IF NOT EXISTS), so each is created only where missing.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    bind = op.get_bind()
    inspector = sa.inspect(bind)
    existing = set(inspector.get_table_names())
    if "model_activations" not in existing:
        op.create_table(
            "model_activations",
            sa.Column("tenant", sa.Text, nullable=False),
            sa.Column("version", sa.Text, nullable=False),
            sa.Column("at", sa.Double, nullable=False),
        )
        op.create_index("model_activations_tenant", "model_activations", ["tenant", "at"])
    if "model_failures" not in existing:
        op.create_table(
            "model_failures",
            sa.Column("version", sa.Text, primary_key=True),
            sa.Column("error", sa.Text, nullable=False),
            sa.Column("at", sa.Double, nullable=False),
        )
    if "frames_image" not in {i["name"] for i in inspector.get_indexes("frames")}:
        op.create_index("frames_image", "frames", ["image_sha"])
    if bind.dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 2")


def downgrade() -> None:
    op.drop_index("frames_image", "frames")
    op.drop_table("model_failures")
    op.drop_table("model_activations")
    if op.get_bind().dialect.name == "sqlite":
        op.execute("PRAGMA user_version = 1")
