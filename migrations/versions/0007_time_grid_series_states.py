"""Operating over time: time-stamped series, measured states, community history, run windows, schedules

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15 08:00:00

* ``community.currency`` (ISO 4217, existing communities: EUR), ``community.missing_data`` (what a
  clearing does with an interval without data: ``refuse``, or ``hold_last``) and ``community_change``
  (every change of a community: field, old and new value, who, when).
* ``forecast`` becomes a time-stamped series: ``quantity`` (``pv_excess_kwh`` or
  ``ambient_c``), ``start_at`` / ``end_at`` (UTC), ``resolution_minutes``, ``unit`` as uploaded;
  ``created_at`` is renamed ``recorded_at`` (the belief time: when the service received it).
  Existing forecasts were positional from the community's start at its resolution: that is
  what they get.
* ``agent_state``: measured states x_i at a time, with the time they were recorded.
* ``clearing_run.window_start`` / ``window_end`` / ``window_intervals``: the window a run
  clears (existing runs: the community's start and horizon, as they cleared).
* ``schedule`` (a community's day-ahead or rolling schedule) and ``schedule_slot`` (one
  decision per schedule and window, unique, so any number of workers fire a slot once).
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_community = sa.table("community", *(sa.column(c) for c in ("id", "start_at", "interval_minutes", "horizon")))
_agent = sa.table("agent", sa.column("id"), sa.column("community_id"))
_forecast = sa.table(
    "forecast",
    *(sa.column(c) for c in ("id", "agent_id", "start_at", "end_at", "resolution_minutes")),
    sa.column("supply_kwh", sa.JSON()),
)
_run = sa.table(
    "clearing_run", *(sa.column(c) for c in ("id", "community_id", "window_start", "window_end", "window_intervals"))
)

#: new columns of existing tables: (table, column, type, server default); added nullable, then filled
_ADDED: list[tuple[str, str, Any, str | None]] = [
    ("forecast", "quantity", sa.String(length=20), "pv_excess_kwh"),
    ("forecast", "start_at", sa.DateTime(), None),
    ("forecast", "end_at", sa.DateTime(), None),
    ("forecast", "resolution_minutes", sa.Integer(), None),
    ("forecast", "unit", sa.String(length=10), "kWh"),
    ("clearing_run", "window_start", sa.DateTime(), None),
    ("clearing_run", "window_end", sa.DateTime(), None),
    ("clearing_run", "window_intervals", sa.Integer(), None),
]
#: the index each of those tables gains: (name, columns)
_INDEXES: dict[str, tuple[str, list[str]]] = {
    "forecast": ("ix_forecast_agent_quantity_end", ["agent_id", "quantity", "end_at"]),
    "clearing_run": ("ix_clearing_run_community_window", ["community_id", "window_start"]),
}


def _naive(value: datetime | str) -> datetime:
    if isinstance(value, str):
        value = datetime.fromisoformat(value)
    return value.astimezone(UTC).replace(tzinfo=None) if value.tzinfo else value


def _table(name: str, columns: dict[str, tuple[Any, bool]], parents: dict[str, tuple[str, str]], *extra: Any) -> None:
    """``name`` with an integer ``id`` key, ``columns`` (type, nullable) and a foreign key per
    ``parents`` entry (column → referred table, on delete), named by the metadata's convention."""
    keys = [
        sa.ForeignKeyConstraint([c], [f"{p}.id"], name=op.f(f"fk_{name}_{c}_{p}"), ondelete=rule)
        for c, (p, rule) in parents.items()
    ]
    op.create_table(
        name,
        sa.Column("id", sa.Integer(), nullable=False),
        *(sa.Column(c, t, nullable=n) for c, (t, n) in columns.items()),
        *keys,
        sa.PrimaryKeyConstraint("id", name=op.f(f"pk_{name}")),
        *extra,
    )


def _new_tables() -> None:
    text, when, js, num = sa.String, sa.DateTime(), sa.JSON(), sa.Integer()
    _table(
        "community_change",
        {
            "community_id": (num, False),
            "field": (text(length=50), False),
            "old_value": (js, True),
            "new_value": (js, True),
            "changed_by": (text(length=50), False),
            "changed_at": (when, False),
        },
        {"community_id": ("community", "CASCADE")},
    )
    op.create_index(op.f("ix_community_change_community_id"), "community_change", ["community_id"], unique=False)
    _table(
        "agent_state",
        {"agent_id": (num, False), "at": (when, False), "x": (js, False), "recorded_at": (when, False)},
        {"agent_id": ("agent", "CASCADE")},
    )
    op.create_index("ix_agent_state_agent_at", "agent_state", ["agent_id", "at"], unique=False)
    _table(
        "schedule",
        {
            "community_id": (num, False),
            "kind": (text(length=20), False),
            "spec": (js, False),
            "created_by": (text(length=50), False),
            "created_at": (when, False),
            "last_window_start": (when, True),
        },
        {"community_id": ("community", "CASCADE")},
        sa.Column("paused", sa.Boolean(), nullable=False, server_default=sa.false()),
    )
    op.create_index(op.f("ix_schedule_community_id"), "schedule", ["community_id"], unique=False)
    _table(
        "schedule_slot",
        {
            "schedule_id": (num, False),
            "window_start": (when, False),
            "window_end": (when, False),
            "fire_at": (when, False),
            "action": (text(length=10), False),
            "run_id": (num, True),
            "problem": (js, True),
            "decided_at": (when, False),
        },
        {"schedule_id": ("schedule", "CASCADE"), "run_id": ("clearing_run", "SET NULL")},
        sa.UniqueConstraint("schedule_id", "window_start", name=op.f("uq_schedule_slot_schedule_id_window_start")),
    )


def _fill(bind: sa.Connection) -> None:
    """Existing forecasts and runs on the grid of their community (its start, resolution, horizon)."""
    c = _community.c
    grid = {
        cid: (_naive(start), timedelta(minutes=int(minutes)), int(horizon))
        for cid, start, minutes, horizon in bind.execute(sa.select(c.id, c.start_at, c.interval_minutes, c.horizon))
    }
    owner = dict(bind.execute(sa.select(_agent.c.id, _agent.c.community_id)).all())
    f = _forecast.c
    for fid, agent_id, values in bind.execute(sa.select(f.id, f.agent_id, f.supply_kwh)).all():
        start, step, _ = grid[owner[agent_id]]
        minutes = int(step.total_seconds() // 60)
        end = start + step * len(values)
        bind.execute(
            _forecast.update().where(f.id == fid).values(start_at=start, end_at=end, resolution_minutes=minutes)
        )
    r = _run.c
    for run_id, cid in bind.execute(sa.select(r.id, r.community_id)).all():
        start, step, n = grid[cid]
        bind.execute(
            _run.update()
            .where(r.id == run_id)
            .values(window_start=start, window_end=start + step * n, window_intervals=n)
        )


def _each_table(columns: list[tuple[str, str, Any, str | None]]) -> dict[str, list[tuple[str, Any, str | None]]]:
    out: dict[str, list[tuple[str, Any, str | None]]] = {}
    for table, column, type_, default in columns:
        out.setdefault(table, []).append((column, type_, default))
    return out


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("currency", sa.String(length=3), nullable=False, server_default="EUR"))
        batch_op.add_column(sa.Column("missing_data", sa.String(length=20), nullable=False, server_default="refuse"))
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.alter_column("created_at", new_column_name="recorded_at")
    for table, added in _each_table(_ADDED).items():
        with op.batch_alter_table(table, schema=None) as batch_op:
            for column, type_, default in added:
                batch_op.add_column(sa.Column(column, type_, nullable=default is None, server_default=default))
    _fill(op.get_bind())
    for table, added in _each_table(_ADDED).items():
        with op.batch_alter_table(table, schema=None) as batch_op:
            for column, _, _ in added:
                batch_op.alter_column(column, nullable=False)
            batch_op.create_index(*_INDEXES[table], unique=False)
    _new_tables()


def downgrade() -> None:
    op.drop_table("schedule_slot")
    op.drop_index(op.f("ix_schedule_community_id"), table_name="schedule")
    op.drop_table("schedule")
    op.drop_index("ix_agent_state_agent_at", table_name="agent_state")
    op.drop_table("agent_state")
    op.drop_index(op.f("ix_community_change_community_id"), table_name="community_change")
    op.drop_table("community_change")
    op.execute("DELETE FROM forecast WHERE quantity <> 'pv_excess_kwh'")  # version 0006 knows PV only
    for table, added in _each_table(_ADDED).items():
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_index(_INDEXES[table][0])
            for column, _, _ in reversed(added):
                batch_op.drop_column(column)
    with op.batch_alter_table("forecast", schema=None) as batch_op:
        batch_op.alter_column("recorded_at", new_column_name="created_at")
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("missing_data")
        batch_op.drop_column("currency")
