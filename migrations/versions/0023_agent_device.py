"""agent.device: a device agent's physical description (a home battery)

Revision ID: 0023
Revises: 0022
Create Date: 2026-12-24 13:40:00

A community's agents were the paper's buildings (matrices, or a building's description in
``agent.building``). A device agent (docs/devices.md) keeps its description here, e.g.
``{"battery": {"capacity_kwh": 10, ...}}``; its matrices are derived from it at registration
and its bounds for every window it is cleared in.  Existing agents have none.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0023"
down_revision: str | None = "0022"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("agent", schema=None) as batch_op:
        batch_op.add_column(sa.Column("device", sa.JSON(none_as_null=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("agent", schema=None) as batch_op:
        batch_op.drop_column("device")
