"""An index for the fair claim: (community_id, started_at) on job


Revision ID: 0011
Revises: 0010
Create Date: 2026-12-15 13:00:00

Workers claim from the community served least recently (issue 14, finding 3): for each
community with a queued job the claim reads max(started_at) over that community's jobs. With
only ``community_id`` indexed that read visits every job the community ever had — ~35 000 a
year of rolling PT15M operation, at every claim. With (community_id, started_at) it is one
index entry.
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_job_community_started", "job", ["community_id", "started_at"])


def downgrade() -> None:
    op.drop_index("ix_job_community_started", table_name="job")
