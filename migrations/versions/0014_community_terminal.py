"""community.terminal: a window's terminal cost, the stage weight or the cost-to-go at λ̄

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24 01:30:00

``stage`` (φ_i = Q_i, the paper's finite horizon: every existing community keeps it) or
``cost_to_go`` (each agent's infinite-horizon cost-to-go at the price λ̄ expected beyond the
window, recorded in each run; docs/terminal-cost.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("terminal", sa.String(length=16), nullable=False, server_default="stage"))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("terminal")
