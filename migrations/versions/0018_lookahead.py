"""community.lookahead and clearing_run.delivery_intervals: windows that look past their delivery

Revision ID: 0018
Revises: 0017
Create Date: 2026-12-24 04:00:00

A window is solved over its delivery plus the community's (or the request's) lookahead; only the
delivery's first ``delivery_intervals`` intervals are firm.  Existing communities get ``PT0S`` (no
lookahead) and existing runs NULL (the whole window was the delivery), so nothing they said changes.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0018"
down_revision: str | None = "0017"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("lookahead", sa.String(length=16), nullable=False, server_default="PT0S"))
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("delivery_intervals", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.drop_column("delivery_intervals")
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("lookahead")
