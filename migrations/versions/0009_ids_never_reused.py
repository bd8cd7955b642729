"""Ids are never reused: AUTOINCREMENT on SQLite for community, agent, job and clearing_run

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

The downgrade rebuilds the tables without ``AUTOINCREMENT`` (ids may be reused again).
"""

from __future__ import annotations

from collections.abc import Sequence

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
    _rebuild(True)


def downgrade() -> None:
    _rebuild(False)
