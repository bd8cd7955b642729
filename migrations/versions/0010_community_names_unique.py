"""Community names are unique


Revision ID: 0010
Revises: 0009
Create Date: 2026-12-15 12:00:00

The demo, ``microclear import`` and people find a community by its name, so two of the same
name made the answer depend on which was older (issue 16).  The API refuses a taken name with
409 ``conflict`` (``field: name``); this adds the unique constraint ``uq_community_name`` behind it.

Existing duplicates are kept, renamed: every community but the oldest of a name becomes
``<name> (id <id>)``, and the rename is written to ``community_change`` like an admin's
(``by`` = ``migration 0010``).  The downgrade drops the constraint and leaves the names as they
are (a rename cannot be told from an admin's).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


#: the history table as this revision knows it
CHANGE = sa.table(
    "community_change",
    sa.column("community_id", sa.Integer()),
    sa.column("field", sa.String()),
    sa.column("old_value", sa.JSON()),
    sa.column("new_value", sa.JSON()),
    sa.column("changed_by", sa.String()),
    sa.column("changed_at", sa.DateTime()),
)


def _rename_duplicates() -> None:
    bind = op.get_bind()
    rows = bind.execute(sa.text("SELECT id, name FROM community ORDER BY id")).all()
    seen: set[str] = {name for _id, name in rows}
    first: set[str] = set()
    now = datetime.now(UTC).replace(tzinfo=None)
    for cid, name in rows:
        if name not in first:
            first.add(name)
            continue
        new = f"{name} (id {cid})"
        while new in seen:
            new += "'"
        seen.add(new)
        bind.execute(sa.text("UPDATE community SET name = :new WHERE id = :id"), {"new": new, "id": cid})
        bind.execute(
            sa.insert(CHANGE).values(
                community_id=cid,
                field="name",
                old_value=name,
                new_value=new,
                changed_by="migration 0010",
                changed_at=now,
            )
        )


def upgrade() -> None:
    _rename_duplicates()
    with op.batch_alter_table("community", schema=None, table_kwargs={"sqlite_autoincrement": True}) as batch_op:
        batch_op.create_unique_constraint(batch_op.f("uq_community_name"), ["name"])


def downgrade() -> None:
    with op.batch_alter_table("community", schema=None, table_kwargs={"sqlite_autoincrement": True}) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_community_name"), type_="unique")
