"""Clearing runs: the request, the run with its intervals, schedules and money, the price curve."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microclear_client.enums import ShapingMethod
from microclear_client.models._common import LOOKAHEAD, Lookahead, RunStatus, StrictInt, Terminal, Timestamp, _Request
from microclear_client.models.results import AgentResult


class ClearRequest(_Request):
    """Clear a window of a community with the forecasts and states known now (or ``as_of``).

    The window's delivery: ``start`` (on the community's grid; default the next interval boundary
    after now, not before the grid's origin) and ``intervals`` or ``end`` (default the community's
    ``horizon``); it is solved with ``lookahead`` more (default the community's), whose prices are
    advisory."""

    community_id: StrictInt
    wait: Annotated[bool, Field(strict=True)] = Field(
        default=True, description="wait for the run (200), or answer 202 at once with its Location"
    )
    start: Timestamp | None = Field(default=None, description="the window's first interval, ISO 8601 with offset")
    intervals: Annotated[int, Field(strict=True, ge=1, le=10_000)] | None = Field(
        default=None, description="the window's length in intervals (or give end)"
    )
    end: Timestamp | None = Field(default=None, description="the window's end (exclusive), on the grid")
    lookahead: Lookahead | None = Field(
        default=None,
        description="solve this much past the window's end (advisory prices; default the community's lookahead): "
        + LOOKAHEAD,
    )
    as_of: Timestamp | None = Field(
        default=None,
        description="admin: clear with the data recorded at or before this time (rebuild a past clearing)",
    )

    @model_validator(mode="after")
    def _one_length(self) -> ClearRequest:
        if self.intervals is not None and self.end is not None:
            raise ValueError("give intervals or end, not both")
        return self


class IntervalPrice(BaseModel):
    """One interval of a run: its start time, the price and the energy balance."""

    t: int = Field(description="interval index, 0 … N−1")
    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    price: float = Field(description="λ*_t ≥ 0, currency/kWh")
    demand_kwh: float = Field(description="Σ_i h_i(u_i(t)), kWh")
    supply_kwh: float = Field(description="C(t) = Σ_i a_i(t), kWh")
    binding: bool = Field(description="demand equals supply plus import minus export (the price may be positive)")
    advisory: bool = Field(
        default=False,
        description="in the window's lookahead, past its delivery: the price is advisory, never firm (not in the "
        "price curve, statements or OpenADR events, and not in the run's settlement totals)",
    )
    import_kwh: float | None = Field(default=None, description="g_t ≥ 0, kWh imported from the grid (null: no grid)")
    export_kwh: float | None = Field(default=None, description="y_t ≥ 0, kWh exported to the grid (null: no grid)")
    import_price: float | None = Field(default=None, description="π_t, currency/kWh (null: no grid)")
    export_price: float | None = Field(default=None, description="ρ_t, currency/kWh (null: no grid)")
    grid_cost: str | None = Field(
        default=None,
        description="π_t g_t − ρ_t y_t, currency (decimal string; each product rounded once); > 0 the community pays "
        "the grid (admin; null for an agent or without a grid)",
    )
    community_balance: str | None = Field(
        default=None,
        description="−Σ_i payment_i(t) − grid_cost, currency: what the community keeps in this interval (admin)",
    )
    merchandising_surplus: float | None = Field(
        default=None,
        description="g_t (λ*_t − π_t) + y_t (ρ_t − λ*_t), currency, as the solver computed it (unrounded; admin, "
        "with a grid): Σ_i λ*_t e_i(t) + (π_t g_t − ρ_t y_t) + this = 0",
    )


class SessionOutcome(BaseModel):
    """One EV charging session of a run's window: its target and whether the schedule meets it."""

    id: int = Field(description="the session's id (PUT …/sessions)")
    arrival: datetime = Field(description="UTC")
    departure: datetime = Field(description="UTC")
    column: int = Field(description="the session's input and state column in the schedule")
    target_soc_kwh: float = Field(description="the state of charge it must hold at its departure, kWh, as solved")
    target_requested_kwh: float | None = Field(
        default=None, description="the target asked for, where it was out of reach from the carried state (else null)"
    )
    soc_at_departure_kwh: float | None = Field(
        description="the schedule's state of charge at the departure, kWh; null when it departs after the window"
    )
    met: bool | None = Field(
        description="the requested target is held at the departure (null: it departs after the window)"
    )


class AgentSchedule(AgentResult):
    """One agent's schedule at the competitive equilibrium (a building: u is cooling kWh, x indoor °C)."""

    agent_id: int
    name: str
    q_norm_submitted: float = Field(description="‖Q_i‖₂ as submitted (q for Q = q·I)")
    q_norm_solved: float = Field(description="‖Q_i‖₂ solved with: min(submitted, δ_max)")
    capped_by_shaping: bool = Field(description="q_norm_submitted was above the shaping cap δ_max")
    x0_source: str = Field(
        description="where x(0) came from: measurement (taken at the window's start, or the newest there is when no "
        "firm schedule carries it), measurement_predicted (a measurement carried to the window's start along the "
        "firm schedule), previous_run (the state a run that began after the newest measurement predicted), "
        "registration, or session (an EV: its first session's state of charge at arrival)"
    )
    x0_from: str | None = Field(description="the measurement's time, the previous run's id, or the session's id")
    x0_carried_by: str | None = Field(
        default=None, description="measurement_predicted: the id of the run whose firm schedule carried it"
    )
    x0_age: str | None = Field(
        default=None, description="a measurement's age at the window's start, ISO 8601 duration (PT18H)"
    )
    x0_stale: bool = Field(
        default=False, description="a measurement older than the community's max_state_age, used as it is"
    )
    x0_deviation: list[float] | None = Field(
        default=None,
        description="measurement_predicted: the measurement minus the state the firm schedule predicted for the "
        "interval boundary at or before it (how far the model had drifted)",
    )
    filled_intervals: list[int] = Field(
        default_factory=list, description="intervals without PV data, held at the last value before (hold_last)"
    )
    payments: list[str] = Field(
        description="λ*_t · e_i(t) per interval, in the community's currency: a decimal string rounded once to the "
        "minor unit; > 0 the community pays the building, < 0 the building pays"
    )
    payment_total: str = Field(description="Σ_t of payments, currency (decimal string): exactly the sum of them")
    sessions: list[SessionOutcome] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,
        description="an EV: its charging sessions in the window, each met or missed (absent for other agents)",
    )


class CappedAgent(BaseModel):
    """An agent solved at the cap instead of its own q."""

    agent_id: int
    name: str
    q_norm_submitted: float = Field(description="its ‖Q_i‖₂")
    q_norm_solved: float = Field(description="δ_max, the ‖Q_i‖₂ it was solved with")


class RunGridSettlement(BaseModel):
    """A run's exchange with the grid, summed over its intervals (the intervals carry each one)."""

    import_kwh: float = Field(description="Σ_t g_t, kWh imported")
    export_kwh: float = Field(description="Σ_t y_t, kWh exported")
    cost: str | None = Field(
        description="Σ_t (π_t g_t − ρ_t y_t), currency (decimal string: the sum of the intervals'); > 0 the community "
        "pays the grid (admin; null for an agent)"
    )
    merchandising_surplus: float | None = Field(
        description="Σ_t of the solver's merchandising surplus, currency (unrounded; admin): zero unless a limit binds"
    )
    method: str = Field(description="how the solver handled the grid: price_bounds, extended_dual or reference")


class RunSettlement(BaseModel):
    """What a run settles in money, in the community's currency (decimal strings at its minor unit;
    every total is exactly the sum of its rows).  Each agent's payments are on its schedule; the
    totals are over the delivery only (a lookahead's payments are advisory, like its prices)."""

    currency: str = Field(description="ISO 4217 code of every amount")
    members_total: str | None = Field(
        description="Σ_i Σ_t λ*_t e_i(t) over every member: > 0 the community pays its members on balance "
        "(admin; null for an agent)"
    )
    grid: RunGridSettlement | None = Field(description="the exchange with the grid over the run (null: no grid)")
    community_balance: str | None = Field(
        description="what the community keeps: −members_total − the grid's cost (the merchandising surplus, up to "
        "the rounding of the rows); without a grid only the rounding (admin; null for an agent)"
    )


class RunTerminal(BaseModel):
    """The terminal cost a run's window ended in (docs/terminal-cost.md)."""

    kind: Terminal
    price: float | None = Field(
        description="λ̄ of the cost-to-go, currency/kWh (null: stage, or the window's own not found yet)"
    )
    from_run: int | None = Field(
        description="the latest of the runs whose delivered prices over the day before the window λ̄ is the "
        "mean of (null: none)"
    )
    source: Literal["previous_run", "own_window"] | None = Field(
        default=None,
        description="previous_run: λ̄ is the mean of the prices delivered over the local day before the window "
        "(from_run the latest run of them); own_window: no run before the window, λ̄ is "
        "the window's own mean price (the fixed point λ̄ = mean_t λ*_t(λ̄), docs/terminal-cost.md); null: stage, or "
        "a run cleared before own-window prices with λ̄ = 0",
    )


class RunWindow(BaseModel):
    """The window a run clears: ``interval_count`` intervals of ``resolution``, [start, end): its
    delivery [start, delivery_end), firm, then its lookahead [delivery_end, end), advisory."""

    start: datetime = Field(description="start of the first interval, UTC")
    end: datetime = Field(description="end of the last interval solved (the lookahead's end), UTC")
    interval_count: int = Field(description="N, the number of intervals solved (delivery and lookahead)")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    delivery_end: datetime | None = Field(
        default=None, description="end of the delivery (the firm part), UTC; = end without a lookahead"
    )
    delivery_intervals: int | None = Field(default=None, description="the delivery's number of intervals")
    lookahead: str | None = Field(default=None, description="the lookahead solved past the delivery (PT0S: none)")


class ShapingCapApplied(BaseModel):
    """The shaping cap δ_max that applied to a run (``needed`` false: none was needed, it capped nobody)."""

    delta_max: float | None = Field(description="δ_max, the cap on ‖Q‖₂; null when not needed")
    needed: bool = Field(description="false: the grid's unlimited import at π_t ≤ λ† bounds every price")
    method: ShapingMethod = Field(description="bisection, theorem2, theorem3, safe or regula-falsi")
    recomputed: bool = Field(description="the inputs had changed, so the worker recomputed δ_max before this run")
    computed_for: RunWindow | None = Field(
        default=None,
        description="the window δ_max was computed for: always this run's (a cap computed for other inputs or "
        "another window is recomputed before it applies); null while the run has not finished",
    )
    fingerprint: str = Field(description="SHA-256 of the inputs δ_max was computed for (JobInputs.fingerprint)")
    capped_agents: list[CappedAgent] = Field(description="agents solved at the cap")


class OverThresholdRead(BaseModel):
    """An interval of a run priced above λ†, and why."""

    t: int = Field(description="interval index, 0 … N−1")
    start: datetime = Field(description="start of the interval, UTC")
    price: float = Field(description="λ*_t, currency/kWh")
    cause: str = Field(
        description="tariff (the grid's tariff sets the price: no cap lowers it while the community imports), "
        "feeder_limit (the import is at its limit and the price above the tariff), tracking (the agents' "
        "references alone use more than the supply) or supply (the supply is short of the agents' demand: a "
        "smaller cap lowers it)"
    )


class RunRead(BaseModel):
    """A clearing run: its status and, once succeeded, the prices and schedules (an agent sees its own)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    status: RunStatus
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    snapshot_hash: str | None = Field(description="SHA-256 of the exact inputs solved")
    window: RunWindow | None = Field(default=None, description="the window cleared")
    terminal: RunTerminal | None = Field(default=None, description="the terminal cost the window ended in")
    prices: list[float] | None = Field(default=None, description="λ*_t, currency/kWh, one per interval")
    max_price: float | None = Field(default=None, description="max_t λ*_t, currency/kWh")
    argmax_t: int | None = Field(default=None, description="the interval of the highest price")
    price_threshold: float | None = Field(default=None, description="λ†, currency/kWh")
    within_threshold: bool | None = Field(default=None, description="max_t λ*_t ≤ λ†")
    over_threshold: list[OverThresholdRead] | None = Field(
        default=None,
        description="every interval priced above λ†, with its cause (null for runs stored before it was computed)",
    )
    intervals: list[IntervalPrice] | None = Field(default=None, description="per interval: time, price, balance")
    agents: list[AgentSchedule] | None = Field(
        default=None,
        description="schedules the caller may see (null unless include=schedules: the answer is the run's summary)",
    )
    shaping_cap: ShapingCapApplied | None = Field(
        default=None, description="the shaping cap δ_max that applied, if any"
    )
    settlement: RunSettlement | None = Field(
        default=None, description="the run's money: members' total and the community's balance"
    )
    welfare: float | None = Field(default=None, description="Σ_i f_i, currency")
    equilibrium: dict[str, float] | None = Field(default=None, description="competitive-equilibrium residuals")
    kkt: dict[str, float] | None = Field(default=None, description="KKT residuals of the social-welfare problem")
    certificate: dict[str, Any] | None = Field(
        default=None,
        description="solver.certify's verdict: certified, worst_interval, rule, max_residual, tol (null for old runs)",
    )
    solver: dict[str, Any] | None = Field(default=None, description="engine, status, iterations, seconds")
    failure: dict[str, Any] | None = Field(default=None, description="the problem document of a failed run")


class CurvePoint(BaseModel):
    """One interval of the community's price curve."""

    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    price: float | None = Field(description="λ*_t, currency/kWh; null when no run cleared it before it began")
    run_id: int | None = Field(description="the run whose price this is")
    price_threshold: float | None = Field(
        default=None, description="λ†, currency/kWh, as that run was cleared against it (null: no run)"
    )
    import_price: float | None = Field(
        default=None, description="π_t, currency/kWh, the grid's import price that run cleared with (null: no grid)"
    )
    export_price: float | None = Field(
        default=None, description="ρ_t, currency/kWh, the grid's export price that run cleared with (null: no grid)"
    )


class PriceCurveRead(BaseModel):
    """The community's prices over time: for each interval, the price of the latest run that
    cleared it before the interval began (a committed price never changes afterwards)."""

    community_id: int
    currency: str = Field(description="ISO 4217 code; prices are currency/kWh")
    timezone: str = Field(description="the community's IANA time zone (the CSV's local_start column)")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    start: datetime = Field(description="start of the first interval, UTC")
    end: datetime = Field(description="end of the last interval, UTC")
    intervals: list[CurvePoint]
