"""agent.building: a building agent's physical description in its own column

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-13 05:00:00

Building agents kept their description and tracking terms as a JSON object in
``agent.q_matrix``; they move to ``agent.building`` and ``q_matrix`` holds only real Q
matrices (lists of rows).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_agent = sa.table(
    "agent", sa.column("id", sa.Integer()), sa.column("q_matrix", sa.JSON()), sa.column("building", sa.JSON())
)


def _move(src: str, dst: str) -> None:
    """Move JSON objects (building records) from column ``src`` to ``dst``."""
    bind = op.get_bind()
    rows = bind.execute(sa.select(_agent.c.id, _agent.c[src]).where(_agent.c[src].is_not(None))).all()
    for agent_id, value in rows:
        record = json.loads(value) if isinstance(value, str) else value
        if isinstance(record, dict):
            bind.execute(_agent.update().where(_agent.c.id == agent_id).values({dst: record, src: sa.null()}))


def upgrade() -> None:
    with op.batch_alter_table("agent", schema=None) as batch_op:
        batch_op.add_column(sa.Column("building", sa.JSON(), nullable=True))
    _move("q_matrix", "building")


def downgrade() -> None:
    _move("building", "q_matrix")
    with op.batch_alter_table("agent", schema=None) as batch_op:
        batch_op.drop_column("building")
