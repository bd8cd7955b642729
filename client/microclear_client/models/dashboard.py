"""The dashboard's view (agents, runs, money), its history over local days, and the health check."""

from __future__ import annotations

from datetime import date, datetime
from typing import Literal

from pydantic import BaseModel, Field

from microclear_client.models._common import RunStatus
from microclear_client.models.agents import AgentKind
from microclear_client.models.alerts import AlertKind, AlertRead
from microclear_client.models.clearing import PriceCurveRead, RunRead
from microclear_client.models.communities import CommunityRead
from microclear_client.models.forecasts import EvSessionRead, ForecastRead
from microclear_client.models.shaping import JobRead
from microclear_client.models.statements import StatementCommunity, StatementTotal


class Viewer(BaseModel):
    """Who the dashboard is shown to."""

    role: Literal["admin", "agent", "enrollment"]
    agent_id: int | None = Field(description="the agent's id when role is agent")


class DashboardAgent(BaseModel):
    """An agent's preference against the cap, and the forecast a clearing would use now."""

    id: int
    name: str
    q_norm: float = Field(description="‖Q‖₂ (q for Q = q·I), the quantity the shaping cap δ_max bounds")
    above_shaping_cap: bool = Field(description="q_norm > δ_max: the agent is cleared at the shaping cap")
    forecast: ForecastRead | None = Field(description="the latest forecast version (the one in use), if any")
    kind: AgentKind = Field(
        default="matrices", description="how the agent registered: its matrices, a building, or a device"
    )
    sessions: list[EvSessionRead] | None = Field(
        default=None, description="an EV: its charging sessions not yet ended, the next first (null for other agents)"
    )
    household: str | None = Field(
        default=None, description="the household it settles in (statements sum it with its housemates); null: none"
    )


class RunSummary(BaseModel):
    """One clearing run in the dashboard's list of recent runs."""

    id: int
    status: RunStatus
    created_at: datetime
    finished_at: datetime | None
    max_price: float | None = Field(description="max_t λ*_t, currency/kWh (succeeded runs)")
    within_threshold: bool | None = Field(description="max_t λ*_t ≤ λ†")
    failure_detail: str | None = Field(description="why a failed run failed")


class BuildingMoney(BaseModel):
    """A building's money over a run or a day."""

    agent_id: int
    name: str
    trade_kwh: float = Field(description="Σ_t e_i(t), kWh; > 0 sold to the community on balance")
    payment: str = Field(description="Σ_t λ*_t e_i(t), currency (decimal string); > 0 the community pays it")
    imbalance: str | None = Field(
        description="its metered deviations settled, currency; > 0 paid to it (a day; null for a run: a run is a "
        "schedule, metering is settled on statements)"
    )
    total: str = Field(description="payment + imbalance, currency")
    household: str | None = Field(default=None, description="the household it settles in; null: none")


class GridMoney(BaseModel):
    """The community's exchange with the grid over a run or a day."""

    import_kwh: float = Field(description="Σ_t g_t, kWh imported")
    export_kwh: float = Field(description="Σ_t y_t, kWh exported")
    cost: str | None = Field(
        description="Σ_t (π_t g_t − ρ_t y_t), currency; > 0 the community pays the grid (admin; null for an agent)"
    )


class MoneyPeriod(BaseModel):
    """The money of a run's window, or of a local day at the firm prices."""

    start: datetime = Field(description="UTC")
    end: datetime = Field(description="UTC")
    run_id: int | None = Field(description="the run (the last run's view; null for a day)")
    unsettled_intervals: int = Field(description="intervals without a firm price (a day: not yet cleared)")
    buildings: list[BuildingMoney] = Field(description="every building for the admin; an agent its own")
    grid: GridMoney | None = Field(description="the exchange with the grid (null: none, or an agent's day)")
    community_balance: str | None = Field(
        description="what the community keeps, currency (admin; null for an agent): −Σ payments − Σ imbalance"
    )


class DashboardMoney(BaseModel):
    """The dashboard's money view: the last run's payments and the current local day's."""

    currency: str = Field(description="ISO 4217 code of every amount")
    last_run: MoneyPeriod | None = Field(description="the latest succeeded run's payments, if any")
    today: MoneyPeriod = Field(description="the community's current local day, settled at the firm prices")


class DashboardRead(BaseModel):
    """Everything ``GET /communities/{cid}/dashboard`` shows, as the caller may see it."""

    community: CommunityRead
    viewer: Viewer
    latest_run: RunRead | None = Field(description="the latest succeeded clearing run (an agent sees its own schedule)")
    agents: list[DashboardAgent] = Field(description="every agent for the admin; an agent sees itself only")
    runs: list[RunSummary] = Field(description="the most recent clearing runs, newest first")
    jobs: list[JobRead] = Field(description="queued and running jobs with their progress (an agent: clearing jobs)")
    money: DashboardMoney = Field(description="trades and payments per building: the last run and today")
    alerts: list[AlertRead] = Field(
        default_factory=list,
        description="the newest alerts not yet acknowledged (admin; [] for an agent): prices above λ† with their "
        "cause, stale or contradicted states, failed runs and schedule slots",
    )


class HistoryDay(BaseModel):
    """One local day of the dashboard's history: its statement in brief (the full one is
    ``GET /communities/{cid}/statements`` over ``start`` … ``end``, as JSON or CSV)."""

    day: date = Field(description="the local day, in the community's time zone")
    start: datetime = Field(description="its first interval's start, UTC (local midnight, on the grid)")
    end: datetime = Field(description="the next day's first interval's start, UTC")
    intervals: int = Field(description="its intervals: 96 quarter-hours, 92 or 100 on a DST day")
    unsettled_intervals: int = Field(description="intervals no run cleared before they began (no price)")
    final_intervals: int = Field(description="intervals whose lines are final (the day metered and settled)")
    community: StatementCommunity | None = Field(
        description="admin: the members' payments and imbalance, the grid's cost and what the community keeps; "
        "null for an agent"
    )
    own: StatementTotal | None = Field(description="an agent: its own total over the day; null for the admin")


class HistoryMark(BaseModel):
    """An interval an alert names, to mark on the price curve."""

    start: datetime = Field(description="UTC")
    end: datetime = Field(description="UTC")
    alert_id: int
    kind: AlertKind
    cause: str | None = Field(description="price_above_threshold: tariff, feeder_limit, tracking or supply")


class DashboardHistory(BaseModel):
    """The dashboard's history over whole local days ``first_day`` … ``last_day``: the firm price
    curve (each interval's λ*_t with the λ†, π_t and ρ_t it was cleared against), the alerts raised
    for its intervals and the intervals they name, and each day's statement in brief."""

    community_id: int
    timezone: str = Field(description="the community's IANA time zone: the days are its local days")
    currency: str = Field(description="ISO 4217 code of every price and amount")
    first_day: date
    last_day: date = Field(description="the last local day shown (inclusive)")
    prices: PriceCurveRead = Field(description="the firm price curve over the days, currency/kWh (GET …/prices)")
    alerts: list[AlertRead] = Field(
        description="admin: the alerts whose interval falls in the days, oldest first (at most 200); [] for an agent"
    )
    marks: list[HistoryMark] = Field(description="every interval the alerts name, oldest first")
    days: list[HistoryDay]


class Health(BaseModel):
    """Liveness: the service is up and its database answers."""

    status: Literal["ok"]
    database: str = Field(description="the database's kind (sqlite, postgresql), never its URL")
    revision: str | None
    worker: bool
