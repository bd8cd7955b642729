"""Ids are never reused (AUTOINCREMENT on SQLite); the cap's staleness without re-freezing


Revision ID: 0009
Revises: 0008
Create Date: 2026-12-15 10:15:00

SQLite's plain ``INTEGER PRIMARY KEY`` hands out max(id) + 1, so after the newest agent was
deleted the next registration got its id, and with it the deleted agent's private schedules in
old runs (issue 14, finding 11).  ``AUTOINCREMENT`` keeps the largest id ever used in
``sqlite_sequence`` and never goes below it.  SQLite cannot alter a table's primary key, so each
table is rebuilt (copy, drop, rename; foreign keys are off while migrating, see ``env.py``); the
rebuild keeps every row and id, and seeds ``sqlite_sequence`` with the current largest id.

PostgreSQL needs nothing: a ``SERIAL`` / identity column draws from a sequence, which never
hands out a number twice (deleting rows does not rewind it).  On PostgreSQL this revision does
nothing, either way.

``community.inputs_version`` counts the writes that can change what δ_max depends on;
``cap_inputs_version``, ``cap_window_start`` and ``cap_window_intervals`` say which inputs the cap
was computed from, so ``GET /communities/{cid}`` answers ``stale`` without freezing the community
(issue 14, finding 6); ``job.inputs_version`` is the count a job's inputs were frozen at.  Caps from
before this revision have them null and are checked the old way until recomputed.

The downgrade drops those columns and rebuilds the tables without ``AUTOINCREMENT`` (ids may be
reused again).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

#: parents first (a rebuild of ``community`` must not meet a rebuilt child's foreign key half-way)
TABLES = ("community", "agent", "job", "clearing_run")


def _rebuild(autoincrement: bool) -> None:
    if op.get_bind().dialect.name != "sqlite":
        return  # PostgreSQL: sequences never reuse ids
    for table in TABLES:
        with op.batch_alter_table(table, recreate="always", table_kwargs={"sqlite_autoincrement": autoincrement}):
            pass


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("inputs_version", sa.Integer(), nullable=False, server_default="0"))
        batch_op.add_column(sa.Column("cap_inputs_version", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("cap_window_start", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("cap_window_intervals", sa.Integer(), nullable=True))
    with op.batch_alter_table("job", schema=None) as batch_op:
        batch_op.add_column(sa.Column("inputs_version", sa.Integer(), nullable=True))
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
    with op.batch_alter_table("job", schema=None) as batch_op:
        batch_op.drop_column("inputs_version")
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("cap_window_intervals")
        batch_op.drop_column("cap_window_start")
        batch_op.drop_column("cap_inputs_version")
        batch_op.drop_column("inputs_version")
