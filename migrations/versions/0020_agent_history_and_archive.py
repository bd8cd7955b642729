"""agent_change and community.archived_at: a building's physical parameters change with a history;
a community can be archived

Revision ID: 0020
Revises: 0019
Create Date: 2026-12-24 06:00:00

A building's physical description may be changed (``PATCH …/agents/{aid}`` with ``building``); each
changed field is kept in ``agent_change``.  An archived community keeps its data; its tokens are
revoked, its schedules paused, and it is cleared no more.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0020"
down_revision: str | None = "0019"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "agent_change",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("agent_id", sa.Integer(), nullable=False),
        sa.Column("field", sa.String(length=50), nullable=False),
        sa.Column("old_value", sa.JSON(), nullable=True),
        sa.Column("new_value", sa.JSON(), nullable=True),
        sa.Column("changed_by", sa.String(length=50), nullable=False),
        sa.Column("changed_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["agent_id"], ["agent.id"], name=op.f("fk_agent_change_agent_id_agent"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_agent_change")),
    )
    op.create_index(op.f("ix_agent_change_agent_id"), "agent_change", ["agent_id"])
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("archived_at", sa.DateTime(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("archived_at")
    op.drop_index(op.f("ix_agent_change_agent_id"), table_name="agent_change")
    op.drop_table("agent_change")
