"""forecast.conversion: how an upload at another resolution was put on the community's grid

Revision ID: 0024
Revises: 0023
Create Date: 2026-12-24 17:05:00

An upload (PV, ambient, metered) at a resolution other than the community's is converted by a
declared rule: energy per interval split (coarser) or summed (finer), average power and
temperatures held (coarser) or averaged (finer).  The stored values are on the community's grid;
this column records the upload's own resolution, its number of values and the rule, e.g.
``{"resolution": "PT1H", "values": 24, "rule": "split"}``.  Existing uploads were at the
community's resolution and have none.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0024"
down_revision: str | None = "0023"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.add_column(sa.Column("conversion", sa.JSON(none_as_null=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.drop_column("conversion")
