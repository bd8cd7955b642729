"""ev_session: an EV's charging sessions (plugged in from arrival to departure, with a target)

Revision ID: 0025
Revises: 0024
Create Date: 2026-12-24 19:00:00

An EV agent (``agent.device = {"ev": {...}}``, docs/devices.md) charges only while plugged in.
Each row is one session as uploaded by ``PUT …/agents/{id}/sessions``; a later upload that
covers it sets ``replaced_at``, so that a window frozen as of an earlier time sees the sessions
known then.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0025"
down_revision: str | None = "0024"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "ev_session",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("agent_id", sa.Integer(), sa.ForeignKey("agent.id", ondelete="CASCADE"), nullable=False),
        sa.Column("arrival", sa.DateTime(), nullable=False),
        sa.Column("departure", sa.DateTime(), nullable=False),
        sa.Column("soc_at_arrival_kwh", sa.Double(), nullable=False),
        sa.Column("target_soc_kwh", sa.Double(), nullable=False),
        sa.Column("recorded_at", sa.DateTime(), nullable=False),
        sa.Column("replaced_at", sa.DateTime(), nullable=True),
    )
    op.create_index("ix_ev_session_agent_departure", "ev_session", ["agent_id", "departure"])


def downgrade() -> None:
    op.drop_index("ix_ev_session_agent_departure", table_name="ev_session")
    op.drop_table("ev_session")
