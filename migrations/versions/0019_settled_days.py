"""settled_day and community.settle_after: statements become final

Revision ID: 0019
Revises: 0018
Create Date: 2026-12-24 05:00:00

A local day's statement lines are stored once its meter window closed (``settle_after``, default
PT48H, after the day's end) and are read from then on, never recomputed: deleting or editing a
building, a late meter upload or a new imbalance or surplus rule never changes a final day.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0019"
down_revision: str | None = "0018"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("settle_after", sa.String(length=16), nullable=False, server_default="PT48H"))
    op.create_table(
        "settled_day",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("community_id", sa.Integer(), nullable=False),
        sa.Column("day", sa.String(length=10), nullable=False),
        sa.Column("start_at", sa.DateTime(), nullable=False),
        sa.Column("end_at", sa.DateTime(), nullable=False),
        sa.Column("lines", sa.JSON(), nullable=False),
        sa.Column("settled_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["community_id"],
            ["community.id"],
            name=op.f("fk_settled_day_community_id_community"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_settled_day")),
        sa.UniqueConstraint("community_id", "start_at", name=op.f("uq_settled_day_community_id_start_at")),
    )
    op.create_index(op.f("ix_settled_day_community_id"), "settled_day", ["community_id"])


def downgrade() -> None:
    op.drop_index(op.f("ix_settled_day_community_id"), table_name="settled_day")
    op.drop_table("settled_day")
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("settle_after")
