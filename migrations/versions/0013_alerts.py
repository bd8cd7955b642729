"""alert: what the coordinator should know about a community, acknowledged by the admin

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24 01:00:00

The service says when a promise is not kept (issue 30): a run priced above λ† (with the cause:
the tariff, the feeder's limit, the references, the supply), a state used stale, a run that
failed, a schedule slot fired late, skipped or failed. Each is a row here, listed and
acknowledged through ``/communities/{cid}/alerts``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "alert",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("community_id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("acknowledged_at", sa.DateTime(), nullable=True),
        sa.Column("acknowledged_by", sa.String(length=50), nullable=True),
        sa.ForeignKeyConstraint(
            ["community_id"], ["community.id"], name=op.f("fk_alert_community_id_community"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["run_id"], ["clearing_run.id"], name=op.f("fk_alert_run_id_clearing_run"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_alert")),
    )
    op.create_index("ix_alert_community_created", "alert", ["community_id", "created_at"])


def downgrade() -> None:
    op.drop_index("ix_alert_community_created", table_name="alert")
    op.drop_table("alert")
