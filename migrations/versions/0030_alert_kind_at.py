"""alert (community_id, kind, at): finding what earlier alerts said about a window

Revision ID: 0030
Revises: 0029
Create Date: 2026-12-25 12:00:00

A run's price alert leaves out the intervals an earlier alert already reported for the same
cause; it reads the community's alerts of that kind whose first interval lies near its window.
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0030"
down_revision: str | None = "0029"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_alert_community_kind_at", "alert", ["community_id", "kind", "at"])


def downgrade() -> None:
    op.drop_index("ix_alert_community_kind_at", table_name="alert")
