"""ven_report: OpenADR 3 reports of a building's usage

Revision ID: 0028
Revises: 0027
Create Date: 2026-12-25 02:30:00

A VEN reports its building's usage as an OpenADR 3 ``report`` (``POST /openadr3/3.0.1/reports``);
its USAGE per interval is stored as the building's metered energy (a ``forecast`` row of quantity
``metered_kwh``, as ``PUT …/metered`` stores it) and the report itself here, as sent.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0028"
down_revision: str | None = "0027"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "ven_report",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("community_id", sa.Integer(), sa.ForeignKey("community.id", ondelete="CASCADE"), nullable=False),
        sa.Column("agent_id", sa.Integer(), sa.ForeignKey("agent.id", ondelete="CASCADE"), nullable=False),
        sa.Column("event_id", sa.String(128), nullable=False),
        sa.Column("client_name", sa.String(128), nullable=False),
        sa.Column("report_name", sa.String(128), nullable=True),
        sa.Column("payload_descriptors", sa.JSON(), nullable=True),
        sa.Column("resources", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("modified_at", sa.DateTime(), nullable=False),
    )
    op.create_index("ix_ven_report_agent_id", "ven_report", ["agent_id"])


def downgrade() -> None:
    op.drop_index("ix_ven_report_agent_id", table_name="ven_report")
    op.drop_table("ven_report")
