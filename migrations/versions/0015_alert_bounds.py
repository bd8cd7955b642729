"""community.feeder_alert_share and community.max_state_deviation: when a run is worth an alert

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-24 02:00:00

A run whose feeder (the grid import) is at its limit in more than ``feeder_alert_share`` of its
intervals raises a ``feeder_binding`` alert (default 0.5; existing communities get it). A
measurement more than ``max_state_deviation`` away from the state the firm schedule predicted
for it raises a ``state_contradiction`` alert (in the state's units; null, the default: never).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0015"
down_revision: str | None = "0014"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("feeder_alert_share", sa.Double(), nullable=False, server_default="0.5"))
        batch_op.add_column(sa.Column("max_state_deviation", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("max_state_deviation")
        batch_op.drop_column("feeder_alert_share")
