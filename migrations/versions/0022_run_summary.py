"""clearing_run.summary: a succeeded run's summary, stored when it finishes

Revision ID: 0022
Revises: 0021
Create Date: 2026-12-24 08:00:00

``POST /clear`` and ``GET /clearings/{id}`` answer a run's summary by default (prices,
intervals, verdicts, money, the cap).  Built from the snapshot and the results document, it
read megabytes for a large community; stored once as the worker finishes the run, a summary is
a row read.  Runs finished before this revision have none: they are summarised as before until
the worker's tick stores theirs (``service.domain.runs.backfill_summaries``).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0022"
down_revision: str | None = "0021"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


#: the succeeded runs the worker's tick still has to summarise (service.store.models.UNSUMMARISED)
UNSUMMARISED = "summary IS NULL AND status = 'succeeded'"


def upgrade() -> None:
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("summary", sa.JSON(none_as_null=True), nullable=True))
    op.create_index(
        "ix_clearing_run_unsummarised",
        "clearing_run",
        ["id"],
        sqlite_where=sa.text(UNSUMMARISED),
        postgresql_where=sa.text(UNSUMMARISED),
    )


def downgrade() -> None:
    op.drop_index("ix_clearing_run_unsummarised", table_name="clearing_run")
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.drop_column("summary")
