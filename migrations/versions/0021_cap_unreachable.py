"""community.cap_unreachable: a cap computed with unreachable intervals exempt is recomputed alike

Revision ID: 0021
Revises: 0020
Create Date: 2026-12-24 07:00:00

``POST …/delta-max`` with ``"unreachable": "exempt"`` caps the intervals where λ† can be met and lists
the others (above λ† even as q → 0) with their causes; the worker recomputes a stale cap the same
way.  Existing caps were computed with ``refuse``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0021"
down_revision: str | None = "0020"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("cap_unreachable", sa.String(length=8), nullable=False, server_default="refuse"))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("cap_unreachable")
