"""Money: imbalance prices, metered energy

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 08:00:00

* ``community.imbalance_price``: how statements price a member's metered deviation from its trade
  (``{"shortfall": …, "surplus": …}``; null: the default).
* Metered net energy is a series in ``forecast`` (``quantity = 'metered_kwh'``): no new column.
  Version 0007 knows PV and ambient uploads only, so the downgrade deletes metered ones.

This file does not import the service: later changes of the models cannot change what it does.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("imbalance_price", sa.JSON(), nullable=True))


def downgrade() -> None:
    op.execute("DELETE FROM forecast WHERE quantity = 'metered_kwh'")  # 0007 knows PV and ambient only
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("imbalance_price")
