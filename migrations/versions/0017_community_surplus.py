"""community.surplus: what the community does with what its members' payments leave it

Revision ID: 0017
Revises: 0016
Create Date: 2026-12-24 03:00:00

``keep`` (as before: the merchandising surplus of a binding feeder, and the imbalance, stay with
the community), ``return_by_consumption`` or ``return_equally``: statements then return each
interval's balance to its members as lines of their own, so the community keeps 0 exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0017"
down_revision: str | None = "0016"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("surplus", sa.String(length=24), nullable=False, server_default="keep"))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("surplus")
