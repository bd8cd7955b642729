"""The ORM: SQLAlchemy 2 typed declarative models.

Tables are singular snake_case, timestamps end in ``_at`` and are stored as UTC.  Matrices,
forecasts, snapshots and results are JSON.  Secrets (agent tokens, enrollment keys) are
stored only as SHA-256 hex digests.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    ForeignKey,
    Index,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

import service.clock as clock
from microclear_client.enums import JobStatus

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """Now, UTC, by the process's clock (:mod:`service.clock`)."""
    return clock.now()


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored as naive UTC and read back as an aware UTC datetime."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("timestamps must be timezone-aware")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON(), list[Any]: JSON()}  # noqa: RUF012


class Community(Base):
    """One microgrid market: N intervals of ``interval_minutes`` from ``start_at``, threshold λ†,
    shown in local time ``timezone``.

    ``cap_*`` is the current shaping cap δ_max (none until the admin computes one);
    ``cap_fingerprint`` identifies the inputs it was computed from.
    """

    __tablename__ = "community"
    #: SQLite: AUTOINCREMENT, so a deleted community's id is never handed out again (PostgreSQL:
    #: a sequence never reuses one either); names are unique (migration 0010)
    __table_args__ = (UniqueConstraint("name"), {"sqlite_autoincrement": True})

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    horizon: Mapped[int]
    price_threshold: Mapped[float]
    interval_minutes: Mapped[int] = mapped_column(default=60)
    start_at: Mapped[datetime]
    #: IANA name; local days, plots and the dashboard use it (stored times are UTC)
    timezone: Mapped[str] = mapped_column(String(64), default="UTC", server_default="UTC")
    #: ISO 4217 code of the community's money
    currency: Mapped[str] = mapped_column(String(3), default="EUR", server_default="EUR")
    #: an interval without data: ``refuse`` the clearing (422), or ``hold_last`` value (recorded in the run)
    missing_data: Mapped[str] = mapped_column(String(20), default="refuse", server_default="refuse")
    #: ISO 8601 hours and minutes: a measured state older than this at a window's start, with no
    #: firm schedule to carry it forward, is used as x(0) but marked stale
    max_state_age: Mapped[str] = mapped_column(String(16), default="PT6H", server_default="PT6H")
    #: solved past each window's delivery (advisory prices): ISO 8601, "PT0S" none
    #: a local day's statement is final this long after the day ends (its meter window): ISO 8601
    settle_after: Mapped[str] = mapped_column(String(16), default="PT48H", server_default="PT48H")
    #: archived: its data kept, its tokens revoked, its schedules stopped, no more clearings
    archived_at: Mapped[datetime | None]
    lookahead: Mapped[str] = mapped_column(String(16), default="PT0S", server_default="PT0S")
    #: a window's terminal cost: "stage" (φ_i = Q_i) or "cost_to_go" (at the price λ̄ expected beyond it)
    terminal: Mapped[str] = mapped_column(String(16), default="stage", server_default="stage")
    #: a run whose import is at its limit in more than this share of its intervals is an alert
    feeder_alert_share: Mapped[float] = mapped_column(default=0.5, server_default="0.5")
    #: a measurement farther than this (state units, ∞-norm) from the firm schedule's state is an alert; None: never
    max_state_deviation: Mapped[float | None]
    #: statements: "keep" the community's balance, or return it to the members (by consumption, equally)
    surplus: Mapped[str] = mapped_column(String(24), default="keep", server_default="keep")
    #: how statements price a member's metered deviation: {"shortfall": …, "surplus": …}; None: the default
    imbalance_price: Mapped[dict[str, Any] | None]
    #: the grid connection's constants {"import_price", "export_price", "import_limit_kwh", "export_limit_kwh"}
    #: (currency/kWh, kWh per interval; null: a price from its series only, a limit unlimited); None: no connection
    grid: Mapped[dict[str, Any] | None]
    enrollment_key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    cap_delta_max: Mapped[float | None]
    cap_method: Mapped[str | None] = mapped_column(String(20))
    cap_fingerprint: Mapped[str | None] = mapped_column(String(64))
    cap_updated_at: Mapped[datetime | None]
    #: bumped in the same unit of work by every write that can change what δ_max depends on (agents,
    #: PV and ambient forecasts, measured states, tariffs, settings, a succeeded run's predicted states)
    inputs_version: Mapped[int] = mapped_column(default=0, server_default="0")
    #: ``inputs_version`` when the cap's inputs were frozen (None: frozen as of an earlier time, so
    #: stale) and the window they covered; both None: a cap from before 0009 (stale is computed)
    cap_inputs_version: Mapped[int | None]
    cap_window_start: Mapped[datetime | None]
    cap_window_intervals: Mapped[int | None]
    #: what the cap's δ_max did where λ† cannot be met as q → 0: "refuse" or "exempt" (recomputed alike)
    cap_unreachable: Mapped[str] = mapped_column(String(8), default="refuse", server_default="refuse")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    agents: Mapped[list[Agent]] = relationship(
        back_populates="community", cascade="all, delete-orphan", passive_deletes=True, order_by="Agent.id"
    )


class Agent(Base):
    """A building: dynamics (A, B), resource use H, input cost R, preference q or Q, x(0)."""

    __tablename__ = "agent"
    #: SQLite: AUTOINCREMENT (migration 0009), so a deleted agent's id is never handed out again and
    #: a new agent never inherits an old one's schedules (PostgreSQL: sequences never reuse ids)
    __table_args__ = (UniqueConstraint("community_id", "name"), {"sqlite_autoincrement": True})

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(200))
    a_matrix: Mapped[list[Any]]
    b_matrix: Mapped[list[Any]]
    h_matrix: Mapped[list[Any]]
    r_matrix: Mapped[list[Any]]
    x0: Mapped[list[Any]]
    q: Mapped[float | None]
    q_matrix: Mapped[list[Any] | None]
    #: a building agent's physical description and tracking terms {"building", "x_ref", "offset"}
    building: Mapped[dict[str, Any] | None]
    #: a device agent's physical description, e.g. {"battery": {...}} (migration 0023, docs/devices.md)
    device: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))
    #: the household it settles in: agents with one label are one member of a statement (migration 0029)
    household: Mapped[str | None] = mapped_column(String(200))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    community: Mapped[Community] = relationship(back_populates="agents")


class Forecast(Base):
    """One uploaded series of an agent: ``quantity`` per interval from ``start_at`` to ``end_at``
    at ``resolution_minutes``, recorded at ``recorded_at`` (its belief time).

    ``pv_excess_kwh``: a_i(t), kWh per interval (stored in kWh whatever ``unit`` it came in);
    ``ambient_c``: θ_amb(t) of a building, °C; ``metered_kwh``: the metered net energy, kWh per
    interval, > 0 exported (statements settle its deviation from the trade).  Uploads may overlap:
    for each interval the latest upload recorded before a clearing's ``as_of`` (or a statement) wins.
    ``supply_kwh`` holds the values.
    """

    __tablename__ = "forecast"
    __table_args__ = (
        UniqueConstraint("agent_id", "version"),
        Index("ix_forecast_agent_quantity_end", "agent_id", "quantity", "end_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"), index=True)
    version: Mapped[int]
    quantity: Mapped[str] = mapped_column(String(20), default="pv_excess_kwh", server_default="pv_excess_kwh")
    start_at: Mapped[datetime]
    end_at: Mapped[datetime]
    resolution_minutes: Mapped[int]
    #: the unit the values were uploaded in (kWh, Wh, kW, W; °C)
    unit: Mapped[str] = mapped_column(String(10), default="kWh", server_default="kWh")
    supply_kwh: Mapped[list[Any]]
    recorded_at: Mapped[datetime] = mapped_column(default=utcnow)
    #: an upload at another resolution: its own resolution, number of values and the rule that put
    #: it on the community's grid (migration 0024, :func:`service.domain.series.to_grid`); None: none
    conversion: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))

    @property
    def values(self) -> list[Any]:
        """The upload's values, one per interval (the name every series shares)."""
        return self.supply_kwh


class Tariff(Base):
    """One uploaded series of a community's grid connection: ``quantity`` (``import_price``,
    ``export_price`` in currency/kWh; ``import_limit_kwh``, ``export_limit_kwh`` in kWh per interval)
    per interval from ``start_at`` to ``end_at``, recorded at ``recorded_at`` (its belief time).
    For each interval of a window the latest upload recorded by the clearing's ``as_of`` wins, else
    the community's constant."""

    __tablename__ = "tariff"
    __table_args__ = (
        UniqueConstraint("community_id", "version"),
        Index("ix_tariff_community_quantity_end", "community_id", "quantity", "end_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"))
    version: Mapped[int]
    quantity: Mapped[str] = mapped_column(String(20))
    start_at: Mapped[datetime]
    end_at: Mapped[datetime]
    resolution_minutes: Mapped[int]
    #: the unit the values were uploaded in (EUR/kWh, EUR/MWh; kWh, Wh, kW, W)
    unit: Mapped[str] = mapped_column(String(10))
    #: in currency/kWh (prices) or kWh per interval (limits), whatever the unit uploaded
    values: Mapped[list[Any]]
    recorded_at: Mapped[datetime] = mapped_column(default=utcnow)


class AgentState(Base):
    """A measured state x_i at ``at`` (a building: its indoor temperature), recorded at ``recorded_at``."""

    __tablename__ = "agent_state"
    __table_args__ = (Index("ix_agent_state_agent_at", "agent_id", "at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"))
    at: Mapped[datetime]
    x: Mapped[list[Any]]
    recorded_at: Mapped[datetime] = mapped_column(default=utcnow)


class EvSession(Base):
    """One charging session of an EV agent: plugged in from ``arrival`` to ``departure`` with
    ``soc_at_arrival_kwh`` in its battery, to hold at least ``target_soc_kwh`` when it leaves;
    recorded at ``recorded_at`` and, when a later upload covered it, ``replaced_at`` (migration 0025)."""

    __tablename__ = "ev_session"
    __table_args__ = (Index("ix_ev_session_agent_departure", "agent_id", "departure"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"))
    arrival: Mapped[datetime]
    departure: Mapped[datetime]
    soc_at_arrival_kwh: Mapped[float]
    target_soc_kwh: Mapped[float]
    recorded_at: Mapped[datetime] = mapped_column(default=utcnow)
    replaced_at: Mapped[datetime | None]


class CommunityChange(Base):
    """One change of a community's settings (λ†, the default window, …): kept as its history."""

    __tablename__ = "community_change"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    field: Mapped[str] = mapped_column(String(50))
    old_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    new_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    changed_by: Mapped[str] = mapped_column(String(50))
    changed_at: Mapped[datetime] = mapped_column(default=utcnow)


class AgentChange(Base):
    """One change of an agent's description (a building's physical parameters, its q or name)."""

    __tablename__ = "agent_change"

    id: Mapped[int] = mapped_column(primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"), index=True)
    field: Mapped[str] = mapped_column(String(50))
    old_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    new_value: Mapped[Any] = mapped_column(JSON, nullable=True)
    changed_by: Mapped[str] = mapped_column(String(50))
    changed_at: Mapped[datetime] = mapped_column(default=utcnow)


class Job(Base):
    """A unit of solver work (``clear`` or ``delta_max``) claimed by a worker."""

    __tablename__ = "job"
    #: SQLite: AUTOINCREMENT (0009): an Idempotency-Key bound to a job never finds another job by its id
    #: (community_id, started_at) (0011): the fair claim's "when was this community last served",
    #: max(started_at) over a community's jobs, reads one index entry, not all of its jobs
    __table_args__ = (
        Index("ix_job_status_id", "status", "id"),
        Index("ix_job_community_started", "community_id", "started_at"),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(20))
    status: Mapped[str] = mapped_column(String(20), default=JobStatus.QUEUED)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    payload: Mapped[dict[str, Any]]
    result: Mapped[dict[str, Any] | None]
    error: Mapped[dict[str, Any] | None]
    worker: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    #: progress of a running job, e.g. bisection {"step": k, "steps": K, "bracket": [b, d], "lambda": λ_k}
    progress: Mapped[dict[str, Any] | None]
    #: lease of the worker that claimed the job: a fencing token and its expiry, renewed by heartbeats
    lease_token: Mapped[str | None] = mapped_column(String(64))
    lease_expires_at: Mapped[datetime | None]
    heartbeat_at: Mapped[datetime | None]
    attempts: Mapped[int] = mapped_column(default=0, server_default="0")
    #: the community's ``inputs_version`` when the job's inputs were frozen (None: as of an earlier time)
    inputs_version: Mapped[int | None]


#: a succeeded run without a stored summary, as SQL (the partial index's and its query's predicate)
UNSUMMARISED = "summary IS NULL AND status = 'succeeded'"


class ClearingRun(Base):
    """One clearing: the exact input it solves (``service.bridge.Snapshot``, from submission on),
    its results (``service.bridge.ClearingOutcome``) or its failure (a problem document)."""

    __tablename__ = "clearing_run"
    #: SQLite: AUTOINCREMENT (0009): a run's id is never handed out again
    __table_args__ = (
        Index("ix_clearing_run_community_window", "community_id", "window_start"),
        # the succeeded runs still without a summary (from before 0022): the worker's tick finds them
        # without reading every run's row (``repository.runs_without_summary``)
        Index(
            "ix_clearing_run_unsummarised",
            "id",
            sqlite_where=text(UNSUMMARISED),
            postgresql_where=text(UNSUMMARISED),
        ),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    #: unique: a job yields at most one run
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id", ondelete="SET NULL"), unique=True)
    status: Mapped[str] = mapped_column(String(20), default=JobStatus.QUEUED)
    requested_by: Mapped[str] = mapped_column(String(50))
    #: the window cleared: ``window_intervals`` intervals of the community's resolution, [window_start, window_end)
    window_start: Mapped[datetime]
    window_end: Mapped[datetime]
    window_intervals: Mapped[int]
    #: the firm part: the first ``delivery_intervals`` of the window (None: all of it, no lookahead)
    delivery_intervals: Mapped[int | None]
    snapshot: Mapped[dict[str, Any]]
    snapshot_hash: Mapped[str | None] = mapped_column(String(64))
    results: Mapped[dict[str, Any] | None]
    #: the agents' results of a succeeded run's ``results`` (whose ``agents`` is then empty) as one
    #: columnar float64 blob (``service.bridge.arrays``; None: in ``results``, as before 0031)
    agent_arrays: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)
    #: a succeeded run's summary as the admin and as a member read it (``service.domain.runs.summary_document``),
    #: so a summary reads neither the snapshot nor the results (None: not succeeded, or finished before 0022)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))
    #: max_t λ*_t of a succeeded run (currency/kWh), for listing runs without reading results
    max_price: Mapped[float | None]
    failure: Mapped[dict[str, Any] | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]

    @property
    def firm_intervals(self) -> int:
        """The delivery's length: the intervals of the window whose prices can become firm."""
        return self.window_intervals if self.delivery_intervals is None else self.delivery_intervals


class ShapingRecord(Base):
    """A computed shaping cap δ_max; ``applied`` when it became the community's cap."""

    __tablename__ = "shaping_result"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    #: unique: a job (an admin δ_max, or a clearing that recomputed the cap) yields at most one
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id", ondelete="SET NULL"), unique=True)
    method: Mapped[str] = mapped_column(String(20))
    #: None: no cap is needed (the grid's unlimited import at π_t ≤ λ† bounds every price)
    delta_max: Mapped[float | None]
    applied: Mapped[bool] = mapped_column(default=False)
    fingerprint: Mapped[str] = mapped_column(String(64))
    result: Mapped[dict[str, Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Schedule(Base):
    """A clearing the service fires itself: ``day_ahead`` (at a gate closure, the next local day)
    or ``rolling`` (every interval, a window ahead); ``spec`` as ``service.timegrid.parse_schedule``
    reads it, in the community's time zone."""

    __tablename__ = "schedule"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(20))
    spec: Mapped[dict[str, Any]]
    paused: Mapped[bool] = mapped_column(default=False, server_default=false())
    created_by: Mapped[str] = mapped_column(String(50))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    #: the window start of the last slot decided (fired, late, skipped or failed)
    last_window_start: Mapped[datetime | None]


class ScheduleSlot(Base):
    """One decision of a schedule for one window: unique per (schedule, window start), so a slot
    is fired once whatever the number of workers."""

    __tablename__ = "schedule_slot"
    __table_args__ = (UniqueConstraint("schedule_id", "window_start"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    schedule_id: Mapped[int] = mapped_column(ForeignKey("schedule.id", ondelete="CASCADE"))
    window_start: Mapped[datetime]
    window_end: Mapped[datetime]
    fire_at: Mapped[datetime]
    #: fire (on time), late (after a downtime, before its window began), skip (its window had begun), failed
    action: Mapped[str] = mapped_column(String(10))
    run_id: Mapped[int | None] = mapped_column(ForeignKey("clearing_run.id", ondelete="SET NULL"))
    problem: Mapped[dict[str, Any] | None]
    decided_at: Mapped[datetime] = mapped_column(default=utcnow)


class Alert(Base):
    """Something the coordinator should know about a community (``service.domain.alerts``): a
    price above λ† with its cause, a stale state, a failed run, a schedule slot fired late,
    skipped or failed.  ``at`` is when it concerns (an interval's start, a window's start)."""

    __tablename__ = "alert"
    __table_args__ = (
        Index("ix_alert_community_created", "community_id", "created_at"),
        Index("ix_alert_community_kind_at", "community_id", "kind", "at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"))
    kind: Mapped[str] = mapped_column(String(32))
    at: Mapped[datetime]
    detail: Mapped[str] = mapped_column(Text)
    data: Mapped[dict[str, Any]]
    run_id: Mapped[int | None] = mapped_column(ForeignKey("clearing_run.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    acknowledged_at: Mapped[datetime | None]
    acknowledged_by: Mapped[str | None] = mapped_column(String(50))


class SettledDay(Base):
    """A community's final statement lines of one local day [start_at, end_at), stored once its
    meter window closed (``community.settle_after`` after the day's end) and never recomputed:
    ``lines`` holds every interval's lines for every member (``service.domain.settlement``)."""

    __tablename__ = "settled_day"
    __table_args__ = (UniqueConstraint("community_id", "start_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    #: the local date, ISO 8601 (YYYY-MM-DD) in the community's time zone
    day: Mapped[str] = mapped_column(String(10))
    start_at: Mapped[datetime]
    end_at: Mapped[datetime]
    lines: Mapped[dict[str, Any]]
    settled_at: Mapped[datetime] = mapped_column(default=utcnow)


class Webhook(Base):
    """An admin's HTTP(S) endpoint that receives every new alert of a community, signed with
    HMAC-SHA256 under ``secret`` (kept to sign with; never shown again after it is set)."""

    __tablename__ = "webhook"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    url: Mapped[str] = mapped_column(String(2000))
    secret: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class AlertDelivery(Base):
    """One alert sent to one webhook, at least once: ``pending`` (next try at ``next_attempt_at``),
    ``delivered`` (a 2xx answer) or ``failed`` (out of attempts)."""

    __tablename__ = "alert_delivery"
    __table_args__ = (Index("ix_alert_delivery_due", "status", "next_attempt_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    alert_id: Mapped[int] = mapped_column(ForeignKey("alert.id", ondelete="CASCADE"), index=True)
    webhook_id: Mapped[int] = mapped_column(ForeignKey("webhook.id", ondelete="CASCADE"), index=True)
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(default=0)
    next_attempt_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_error: Mapped[str | None] = mapped_column(Text)
    delivered_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class VenClient(Base):
    """An agent's OAuth 2.0 client for OpenADR 3 (migration 0026): ``client_id`` is public, the
    secret is stored only as its SHA-256; ``scope`` is what its tokens may be granted."""

    __tablename__ = "ven_client"

    id: Mapped[int] = mapped_column(primary_key=True)
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"), unique=True)
    client_id: Mapped[str] = mapped_column(String(64), unique=True)
    secret_hash: Mapped[str] = mapped_column(String(64))
    scope: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class VenAccessToken(Base):
    """A bearer token the token endpoint issued to a VEN client: valid until ``expires_at`` for
    ``scope`` (space-separated, RFC 6749 §3.3), stored only as its SHA-256."""

    __tablename__ = "ven_access_token"
    __table_args__ = (Index("ix_ven_access_token_client_expiry", "ven_client_id", "expires_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    ven_client_id: Mapped[int] = mapped_column(ForeignKey("ven_client.id", ondelete="CASCADE"))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    scope: Mapped[str] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]


class VenSubscription(Base):
    """An OpenADR 3 subscription to a community's (program's) events (migration 0027): made by an
    agent's VEN (``agent_id``) or by the admin (None); ``object_operations`` as the specification's
    ``objectOperations`` (objects, operations, callbackUrl, bearerToken)."""

    __tablename__ = "ven_subscription"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"), index=True)
    agent_id: Mapped[int | None] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"))
    client_name: Mapped[str] = mapped_column(String(128))
    object_operations: Mapped[list[Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    modified_at: Mapped[datetime] = mapped_column(default=utcnow)


class NotificationDelivery(Base):
    """One OpenADR 3 notification (``body``) to one callback of a subscription, at least once:
    ``pending`` (next try at ``next_attempt_at``), ``delivered`` (a 2xx answer) or ``failed``."""

    __tablename__ = "notification_delivery"
    __table_args__ = (Index("ix_notification_delivery_due", "status", "next_attempt_at"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    subscription_id: Mapped[int] = mapped_column(ForeignKey("ven_subscription.id", ondelete="CASCADE"), index=True)
    url: Mapped[str] = mapped_column(String(2000))
    bearer_token: Mapped[str | None] = mapped_column(String(1000))
    object_type: Mapped[str] = mapped_column(String(16))
    operation: Mapped[str] = mapped_column(String(8))
    body: Mapped[str] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(16), default="pending")
    attempts: Mapped[int] = mapped_column(default=0)
    next_attempt_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_error: Mapped[str | None] = mapped_column(Text)
    delivered_at: Mapped[datetime | None]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class VenReport(Base):
    """An OpenADR 3 report of an agent's usage, as its VEN sent it (migration 0028); its USAGE
    became the agent's metered energy (a ``metered_kwh`` upload)."""

    __tablename__ = "ven_report"

    id: Mapped[int] = mapped_column(primary_key=True)
    community_id: Mapped[int] = mapped_column(ForeignKey("community.id", ondelete="CASCADE"))
    agent_id: Mapped[int] = mapped_column(ForeignKey("agent.id", ondelete="CASCADE"), index=True)
    event_id: Mapped[str] = mapped_column(String(128))
    client_name: Mapped[str] = mapped_column(String(128))
    report_name: Mapped[str | None] = mapped_column(String(128))
    payload_descriptors: Mapped[list[Any] | None] = mapped_column(JSON(none_as_null=True))
    resources: Mapped[list[Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    modified_at: Mapped[datetime] = mapped_column(default=utcnow)


class IdempotencyKey(Base):
    """A request sent with ``Idempotency-Key``: the first one's response, replayed to repeats.

    ``scope`` is the SHA-256 of the caller's bearer token (never the token), so keys of
    different callers never collide.  ``state`` is ``in_flight`` until the first request
    answered (a repeat meanwhile gets 409), then ``done`` with the stored response.
    """

    __tablename__ = "idempotency_key"
    __table_args__ = (UniqueConstraint("scope", "key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    scope: Mapped[str] = mapped_column(String(64))
    key: Mapped[str] = mapped_column(String(200))
    method: Mapped[str] = mapped_column(String(10))
    path: Mapped[str] = mapped_column(String(500))
    #: SHA-256 of method, path and body: the same key with another request is refused
    request_hash: Mapped[str] = mapped_column(String(64))
    state: Mapped[str] = mapped_column(String(20), default="in_flight")
    #: an in-flight key whose request did not finish by then (its process died) may be retried
    locked_until: Mapped[datetime]
    response_status: Mapped[int | None]
    response_headers: Mapped[dict[str, Any] | None]
    response_body: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(index=True)


class WorkerHeartbeat(Base):
    """A worker process that is (or was) running: renewed every heartbeat; /readyz reads it."""

    __tablename__ = "worker_heartbeat"

    id: Mapped[str] = mapped_column(String(100), primary_key=True)
    host: Mapped[str] = mapped_column(String(200))
    pid: Mapped[int]
    threads: Mapped[int]
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    seen_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


__all__ = [
    "Agent",
    "AgentState",
    "Alert",
    "Base",
    "ClearingRun",
    "Community",
    "CommunityChange",
    "Forecast",
    "IdempotencyKey",
    "Job",
    "Schedule",
    "ScheduleSlot",
    "ShapingRecord",
    "Tariff",
    "Webhook",
    "WorkerHeartbeat",
    "utcnow",
]
