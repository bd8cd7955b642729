"""ven_subscription, notification_delivery: OpenADR 3 subscriptions and their callbacks

Revision ID: 0027
Revises: 0026
Create Date: 2026-12-25 02:00:00

A VEN (or the admin) subscribes to a program's events with callback URLs
(``POST /openadr3/3.0.1/subscriptions``). Each new or changed PRICE event of the program is one
``notification_delivery`` per matching callback, written with the run that changed it and sent
by the worker at least once, with the alerts' retries (docs/openadr.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0027"
down_revision: str | None = "0026"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "ven_subscription",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("community_id", sa.Integer(), sa.ForeignKey("community.id", ondelete="CASCADE"), nullable=False),
        sa.Column("agent_id", sa.Integer(), sa.ForeignKey("agent.id", ondelete="CASCADE"), nullable=True),
        sa.Column("client_name", sa.String(128), nullable=False),
        sa.Column("object_operations", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("modified_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_ven_subscription_community_id", "ven_subscription", ["community_id"])
    op.create_table(
        "notification_delivery",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column(
            "subscription_id",
            sa.Integer(),
            sa.ForeignKey("ven_subscription.id", ondelete="CASCADE"),
            nullable=False,
        ),
        sa.Column("url", sa.String(2000), nullable=False),
        sa.Column("bearer_token", sa.String(1000), nullable=True),
        sa.Column("object_type", sa.String(16), nullable=False),
        sa.Column("operation", sa.String(8), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("next_attempt_at", sa.DateTime(), nullable=False),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.Column("delivered_at", sa.DateTime(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_notification_delivery_due", "notification_delivery", ["status", "next_attempt_at"])
    op.create_index("ix_notification_delivery_subscription_id", "notification_delivery", ["subscription_id"])


def downgrade() -> None:
    op.drop_index("ix_notification_delivery_subscription_id", table_name="notification_delivery")
    op.drop_index("ix_notification_delivery_due", table_name="notification_delivery")
    op.drop_table("notification_delivery")
    op.drop_index("ix_ven_subscription_community_id", table_name="ven_subscription")
    op.drop_table("ven_subscription")
