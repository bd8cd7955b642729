"""agent.household: the member an agent settles as

Revision ID: 0029
Revises: 0028
Create Date: 2026-12-25 04:30:00

A household registers its building, battery and EV as agents of their own (each is solved as its
own agent); ``household`` is the label they share, and statements sum each household's agents into
one member total beside the agents' own lines. Null: the agent is a member by itself.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0029"
down_revision: str | None = "0028"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("agent") as batch:
        batch.add_column(sa.Column("household", sa.String(200), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("agent") as batch:
        batch.drop_column("household")
