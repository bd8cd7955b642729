"""Time grid, time-stamped series and measured states; community history; run windows

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15 08:00:00

* ``community.currency`` (ISO 4217, existing communities: EUR) and ``community_change``
  (every change of a community: field, old and new value, who, when).
* ``forecast`` becomes a time-stamped series: ``quantity`` (``pv_excess_kwh`` or
  ``ambient_c``), ``start_at`` / ``end_at`` (UTC), ``resolution_minutes``, ``unit`` as uploaded;
  ``created_at`` is renamed ``recorded_at`` (the belief time: when the service received it).
  Existing forecasts were positional from the community's start at its resolution: that is
  what they get.
* ``agent_state``: measured states x_i at a time, with the time they were recorded.
* ``clearing_run.window_start`` / ``window_end`` / ``window_intervals``: the window a run clears (existing runs: the
  community's start and horizon, as they cleared).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime, timedelta

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_community = sa.table(
    "community",
    sa.column("id", sa.Integer()),
    sa.column("start_at", sa.DateTime()),
    sa.column("interval_minutes", sa.Integer()),
    sa.column("horizon", sa.Integer()),
)
_agent = sa.table("agent", sa.column("id", sa.Integer()), sa.column("community_id", sa.Integer()))
_forecast = sa.table(
    "forecast",
    sa.column("id", sa.Integer()),
    sa.column("agent_id", sa.Integer()),
    sa.column("supply_kwh", sa.JSON()),
    sa.column("start_at", sa.DateTime()),
    sa.column("end_at", sa.DateTime()),
    sa.column("resolution_minutes", sa.Integer()),
)
_run = sa.table(
    "clearing_run",
    sa.column("id", sa.Integer()),
    sa.column("community_id", sa.Integer()),
    sa.column("window_start", sa.DateTime()),
    sa.column("window_end", sa.DateTime()),
    sa.column("window_intervals", sa.Integer()),
)


def _naive(value: datetime | str) -> datetime:
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    return value.astimezone(UTC).replace(tzinfo=None) if value.tzinfo else value


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("currency", sa.String(length=3), nullable=False, server_default="EUR"))
    op.create_table(
        "community_change",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("community_id", sa.Integer(), nullable=False),
        sa.Column("field", sa.String(length=50), nullable=False),
        sa.Column("old_value", sa.JSON(), nullable=True),
        sa.Column("new_value", sa.JSON(), nullable=True),
        sa.Column("changed_by", sa.String(length=50), nullable=False),
        sa.Column("changed_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["community_id"],
            ["community.id"],
            name=op.f("fk_community_change_community_id_community"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_community_change")),
    )
    op.create_index(op.f("ix_community_change_community_id"), "community_change", ["community_id"], unique=False)

    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.alter_column("created_at", new_column_name="recorded_at")
        batch_op.add_column(sa.Column("quantity", sa.String(length=20), nullable=False, server_default="pv_excess_kwh"))
        batch_op.add_column(sa.Column("start_at", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("end_at", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("resolution_minutes", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("unit", sa.String(length=10), nullable=False, server_default="kWh"))
    bind = op.get_bind()
    grid = {
        cid: (_naive(start), int(minutes), int(horizon))
        for cid, start, minutes, horizon in bind.execute(
            sa.select(_community.c.id, _community.c.start_at, _community.c.interval_minutes, _community.c.horizon)
        )
    }
    owner = dict(bind.execute(sa.select(_agent.c.id, _agent.c.community_id)).all())
    for fid, agent_id, values in bind.execute(sa.select(_forecast.c.id, _forecast.c.agent_id, _forecast.c.supply_kwh)):
        start, minutes, _ = grid[owner[agent_id]]
        n = len(values)
        bind.execute(
            _forecast.update()
            .where(_forecast.c.id == fid)
            .values(start_at=start, end_at=start + timedelta(minutes=minutes * n), resolution_minutes=minutes)
        )
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.alter_column("start_at", nullable=False)
        batch_op.alter_column("end_at", nullable=False)
        batch_op.alter_column("resolution_minutes", nullable=False)
        batch_op.create_index("ix_forecast_agent_quantity_end", ["agent_id", "quantity", "end_at"], unique=False)

    op.create_table(
        "agent_state",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("agent_id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(), nullable=False),
        sa.Column("x", sa.JSON(), nullable=False),
        sa.Column("recorded_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["agent_id"], ["agent.id"], name=op.f("fk_agent_state_agent_id_agent"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_agent_state")),
    )
    op.create_index("ix_agent_state_agent_at", "agent_state", ["agent_id", "at"], unique=False)

    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("window_start", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("window_end", sa.DateTime(), nullable=True))
        batch_op.add_column(sa.Column("window_intervals", sa.Integer(), nullable=True))
    for run_id, cid in bind.execute(sa.select(_run.c.id, _run.c.community_id)).all():
        start, minutes, horizon = grid[cid]
        end = start + timedelta(minutes=minutes * horizon)
        bind.execute(
            _run.update()
            .where(_run.c.id == run_id)
            .values(window_start=start, window_end=end, window_intervals=horizon)
            .where(_run.c.id == run_id)
            .values(window_start=start, window_end=end, window_intervals=horizon)
        )
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.alter_column("window_start", nullable=False)
        batch_op.alter_column("window_end", nullable=False)
        batch_op.alter_column("window_intervals", nullable=False)
        batch_op.create_index("ix_clearing_run_community_window", ["community_id", "window_start"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.drop_index("ix_clearing_run_community_window")
        batch_op.drop_column("window_intervals")
        batch_op.drop_column("window_end")
        batch_op.drop_column("window_start")
    op.execute("DELETE FROM forecast WHERE quantity <> 'pv_excess_kwh'")  # version 0006 knows PV only
    op.drop_index("ix_agent_state_agent_at", table_name="agent_state")
    op.drop_table("agent_state")
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.drop_index("ix_forecast_agent_quantity_end")
        batch_op.drop_column("unit")
        batch_op.drop_column("resolution_minutes")
        batch_op.drop_column("end_at")
        batch_op.drop_column("start_at")
        batch_op.drop_column("quantity")
        batch_op.alter_column("recorded_at", new_column_name="created_at")
    op.drop_index(op.f("ix_community_change_community_id"), table_name="community_change")
    op.drop_table("community_change")
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("currency")
