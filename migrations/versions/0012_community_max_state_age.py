"""community.max_state_age: how old a measured state may be used as x(0) on its own

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-24 00:30:00

A window's x(0) is the newest information carried to its start: a measurement is predicted
forward along the firm schedule (issue 30). A measurement older than ``max_state_age`` (an ISO
8601 duration, hours and minutes) that no firm schedule carries is still used, but the run marks
it stale. Existing communities get the default, ``PT6H``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("max_state_age", sa.String(length=16), nullable=False, server_default="PT6H"))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("max_state_age")
