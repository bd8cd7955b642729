"""Request and response bodies (pydantic v2): ``<Thing>Create`` / ``<Thing>Update`` / ``<Thing>Read``.

Requests forbid unknown fields and take numbers strictly: booleans and strings are not
numbers, NaN and ±Inf are rejected.  Matrices are lists of rows.  Shape, symmetry and
definiteness are the solver's rules and are checked by building a ``solver.Agent``
(see :mod:`service.bridge`).
"""

from __future__ import annotations

import unicodedata
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, ClassVar, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import (
    AfterValidator,
    AliasChoices,
    AnyHttpUrl,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    UrlConstraints,
    ValidationInfo,
    field_validator,
    model_validator,
)

import service.timegrid as timegrid
from service.bridge import AgentResult, ShapingOutcome
from service.enums import JobKind, JobStatus, ShapingMethod

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
StrictInt = Annotated[int, Field(strict=True)]
Matrix = Annotated[list[list[FiniteFloat]], Field(min_length=1)]
Vector = Annotated[list[FiniteFloat], Field(min_length=1)]


def _plain_name(value: str) -> str:
    """A name shown to people: no control characters (NUL, newlines, escapes) and no invisible
    formatting characters (bidirectional overrides and isolates, zero-width marks), which would
    disguise one name as another or break a plot or a log line."""
    for ch in value:
        category = unicodedata.category(ch)
        if category in ("Cc", "Cf"):
            what = unicodedata.name(ch, category)
            raise ValueError(f"must not contain control or formatting characters; found U+{ord(ch):04X} ({what})")
    return value


Name = Annotated[str, Field(min_length=1, max_length=200, pattern=r"\S"), AfterValidator(_plain_name)]

RunStatus = JobStatus  # a clearing run has its job's statuses


def _iso_text(value: Any) -> Any:
    """A timestamp is ISO 8601 text (a number is not a time: pydantic would read it as Unix seconds)."""
    if not isinstance(value, str | datetime):
        raise ValueError("must be an ISO 8601 date-time string with an offset, e.g. 2025-06-01T00:00:00Z")
    return value


def _iana_zone(value: str) -> str:
    """An IANA time-zone name that this machine's tz database knows."""
    try:
        ZoneInfo(value)
    except (ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"unknown time zone {value!r}; use an IANA name such as Australia/Sydney or UTC") from None
    return value


TimeZoneName = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_iana_zone)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)


# --- communities -----------------------------------------------------------------------


def _resolution(value: str) -> str:
    return timegrid.format_resolution(timegrid.parse_resolution(value))


def _currency(value: str) -> str:
    return timegrid.check_currency(value)


Resolution = Annotated[
    str,
    Field(description="ISO 8601 duration of one interval that divides a day: PT15M, PT30M, PT1H, …"),
    AfterValidator(_resolution),
]
Currency = Annotated[str, Field(description="ISO 4217 code, e.g. EUR, AUD, USD"), AfterValidator(_currency)]
#: the range of times the service accepts: a market clears neither before 1970 nor after 2200
EARLIEST, LATEST = datetime(1970, 1, 1, tzinfo=UTC), datetime(2200, 1, 1, tzinfo=UTC)


def _in_range(value: datetime) -> datetime:
    if not EARLIEST <= value < LATEST:
        raise ValueError(f"must be from {EARLIEST.isoformat()} to before {LATEST.isoformat()}, got {value.isoformat()}")
    return value


Timestamp = Annotated[AwareDatetime, BeforeValidator(_iso_text), AfterValidator(_in_range)]
NonNegativeFloat = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
MissingData = Literal["refuse", "hold_last"]
MISSING_DATA = (
    "an interval of a window without data: refuse the clearing (422 naming it), or hold_last: the agent's "
    "last value before it (recorded in the run's snapshot as filled intervals)"
)


#: the longest max_state_age a community may set
MAX_STATE_AGE_LIMIT = timedelta(days=30)
MAX_STATE_AGE = (
    "ISO 8601 hours and minutes (PT6H, PT90M): a measured state older than this at a window's start that no firm "
    "schedule carries forward is used as x(0) as it is, and the run marks it stale (x0_stale); at most PT720H"
)


def _state_age(value: str) -> str:
    return timegrid.format_duration(timegrid.parse_duration(value, field="max_state_age", at_most=MAX_STATE_AGE_LIMIT))


StateAge = Annotated[str, Field(max_length=16), AfterValidator(_state_age)]

#: the longest lookahead a community, a schedule or a clearing may ask for
MAX_LOOKAHEAD = timedelta(days=7)
LOOKAHEAD = (
    "ISO 8601 hours and minutes (PT12H), or PT0S for none: a window is solved over its delivery plus this much "
    "more; only the delivery's prices are firm (the price curve, statements, OpenADR), the lookahead's are "
    "advisory (in the run, marked) and its forecasts must be there (or the missing-data policy applies); a whole "
    "number of the community's intervals, at most PT168H"
)


def _lookahead(value: str) -> str:
    if value in ("PT0S", "PT0M", "PT0H"):
        return "PT0S"
    return timegrid.format_duration(timegrid.parse_duration(value, field="lookahead", at_most=MAX_LOOKAHEAD))


Lookahead = Annotated[str, Field(max_length=16), AfterValidator(_lookahead)]

#: the longest settle_after a community may set
MAX_SETTLE_AFTER = timedelta(days=90)
SETTLE_AFTER = (
    "ISO 8601 hours and minutes (PT48H): a local day's statement becomes final this long after the day ends (its "
    "meter window closes): its lines are then stored and never recomputed, and meters for it are refused (409); at "
    "most PT2160H"
)


def _settle_after(value: str) -> str:
    return timegrid.format_duration(timegrid.parse_duration(value, field="settle_after", at_most=MAX_SETTLE_AFTER))


SettleAfter = Annotated[str, Field(max_length=16), AfterValidator(_settle_after)]
Terminal = Literal["stage", "cost_to_go"]
FEEDER_ALERT_SHARE = (
    "a run whose grid import is at its limit in more than this share of its intervals raises a feeder_binding "
    "alert (0 … 1, default 0.5)"
)
MAX_STATE_DEVIATION = (
    "a measured state farther than this (in the state's units, the largest component: °C for a building) from "
    "the state the firm schedule predicted for it raises a state_contradiction alert; null: never"
)
Surplus = Literal["keep", "return_by_consumption", "return_equally"]
SURPLUS = (
    "what statements do with each interval's community balance (what the members' payments, the imbalance and the "
    "grid leave it: the merchandising surplus of a binding feeder): keep it, or return it to the interval's members "
    "as return lines, in proportion to what each bought (return_by_consumption; equally if none bought) or equally "
    "(return_equally), so that the community keeps 0 exactly"
)
Share = Annotated[float, Field(strict=True, ge=0.0, le=1.0, allow_inf_nan=False)]
Deviation = Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)]
TERMINAL = (
    "a window's terminal cost: stage (φ_i = Q_i, the paper's finite horizon: the window ends the world) or "
    "cost_to_go (each agent's infinite-horizon cost-to-go at λ̄, the mean firm price of the run before the "
    "window, 0 without one; recorded in each run; docs/terminal-cost.md)"
)

IMBALANCE = (
    "how a member's deviation from its trade (metered − scheduled, kWh) is settled on statements: "
    "`shortfall` (it delivered less or drew more than scheduled) and `surplus` (more, or less), each a price in "
    "currency/kWh, `price` (the interval's firm price λ*_t), or the grid's `import_price` π_t (shortfall) / "
    "`export_price` ρ_t (surplus), which need a grid connection. null: the default — π_t for shortfall and ρ_t "
    "for surplus with a grid connection, the firm price λ*_t for both without one"
)


#: a price's physical range, currency/kWh, and a grid limit's, kWh per interval (service.domain.series)
Price = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1e4, le=1e4)]
NonNegativePrice = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=1e4)]
Limit = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=1e7)]


class ImbalancePrice(_Request):
    """The community's imbalance prices: what a deviation of a member's metered energy from its
    scheduled trade costs or earns (amount = price × (metered − trade), > 0 paid to the member)."""

    shortfall: NonNegativePrice | Literal["import_price", "price"] = Field(
        description="metered < scheduled: currency/kWh, `price` (λ*_t) or `import_price` (π_t, needs a grid)"
    )
    surplus: NonNegativePrice | Literal["export_price", "price"] = Field(
        description="metered > scheduled: currency/kWh, `price` (λ*_t) or `export_price` (ρ_t, needs a grid)"
    )


GRID = (
    "the community's connection to the grid: import price π_t and export price ρ_t ≤ π_t (currency/kWh) and the "
    "import / export limits (kWh per interval; null: unlimited), as constants here and as time series uploaded to "
    "PUT /communities/{id}/grid/series/{quantity} (the latest upload covering an interval wins, else the constant; a "
    "null price must come from its series). null: no grid connection (every kWh is the members')"
)


class GridSettings(_Request):
    """A grid connection's constants: every interval without an uploaded series value takes them."""

    import_price: Price | None = Field(
        description="π_t, currency/kWh (|π| ≤ 10⁴), what importing costs the community; null: from its series only"
    )
    export_price: Price | None = Field(
        description="ρ_t ≤ π_t, currency/kWh (|ρ| ≤ 10⁴), what exporting earns it; null: from its series only"
    )
    import_limit_kwh: Limit | None = Field(default=None, description="G_t, kWh per interval (≤ 10⁷); null: unlimited")
    export_limit_kwh: Limit | None = Field(default=None, description="E_t, kWh per interval (≤ 10⁷); null: unlimited")

    @model_validator(mode="after")
    def _export_below_import(self) -> GridSettings:
        if self.import_price is not None and self.export_price is not None and self.export_price > self.import_price:
            raise ValueError(
                f"export_price {self.export_price:g} is above import_price {self.import_price:g}: ρ_t ≤ π_t, else "
                "importing to export pays without end"
            )
        if self.import_price is not None and self.import_price < 0 and self.import_limit_kwh is None:
            raise ValueError(
                f"import_price {self.import_price:g} < 0 with an unlimited import: importing without end would pay; "
                "give import_limit_kwh"
            )
        return self


class CommunityCreate(_Request):
    """One microgrid market on a time grid: intervals of ``resolution`` from ``start`` (the grid's
    origin), a default window of ``horizon`` intervals, threshold λ† in ``currency``/kWh."""

    name: Name
    horizon: Annotated[int, Field(strict=True, ge=1, le=10_000)] = Field(
        description="N, the default window: the number of intervals a clearing covers"
    )
    price_threshold: PositiveFloat = Field(description="λ†, the affordability threshold, currency/kWh")
    resolution: Resolution | None = Field(default=None, description="interval length (default PT1H)")
    interval_minutes: Annotated[int, Field(strict=True, ge=1, le=24 * 60)] | None = Field(
        default=None, description="the interval length in minutes: an alias of resolution (give one of the two)"
    )
    start: Timestamp | None = Field(
        default=None,
        description="the grid's origin, ISO 8601 with offset; default: the next interval boundary after now "
        "(on the grid through the current hour)",
    )
    timezone: TimeZoneName = Field(
        default="UTC",
        description="IANA time zone of the community (e.g. Australia/Sydney): its local days, plots and dashboard",
    )
    currency: Currency = Field(default="EUR", description="ISO 4217 code of the community's money")
    missing_data: MissingData = Field(default="refuse", description=MISSING_DATA)
    max_state_age: StateAge = Field(default="PT6H", description=MAX_STATE_AGE)
    lookahead: Lookahead = Field(default="PT0S", description=LOOKAHEAD)
    settle_after: SettleAfter = Field(default="PT48H", description=SETTLE_AFTER)
    terminal: Terminal = Field(
        default="cost_to_go",
        description=TERMINAL + "; a new community's default is cost_to_go (stage reproduces the paper's windows)",
    )
    feeder_alert_share: Share = Field(default=0.5, description=FEEDER_ALERT_SHARE)
    max_state_deviation: Deviation | None = Field(default=None, description=MAX_STATE_DEVIATION)
    surplus: Surplus = Field(default="keep", description=SURPLUS)
    imbalance_price: ImbalancePrice | None = Field(default=None, description=IMBALANCE)
    grid: GridSettings | None = Field(default=None, description=GRID)

    @model_validator(mode="after")
    def _one_resolution(self) -> CommunityCreate:
        if self.resolution is not None and self.interval_minutes is not None:
            minutes = timegrid.parse_resolution(self.resolution).total_seconds() / 60
            if minutes != self.interval_minutes:
                raise ValueError(
                    f"resolution {self.resolution} and interval_minutes {self.interval_minutes} disagree; give one"
                )
        if self.interval_minutes is not None:
            timegrid.parse_resolution(f"PT{self.interval_minutes}M")  # it must divide a day
        return self

    @property
    def minutes(self) -> int:
        """The interval length in minutes."""
        if self.resolution is not None:
            return int(timegrid.parse_resolution(self.resolution).total_seconds() // 60)
        return self.interval_minutes or 60


class CommunityUpdate(_Request):
    """A change of a community's settings: applies to the next clearing and is kept in its history.

    A new λ† makes a shaping cap computed under the old one stale (recomputed before the next
    clearing)."""

    name: Name | None = None
    price_threshold: PositiveFloat | None = Field(default=None, description="λ†, currency/kWh")
    horizon: Annotated[int, Field(strict=True, ge=1, le=10_000)] | None = Field(
        default=None, description="the default window, intervals"
    )
    timezone: TimeZoneName | None = None
    missing_data: MissingData | None = Field(default=None, description=MISSING_DATA)
    max_state_age: StateAge | None = Field(default=None, description=MAX_STATE_AGE)
    lookahead: Lookahead | None = Field(default=None, description=LOOKAHEAD)
    settle_after: SettleAfter | None = Field(default=None, description=SETTLE_AFTER)
    terminal: Terminal | None = Field(default=None, description=TERMINAL)
    feeder_alert_share: Share | None = Field(default=None, description=FEEDER_ALERT_SHARE)
    max_state_deviation: Deviation | None = Field(default=None, description=MAX_STATE_DEVIATION + " (null: off)")
    surplus: Surplus | None = Field(default=None, description=SURPLUS)
    imbalance_price: ImbalancePrice | None = Field(default=None, description=IMBALANCE + " (null: back to it)")
    grid: GridSettings | None = Field(default=None, description=GRID + "; a new object replaces the constants")

    #: settings whose null is a value (the default, no grid), not a missing one
    NULLABLE: ClassVar[frozenset[str]] = frozenset({"imbalance_price", "grid", "max_state_deviation"})

    @model_validator(mode="after")
    def _no_nulls(self) -> CommunityUpdate:
        for name in self.model_fields_set - self.NULLABLE:
            if getattr(self, name) is None:
                raise ValueError(f"{name} may not be null")
        if not self.model_fields_set:
            raise ValueError("nothing to update")
        return self


class CommunityChangeRead(BaseModel):
    """One change of a community's settings."""

    model_config = ConfigDict(from_attributes=True)

    field: str = Field(description="the setting changed (price_threshold, horizon, name, timezone)")
    old_value: Any = Field(description="its value before (λ† in currency/kWh, horizon in intervals)")
    new_value: Any = Field(description="its value after (λ† in currency/kWh, horizon in intervals)")
    changed_by: str
    changed_at: datetime


class ShapingCapRead(BaseModel):
    """The community's shaping cap: no agent is cleared with q (or ‖Q‖₂) above ``delta_max``; or
    ``needed`` false: the grid's unlimited import at π_t ≤ λ† bounds every price, and the cap
    applies to nobody."""

    delta_max: float | None = Field(
        description="δ_max, the cap on q = ‖Q‖₂ (the units of q, currency per state unit²); null when not needed"
    )
    needed: bool = Field(description="false: no cap is needed (reason says why), none applies")
    reason: str | None = Field(default=None, description="why no cap is needed")
    method: ShapingMethod = Field(description="bisection, theorem2, theorem3, safe or regula-falsi")
    computed_at: datetime | None
    stale: bool = Field(
        description="the default window's inputs (window, λ†, agents, forecasts) differ from those δ_max was "
        "computed for; recomputed before the next clearing"
    )
    window_start: datetime | None = Field(default=None, description="the window δ_max was computed for (UTC)")
    fingerprint: str = Field(description="SHA-256 of the inputs δ_max was computed for (JobInputs.fingerprint)")


class CommunityRead(BaseModel):
    """A community: N intervals of ``interval_minutes`` from ``start`` (UTC), threshold λ†, its cap."""

    id: int
    name: str
    horizon: int = Field(description="N, the number of intervals")
    price_threshold: float = Field(description="λ†, the affordability threshold, currency/kWh")
    interval_minutes: int = Field(description="length of one interval, minutes")
    resolution: str = Field(description="length of one interval, ISO 8601 duration")
    start: datetime = Field(description="the grid's origin, UTC")
    timezone: str = Field(description="IANA time zone of the community's local days, plots and dashboard")
    currency: str = Field(description="ISO 4217 code of the community's money")
    missing_data: MissingData = Field(description=MISSING_DATA)
    max_state_age: str = Field(description=MAX_STATE_AGE)
    lookahead: str = Field(description=LOOKAHEAD)
    settle_after: str = Field(description=SETTLE_AFTER)
    terminal: Terminal = Field(description=TERMINAL)
    feeder_alert_share: float = Field(description=FEEDER_ALERT_SHARE)
    max_state_deviation: float | None = Field(description=MAX_STATE_DEVIATION)
    surplus: Surplus = Field(description=SURPLUS)
    imbalance_price: ImbalancePrice | None = Field(description=IMBALANCE)
    grid: GridSettings | None = Field(description=GRID)
    created_at: datetime
    archived_at: datetime | None = Field(
        default=None, description="when it was archived (null: active): its data kept, its tokens revoked, no clearing"
    )
    agent_count: int
    shaping_cap: ShapingCapRead | None = Field(description="the shaping cap δ_max, once the admin computed one")


class CommunityCreated(CommunityRead):
    """A new community, with its enrollment key (shown only in this answer)."""

    enrollment_key: str = Field(description="shown once: lets buildings register themselves")


# --- agents ----------------------------------------------------------------------------


class BuildingSpec(_Request):
    """A building's physical description (first-order TCL with rooftop PV, ``solver/microgrid.py``).

    x(t+1) = a x(t) + (1 − a)(θ_amb(t) − η R_th P(t)), a = exp(−Δt/(R_th C_th)), Δt the
    community's interval; the input is the cooling energy u = P·Δt (kWh), the reference is
    the setpoint.  The service derives A, B, H, R, x0, q and the tracking terms x_ref, offset.
    """

    thermal_resistance_c_per_kw: PositiveFloat = Field(description="R_th, °C/kW")
    thermal_capacitance_kwh_per_c: PositiveFloat = Field(description="C_th, kWh/°C")
    cop: PositiveFloat = Field(description="η, cooling efficiency (kW of heat removed per kW of electricity)")
    setpoint_c: FiniteFloat = Field(description="x̄, the indoor setpoint, °C")
    ambient_c: FiniteFloat | Vector = Field(
        description="θ_amb(t), the ambient temperature forecast, °C: one number, or one value per interval"
    )
    initial_c: FiniteFloat | None = Field(
        default=None, description="x(0), the indoor temperature now, °C (default: the setpoint)"
    )
    comfort_weight: PositiveFloat = Field(
        description="q, currency/°C² per interval: the preference the shaping cap bounds"
    )
    effort_weight: PositiveFloat = Field(description="R, currency/kWh²: the cost of deviating from the steady cooling")
    resource_weight: PositiveFloat | None = Field(
        default=None,
        description="H in h(u) = H u², 1/kWh; default Σ|ū(t)|/Σū(t)² with ū(t) = (θ_amb(t) − x̄)Δt/(η R_th) the "
        "energy that holds the setpoint over the ambient given, so that h adds up to the electricity drawn (kWh "
        "per interval) on that operating schedule",
    )
    supply_kwh: FiniteFloat | Vector | None = Field(
        default=None,
        validation_alias=AliasChoices("supply_kwh", "pv_excess_kwh"),
        description="a_i(t), PV energy left after the base load, kWh per interval (≥ 0) — the same name as a "
        "forecast's supply_kwh; when given it becomes the agent's first forecast version, otherwise PUT "
        "…/forecast before clearing. `pv_excess_kwh` is its old name, still accepted",
    )

    @model_validator(mode="before")
    @classmethod
    def _one_name_for_the_supply(cls, data: Any) -> Any:
        if isinstance(data, dict) and "supply_kwh" in data and "pv_excess_kwh" in data:
            raise ValueError("give supply_kwh only (pv_excess_kwh is its old name)")
        return data


class BuildingUpdate(_Request):
    """A change of a building's physical description: any of its fields but its PV (a forecast).
    The service derives A, B, H, R, q and the tracking terms again; windows cleared after the change
    use them (a run keeps the snapshot it solved), and each changed field is kept in the agent's
    history."""

    thermal_resistance_c_per_kw: PositiveFloat | None = Field(default=None, description="R_th, °C/kW")
    thermal_capacitance_kwh_per_c: PositiveFloat | None = Field(default=None, description="C_th, kWh/°C")
    cop: PositiveFloat | None = Field(default=None, description="η, cooling efficiency")
    setpoint_c: FiniteFloat | None = Field(default=None, description="x̄, the indoor setpoint, °C")
    ambient_c: FiniteFloat | None = Field(
        default=None, description="θ_amb, one ambient temperature for every window, °C (a series: PUT …/ambient)"
    )
    comfort_weight: PositiveFloat | None = Field(default=None, description="q, currency/°C² per interval")
    effort_weight: PositiveFloat | None = Field(default=None, description="R, currency/kWh²")
    resource_weight: PositiveFloat | None = Field(default=None, description="H in h(u) = H u², 1/kWh")

    @model_validator(mode="after")
    def _something(self) -> BuildingUpdate:
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"building.{name} may not be null")
        if not self.model_fields_set:
            raise ValueError("nothing to update in building")
        return self


class AgentCreate(_Request):
    """An agent, in one of two forms.

    Matrices: x(t+1) = A x(t) + B u(t), resource use uᵀHu, input cost uᵀRu, x(0) = ``x0`` and
    exactly one of q (Q = q·I) or Q.  Or a physical ``building`` description (and nothing
    else but ``name``): the service derives the matrices and the tracking terms.
    """

    name: Name = Field(description="unique within the community")
    A: Matrix | None = Field(default=None, description="d×d state matrix (rows)")
    B: Matrix | None = Field(default=None, description="d×m input matrix")
    H: Matrix | None = Field(
        default=None,
        description="m×m SPD resource matrix: h(u) = uᵀHu is the agent's energy use per interval, kWh (the unit of "
        "its supply a_i(t), which the market balances it against)",
    )
    R: Matrix | None = Field(default=None, description="m×m SPD input cost: uᵀRu, currency")
    x0: Vector | None = Field(default=None, description="x(0), d values")
    q: PositiveFloat | None = Field(default=None, description="Q = q·I, currency per state unit² (the capped value)")
    Q: Matrix | None = Field(default=None, description="d×d SPD preference matrix (instead of q)")
    building: BuildingSpec | None = Field(default=None, description="a physical description instead of the matrices")

    @model_validator(mode="after")
    def _one_form(self) -> AgentCreate:
        matrices = [k for k in ("A", "B", "H", "R", "x0", "q", "Q") if getattr(self, k) is not None]
        if self.building is not None:
            if matrices:
                raise ValueError(f"give either building or the matrices, not both (also got {', '.join(matrices)})")
            return self
        missing = [k for k in ("A", "B", "H", "R", "x0") if getattr(self, k) is None]
        if missing:
            raise ValueError(f"give the matrices A, B, H, R, x0 (missing {', '.join(missing)}) or a building")
        if (self.q is None) == (self.Q is None):
            raise ValueError("give exactly one of q (Q = q·I) or Q (a d×d matrix)")
        return self


class AgentUpdate(_Request):
    """Any subset of an agent's fields; ``q`` replaces ``Q`` and vice versa."""

    name: Name | None = None
    A: Matrix | None = Field(default=None, description="d×d state matrix")
    B: Matrix | None = Field(default=None, description="d×m input matrix")
    H: Matrix | None = Field(default=None, description="m×m SPD resource matrix: h(u) = uᵀHu, kWh per interval")
    R: Matrix | None = Field(default=None, description="m×m SPD input cost, currency")
    x0: Vector | None = Field(default=None, description="x(0)")
    q: PositiveFloat | None = Field(default=None, description="Q = q·I; above the community's cap it is refused")
    Q: Matrix | None = Field(default=None, description="d×d SPD preference matrix")
    building: BuildingUpdate | None = Field(
        default=None, description="a building agent: a change of its physical description (kept in its history)"
    )

    @model_validator(mode="after")
    def _no_nulls(self) -> AgentUpdate:
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"{name} may not be null")
        if self.q is not None and self.Q is not None:
            raise ValueError("give at most one of q or Q")
        if not self.model_fields_set:
            raise ValueError("nothing to update")
        return self


class AgentChangeRead(BaseModel):
    """One change of an agent's description (a building's physical parameters), oldest first."""

    model_config = ConfigDict(from_attributes=True)

    field: str = Field(description="what changed: building.<field> (e.g. building.cop), q, or name")
    old_value: Any = Field(description="its value before")
    new_value: Any = Field(description="its value after")
    changed_by: str
    changed_at: datetime = Field(description="UTC: windows frozen after it use the new value")


class AgentRead(BaseModel):
    """An agent as stored (matrices derived from its building description when it has one)."""

    id: int
    community_id: int
    name: str
    A: list[list[float]] = Field(description="d×d state matrix")
    B: list[list[float]] = Field(description="d×m input matrix")
    H: list[list[float]] = Field(
        description="m×m resource matrix: h(u) = uᵀHu, the energy use per interval, kWh (a building: calibrated so "
        "that h is the electricity drawn at its operating point)"
    )
    R: list[list[float]] = Field(description="m×m input cost, currency")
    x0: list[float] = Field(description="x(0)")
    q: float | None = Field(description="Q = q·I, or null when Q is a matrix")
    Q: list[list[float]] | None = Field(description="the preference matrix, or null when Q = q·I")
    q_norm: float = Field(description="‖Q‖₂, the quantity the shaping cap bounds")
    forecast_version: int | None = Field(description="the latest forecast's version (the one a clearing uses)")
    building: BuildingSpec | None = Field(
        default=None, description="the physical description the matrices were derived from (building agents)"
    )
    created_at: datetime
    updated_at: datetime


class AgentCreated(AgentRead):
    """A new agent, with its bearer token (shown only in this answer)."""

    token: str = Field(description="shown once: the agent's bearer token")


class TokenIssued(BaseModel):
    """A new bearer token for an agent (the previous one no longer works)."""

    community_id: int
    agent_id: int
    token: str = Field(description="shown once: the agent's new bearer token (stored only as its SHA-256)")


class EnrollmentKeyIssued(BaseModel):
    """A new enrollment key for a community (the previous one no longer works)."""

    community_id: int
    enrollment_key: str = Field(description="shown once: the new key buildings register with")


# --- forecasts -------------------------------------------------------------------------


EnergyUnit = Literal["kWh", "Wh", "kW", "W"]


class ForecastPut(_Request):
    """A new forecast of the agent's PV excess a_i(t): a time series, or (the short form) N values
    for the default window (from the next interval boundary after now).

    Series: ``{"start": "2026-10-25T00:00:00+02:00", "resolution": "PT15M", "values": [...],
    "unit": "kWh"}`` — ``start`` on the community's grid, ``resolution`` the community's; energy
    per interval in kWh or Wh, or average power in kW or W (converted with the resolution).
    Uploads may overlap and extend each other: for each interval the latest one recorded wins.
    """

    supply_kwh: Vector | None = Field(
        default=None, description="the short form: N values, kWh per interval, for the default window"
    )
    start: Timestamp | None = Field(default=None, description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(default=None, description="the series' interval (the community's)")
    values: Vector | None = Field(default=None, description="one value per interval, in unit")
    unit: EnergyUnit = Field(default="kWh", description="kWh or Wh per interval, or kW or W average power")

    @model_validator(mode="after")
    def _one_form(self) -> ForecastPut:
        if (self.supply_kwh is None) == (self.values is None):
            raise ValueError("give either values (with start) or supply_kwh (N values for the default window)")
        if self.values is not None and self.start is None:
            raise ValueError("a series needs its start (ISO 8601 with offset)")
        if self.supply_kwh is not None and (self.start is not None or self.unit != "kWh"):
            raise ValueError("supply_kwh is in kWh over the default window: use values with start and unit")
        return self


class AmbientPut(_Request):
    """A building's ambient-temperature forecast θ_amb(t) as a series (°C), like ``ForecastPut``."""

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(default=None, description="the series' interval (the community's)")
    values: Vector = Field(description="θ_amb(t), °C, one per interval")
    unit: Literal["°C", "degC"] = Field(default="°C", description="degrees Celsius")


class MeteredPut(_Request):
    """A building's metered net energy per interval, as a series like ``ForecastPut``: the energy it
    exported to the community (> 0, the sign of a trade e_i(t)) or drew from it (< 0).

    ``{"start": "2026-10-25T00:00:00+02:00", "resolution": "PT15M", "values": [...], "unit": "kWh"}``
    (or ``text/csv`` with a ``start,<unit>`` header); only intervals that have ended can be metered.
    Uploads may overlap and correct each other: for each interval the latest one recorded wins.
    """

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(default=None, description="the series' interval (the community's)")
    values: Vector = Field(description="one value per interval, in unit; > 0 exported to the community")
    unit: EnergyUnit = Field(default="kWh", description="kWh or Wh per interval, or kW or W average power")


class SeriesRead(BaseModel):
    """One uploaded series (older uploads are kept): where it sits on the grid and when it was recorded."""

    agent_id: int
    version: int = Field(description="1, 2, …: every upload of the agent adds one")
    start: datetime = Field(description="start of its first interval, UTC")
    end: datetime = Field(description="end of its last interval, UTC")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    unit: str = Field(description="the unit it was uploaded in")
    recorded_at: datetime = Field(description="when the service received it (its belief time)")


class ForecastRead(SeriesRead):
    """One PV forecast upload."""

    supply_kwh: list[float] = Field(description="PV excess a_i(t), kWh per interval")


class AmbientRead(SeriesRead):
    """One ambient-temperature upload of a building."""

    ambient_c: list[float] = Field(description="θ_amb(t), °C per interval")


TariffQuantity = Literal["import_price", "export_price", "import_limit_kwh", "export_limit_kwh"]


class TariffPut(_Request):
    """A series of the community's grid connection, like ``ForecastPut``: ``import_price`` or
    ``export_price`` in ``<currency>/kWh`` or ``<currency>/MWh`` (the community's currency), or
    ``import_limit_kwh`` / ``export_limit_kwh`` in kWh or Wh per interval (or kW, W average power).
    Uploads overlap and extend each other: for each interval the latest one recorded wins, else the
    community's constant."""

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(default=None, description="the series' interval (the community's)")
    values: Vector = Field(description="one value per interval, in unit")
    unit: str = Field(
        min_length=1, max_length=10, description="EUR/kWh, EUR/MWh (prices, the community's currency); kWh, Wh, kW, W"
    )


class TariffRead(BaseModel):
    """One upload of a grid connection's series (older uploads are kept)."""

    community_id: int
    quantity: TariffQuantity
    version: int = Field(description="1, 2, …: every tariff upload of the community adds one")
    start: datetime = Field(description="start of its first interval, UTC")
    end: datetime = Field(description="end of its last interval, UTC")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    unit: str = Field(description="the unit it was uploaded in")
    values: list[float] = Field(description="per interval: currency/kWh (prices) or kWh per interval (limits)")
    recorded_at: datetime = Field(description="when the service received it (its belief time)")


class MeteredRead(SeriesRead):
    """One upload of a building's metered net energy."""

    metered_kwh: list[float] = Field(
        description="net energy per interval, kWh; > 0 the building exported to the community (the sign of a trade)"
    )


class StatePut(_Request):
    """A measured state of the agent at a time: ``x`` (d values), or a building's ``indoor_c``."""

    at: Timestamp = Field(description="when it was measured, ISO 8601 with offset")
    x: Vector | None = Field(default=None, description="x_i, d values in the agent's state units")
    indoor_c: FiniteFloat | None = Field(default=None, description="a building's indoor temperature, °C")

    @model_validator(mode="after")
    def _one_form(self) -> StatePut:
        if (self.x is None) == (self.indoor_c is None):
            raise ValueError("give exactly one of x (d values) or indoor_c (a building)")
        return self


class StateRead(BaseModel):
    """A measured state: a clearing whose window starts at T uses the latest one at or before T."""

    model_config = ConfigDict(from_attributes=True)

    agent_id: int
    at: datetime = Field(description="when it was measured, UTC")
    x: list[float] = Field(description="x_i, d values (a building: indoor °C)")
    recorded_at: datetime = Field(description="when the service received it")


# --- clearing --------------------------------------------------------------------------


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
        "firm schedule), previous_run (the state a run that began after the newest measurement predicted) or "
        "registration"
    )
    x0_from: str | None = Field(description="the measurement's time, or the previous run's id")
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
    price: float | None = Field(description="λ̄ of the cost-to-go, currency/kWh (null: stage)")
    from_run: int | None = Field(description="the run whose mean firm price λ̄ is (null: none, λ̄ = 0)")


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
        description="schedules the caller may see (null in the runs list unless include=schedules)",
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


class PriceCurveRead(BaseModel):
    """The community's prices over time: for each interval, the price of the latest run that
    cleared it before the interval began (a committed price never changes afterwards)."""

    community_id: int
    currency: str = Field(description="ISO 4217 code; prices are currency/kWh")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    start: datetime = Field(description="start of the first interval, UTC")
    end: datetime = Field(description="end of the last interval, UTC")
    intervals: list[CurvePoint]


# --- OpenADR 3: the read-only VTN subset (docs/openadr.md) ------------------------------
# Field names are the OpenADR 3.0 specification's (camelCase, ``programID``), as aliases.


class _OpenADR(BaseModel):
    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True)


class OpenADRIntervalPeriod(_OpenADR):
    """OpenADR 3 ``intervalPeriod``: when an interval (or the first of a run of them) starts and how long it lasts."""

    start: datetime = Field(description="start, ISO 8601 with zone (UTC)")
    duration: str | None = Field(default=None, description="ISO 8601 duration, e.g. PT15M: the community's resolution")


class OpenADRValuesMap(_OpenADR):
    """OpenADR 3 ``valuesMap``: a ``PRICE`` payload holds one value, λ*_t in the descriptor's currency per kWh."""

    type: Literal["PRICE"] = Field(description="the payload type")
    values: list[float] = Field(description="[λ*_t], currency/kWh (the payloadDescriptor's currency per KWH)")


class OpenADRInterval(_OpenADR):
    """OpenADR 3 ``interval``: one interval of the community's grid with its firm price."""

    id: int = Field(description="the interval's index t in its run's window (0-based); not a sequence number")
    interval_period: OpenADRIntervalPeriod = Field(alias="intervalPeriod")
    payloads: list[OpenADRValuesMap]


class OpenADRPayloadDescriptor(_OpenADR):
    """OpenADR 3 ``eventPayloadDescriptor``: PRICE values are in ``currency`` per kWh."""

    object_type: Literal["EVENT_PAYLOAD_DESCRIPTOR"] = Field(default="EVENT_PAYLOAD_DESCRIPTOR", alias="objectType")
    payload_type: Literal["PRICE"] = Field(default="PRICE", alias="payloadType")
    units: Literal["KWH"] = Field(default="KWH", description="the price is per kWh")
    currency: str = Field(description="ISO 4217 code of the community")


class OpenADRProgram(_OpenADR):
    """OpenADR 3 ``program``: one community, whose cleared prices are its PRICE events."""

    id: str = Field(description="programID: the community's id")
    created_date_time: datetime = Field(alias="createdDateTime")
    modification_date_time: datetime = Field(alias="modificationDateTime")
    object_type: Literal["PROGRAM"] = Field(default="PROGRAM", alias="objectType")
    program_name: str = Field(alias="programName", description="the community's name")
    program_long_name: str = Field(alias="programLongName")
    program_type: Literal["PRICING_TARIFF"] = Field(default="PRICING_TARIFF", alias="programType")
    interval_period: OpenADRIntervalPeriod = Field(
        alias="intervalPeriod", description="the community's grid: its first interval and its resolution"
    )
    binding_events: bool = Field(
        default=False,
        alias="bindingEvents",
        description="false: an interval's price may still change until the interval begins (then it is firm)",
    )
    payload_descriptors: list[OpenADRPayloadDescriptor] = Field(alias="payloadDescriptors")


class OpenADREvent(_OpenADR):
    """OpenADR 3 ``event``: the intervals whose firm price (the price curve) comes from one clearing run."""

    id: str = Field(description="eventID: the run's id")
    created_date_time: datetime = Field(alias="createdDateTime", description="when the run finished")
    modification_date_time: datetime = Field(
        alias="modificationDateTime", description="when a later run last took over some of its intervals"
    )
    object_type: Literal["EVENT"] = Field(default="EVENT", alias="objectType")
    program_id: str = Field(alias="programID", description="the community's id")
    event_name: str = Field(alias="eventName")
    payload_descriptors: list[OpenADRPayloadDescriptor] = Field(alias="payloadDescriptors")
    interval_period: OpenADRIntervalPeriod = Field(
        alias="intervalPeriod", description="the first interval's start and the resolution"
    )
    intervals: list[OpenADRInterval]


class StatementRow(BaseModel):
    """One member in one interval, settled at the interval's firm price."""

    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    agent_id: int
    name: str
    price: float = Field(description="the firm price λ*_t, currency/kWh")
    trade_kwh: float = Field(description="e_i(t), kWh; > 0 the member sells to the community, < 0 it buys")
    payment: str = Field(
        description="λ*_t · e_i(t), currency, a decimal string at the minor unit; > 0 the community pays the member"
    )
    run_id: int = Field(description="the run whose price and trade these are")


class ImbalanceRow(BaseModel):
    """A member's deviation from its trade in one interval, where a metered value exists, settled at
    the community's imbalance price."""

    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    agent_id: int
    name: str
    metered_kwh: float = Field(description="the metered net energy, kWh; > 0 exported to the community")
    trade_kwh: float = Field(description="the scheduled trade e_i(t), kWh; > 0 sells")
    deviation_kwh: float = Field(description="metered − trade, kWh; < 0 a shortfall, > 0 a surplus")
    side: Literal["shortfall", "surplus"] = Field(description="shortfall (deviation < 0) or surplus (≥ 0)")
    basis: Literal["fixed", "price", "import_price", "export_price"] = Field(
        description="where the price came from: the community's number, the firm price λ*_t, π_t or ρ_t"
    )
    price: float = Field(description="the imbalance price, currency/kWh")
    amount: str = Field(
        description="price × deviation, currency (decimal string, rounded once); > 0 the community pays the member"
    )
    run_id: int = Field(description="the run whose trade (and prices) the deviation is measured against")


class GridRow(BaseModel):
    """The community's exchange with the grid in one interval, as its firm run cleared it, settled at
    that run's tariff (admin)."""

    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    import_kwh: float = Field(description="g_t ≥ 0, kWh imported")
    export_kwh: float = Field(description="y_t ≥ 0, kWh exported")
    import_price: float = Field(description="π_t, currency/kWh")
    export_price: float = Field(description="ρ_t, currency/kWh")
    import_cost: str = Field(description="π_t g_t, currency (decimal string, rounded once): the community pays it")
    export_revenue: str = Field(description="ρ_t y_t, currency (decimal string, rounded once): the community earns it")
    cost: str = Field(description="import_cost − export_revenue, currency; > 0 the community pays the grid")
    run_id: int = Field(description="the run whose exchange and tariff these are")


class StatementTotal(BaseModel):
    """A member's total over the period: the sums of its rows."""

    agent_id: int
    name: str
    trade_kwh: float = Field(description="Σ_t e_i(t), kWh; > 0: sold on balance")
    payment: str = Field(description="Σ_t λ*_t e_i(t), currency (decimal string): exactly the sum of its rows")
    imbalance_kwh: float = Field(description="Σ of its deviations (metered − trade), kWh")
    imbalance: str = Field(description="Σ of its imbalance amounts, currency: exactly the sum of its imbalance rows")
    returned: str = Field(
        default="0", description="Σ of its surplus-return lines, currency: exactly their sum (0 with surplus keep)"
    )
    total: str = Field(description="payment + imbalance + returned, currency; > 0 the community pays the member")


class StatementCommunity(BaseModel):
    """The community's side of a statement (admin): what it pays its members and the grid, and keeps."""

    payments: str = Field(description="Σ of every member's payments, currency; > 0 paid to the members")
    imbalance: str = Field(description="Σ of every member's imbalance amounts, currency; > 0 paid to the members")
    grid_cost: str = Field(description="Σ of the grid lines' cost, currency; > 0 paid to the grid (0 without one)")
    returned: str = Field(
        default="0", description="Σ of every member's surplus-return lines, currency (surplus return_*)"
    )
    return_rounding: str = Field(
        default="0",
        description="Σ over the return lines of |exact share − rounded share|, currency: what rounding each line to "
        "the minor unit moved between members (the interval's lines still sum exactly to its balance)",
    )
    surplus: str = Field(
        default="keep",
        description="the community's surplus rule the statement's lines applied (a final day's: the rule then); "
        "mixed where its days applied different ones",
    )
    balance: str = Field(
        description="what the community keeps: −payments − imbalance − grid_cost − returned (the merchandising "
        "surplus and the imbalance settled; exactly 0 with a return rule); without a grid connection or metering "
        "only the rounding of the rows"
    )


class ReturnRow(BaseModel):
    """A member's share of an interval's community balance, returned to it (surplus return_*)."""

    start: datetime = Field(description="start of the interval, UTC")
    end: datetime = Field(description="end of the interval, UTC")
    agent_id: int
    name: str
    weight: float = Field(description="its share's weight: kWh bought in the interval, or 1 (equally)")
    amount: str = Field(
        description="currency (decimal string): its share of the interval's balance, rounded to the minor unit so that "
        "the interval's shares sum exactly to it (largest remainder); > 0 the community pays the member"
    )
    run_id: int = Field(description="the firm run of the interval")


class StatementRead(BaseModel):
    """What each member is paid or pays over a period, at the firm prices (the price curve), and
    the imbalance of its metered energy against its trades."""

    community_id: int
    currency: str = Field(description="ISO 4217 code; amounts at its minor unit")
    start: datetime = Field(description="UTC")
    end: datetime = Field(description="UTC")
    sign: str = Field(description="the sign convention of trades and amounts")
    unsettled_intervals: int = Field(description="intervals no run cleared before they began (no rows)")
    final_until: datetime = Field(
        description="UTC: every line of an interval that ends at or before it is final — its local day's meter "
        "window closed (the community's settle_after), and it was stored then and is never recomputed (deleting or "
        "editing a building, a new rule or a late meter cannot change it); later lines may still change"
    )
    final_intervals: int = Field(description="the period's intervals that are final")
    unmetered: int = Field(
        description="member-intervals of the period that ended without a metered value (settled at their trade only)"
    )
    rows: list[StatementRow]
    imbalance: list[ImbalanceRow] = Field(description="one per member and interval with a metered value")
    grid: list[GridRow] = Field(description="one per interval cleared with a grid connection (admin; [] for an agent)")
    totals: list[StatementTotal]
    returns: list[ReturnRow] = Field(
        default_factory=list, description="the surplus returned to the members, per interval (surplus return_*)"
    )
    community: StatementCommunity | None = Field(description="the community's totals (admin; null for an agent)")


class ReplayRead(BaseModel):
    """A run re-solved from its snapshot alone, compared with the recorded prices."""

    run_id: int
    snapshot_hash: str
    prices: list[float] = Field(description="λ*_t re-solved, currency/kWh")
    recorded_prices: list[float] = Field(description="λ*_t as recorded, currency/kWh")
    max_abs_difference: float = Field(description="max_t |re-solved − recorded|, currency/kWh")
    same: bool = Field(description="the difference is within 1e-9 relative")


# --- shaping ---------------------------------------------------------------------------


class DeltaMaxRequest(_Request):
    """Compute the shaping cap δ_max: the safe search (the default), the paper's Algorithm 1
    (bisection) or its root finder, or the Theorem 2 / 3 bounds."""

    method: ShapingMethod = Field(
        default=ShapingMethod.SAFE,
        description="bisection (the paper's Algorithm 1), theorem2, theorem3, safe (scan λ̄* from below, then "
        "narrow the first crossing: safe where λ̄* is not monotone), or regula-falsi (Algorithm 1's δ_max to the "
        "same bracket width by a root finder, in a third of the clearings)",
    )
    wait: Annotated[bool, Field(strict=True)] = Field(
        default=True, description="wait for the result (200), or answer 202 with the job's Location"
    )
    apply: Annotated[bool | None, Field(strict=True)] = Field(
        default=None,
        description="make the result the community's cap (default: true for the searches — safe, bisection, "
        "regula-falsi —, false for the theorem2 / theorem3 bounds, which are stored only)",
    )
    steps: Annotated[int | None, Field(strict=True, ge=1)] = Field(
        default=None,
        description="bisection steps (default MICROCLEAR_BISECTION_STEPS; at most MICROCLEAR_MAX_BISECTION_STEPS)",
    )
    scan: Annotated[int | None, Field(strict=True, ge=2, le=10_000)] = Field(
        default=None,
        description="method safe only: the points of (0, d_ϱ] on which λ̄* is scanned from below, a denser check "
        "with more (default 24; at most MICROCLEAR_MAX_SCAN_POINTS)",
    )
    box: Annotated[int | None, Field(strict=True, ge=0, le=10_000)] = Field(
        default=None,
        description="method safe only: random points of the box (0, δ]ⁿ checked besides its 2n coordinate points; "
        "0 checks no box (default 8 with tracking agents, 0 without; at most MICROCLEAR_MAX_BOX_SAMPLES)",
    )
    start: Timestamp | None = Field(
        default=None,
        description="the window to compute δ_max for (as POST /clear takes it): its first interval, ISO 8601 "
        "with offset; default the default window",
    )
    intervals: Annotated[int, Field(strict=True, ge=1, le=10_000)] | None = Field(
        default=None, description="the window's length in intervals (or give end)"
    )
    end: Timestamp | None = Field(default=None, description="the window's end (exclusive), on the grid")
    lookahead: Lookahead | None = Field(
        default=None,
        description="the window's lookahead, as POST /clear takes it (default the community's): δ_max keeps every "
        "price of the window solved, lookahead included, at or below λ†",
    )
    unreachable: Literal["refuse", "exempt"] = Field(
        default="refuse",
        description="where λ† cannot be met even as q → 0 (cause tariff, feeder_limit, tracking or terminal): refuse "
        "(422 threshold-unreachable naming the cause and the first interval) or exempt: cap the rest, the result "
        "listing the exempt intervals with their causes (result.exempt); a recomputed cap does the same",
    )

    @field_validator("scan", "box")
    @classmethod
    def _safe_only(cls, value: int | None, info: ValidationInfo) -> int | None:
        method = info.data.get("method")  # absent when the method itself was invalid
        if value is not None and method is not None and method != ShapingMethod.SAFE:
            raise ValueError(f"{info.field_name} applies to method safe only, not {method}")
        return value

    @model_validator(mode="after")
    def _one_length(self) -> DeltaMaxRequest:
        if self.intervals is not None and self.end is not None:
            raise ValueError("give intervals or end, not both")
        return self


class ShapingRead(BaseModel):
    """A computed δ_max."""

    id: int
    community_id: int
    method: ShapingMethod = Field(description="bisection, theorem2, theorem3, safe or regula-falsi")
    delta_max: float | None = Field(description="δ_max, the cap on q = ‖Q‖₂; null when no cap is needed")
    needed: bool = Field(
        description="false: no cap is needed (the grid's unlimited import at π_t ≤ λ†, or an unbounded "
        "theorem2 / theorem3 bound), see reason"
    )
    unbounded: bool = Field(
        default=False,
        description="the theorem's bound is ∞ (its condition holds for every δ): no finite cap is implied by the "
        "theorem; delta_max is null and no cap applies",
    )
    reason: str | None = Field(description="why no cap is needed, when it is not")
    applied: bool = Field(description="it became the community's cap")
    price_threshold: float = Field(description="λ†, currency/kWh")
    created_at: datetime
    result: ShapingOutcome = Field(
        description="the solver's ShapingResult (bracket, trace, λ̄*, timings, and how δ_max was verified)"
    )


class JobProgress(BaseModel):
    """A running bisection (Algorithm 1): step k of K, the bracket [b_k, d_k] and λ̄*(L_k)."""

    phase: str = Field(description="`bisection` (a δ_max job) or `recomputing cap` (a clearing job whose cap is stale)")
    step: int = Field(description="k, the bisection step just finished (1-based)")
    steps: int = Field(description="K, the number of steps configured (the bisection may stop earlier)")
    bracket: list[float] = Field(description="[b_k, d_k]: δ_max lies in this interval (q units, currency/°C²)")
    delta: float = Field(description="L_k, the δ tried at step k (the midpoint of the previous bracket)")
    lambda_bar: float = Field(description="λ̄*(L_k) = max_t λ*_t with every q_i = L_k, currency/kWh")
    price_threshold: float | None = Field(description="λ†, currency/kWh")
    updated_at: datetime


class JobRead(BaseModel):
    """A unit of solver work (``clear`` or ``delta_max``) and its progress."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    kind: JobKind = Field(description="clear or delta_max")
    status: RunStatus
    community_id: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    result: dict[str, Any] | None = Field(description="clearing_run_id or shaping_result_id once succeeded")
    error: dict[str, Any] | None = Field(description="the problem document of a failed job")
    progress: JobProgress | None = Field(default=None, description="the last recorded step of a bisection, if any")


# --- schedules -------------------------------------------------------------------------


class ScheduleCreate(_Request):
    """A clearing the service fires itself, in the community's local time.

    ``day_ahead``: at ``gate_closure`` (local ``HH:MM``) each day, clear the whole next local day.
    ``rolling``: every ``every``, ``lead`` before each slot, clear ``window`` from the slot.
    """

    kind: Literal["day_ahead", "rolling"]
    gate_closure: str | None = Field(default=None, description="day_ahead: local time of the gate, e.g. 12:00")
    delivery: Literal["next_day"] | None = Field(default=None, description="day_ahead: what is cleared")
    every: Resolution | None = Field(default=None, description="rolling: the slot interval, e.g. PT15M")
    lead: str | None = Field(default=None, description="rolling: how long before a slot it fires, e.g. PT5M")
    window: str | None = Field(default=None, description="rolling: the window cleared from each slot, e.g. PT24H")
    lookahead: Lookahead | None = Field(
        default=None, description="each window's lookahead (default: the community's at each firing): " + LOOKAHEAD
    )

    @model_validator(mode="after")
    def _fields_of_the_kind(self) -> ScheduleCreate:
        own = {"day_ahead": {"gate_closure", "delivery"}, "rolling": {"every", "lead", "window"}}[self.kind]
        needed = {"day_ahead": {"gate_closure"}, "rolling": {"every", "lead", "window"}}[self.kind]
        given = {k for k in ("gate_closure", "delivery", "every", "lead", "window") if getattr(self, k) is not None}
        if given - own:
            raise ValueError(
                f"a {self.kind} schedule takes {', '.join(sorted(own))}, not {', '.join(sorted(given - own))}"
            )
        if needed - given:
            raise ValueError(f"a {self.kind} schedule needs {', '.join(sorted(needed - given))}")
        return self


class ScheduleUpdate(_Request):
    """Pause or resume a schedule (a resumed schedule does not fire the slots it missed)."""

    paused: Annotated[bool, Field(strict=True)]


class ScheduleRead(BaseModel):
    """A schedule of a community."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    kind: str = Field(description="day_ahead or rolling")
    spec: dict[str, Any] = Field(description="its settings, as created")
    paused: bool
    created_by: str
    created_at: datetime
    last_window_start: datetime | None = Field(description="the start of the last window it decided, UTC")


class ScheduleSlotRead(BaseModel):
    """One decision of a schedule: ``fire`` (on time), ``late`` (after a downtime, before the
    window began), ``skip`` (the window had begun) or ``failed`` (the window lacked data)."""

    model_config = ConfigDict(from_attributes=True)

    window_start: datetime = Field(description="UTC")
    window_end: datetime = Field(description="UTC")
    fire_at: datetime = Field(description="when it was due, UTC")
    action: str
    run_id: int | None = Field(description="the clearing it submitted")
    problem: dict[str, Any] | None = Field(description="why a failed slot was not cleared")
    decided_at: datetime


# --- alerts ----------------------------------------------------------------------------

AlertKind = Literal[
    "price_above_threshold",
    "feeder_binding",
    "stale_state",
    "state_contradiction",
    "run_failed",
    "slot_late",
    "slot_skipped",
    "slot_failed",
    "meters_missing",
    "schedule_failed",
]


class AlertRead(BaseModel):
    """Something the coordinator should know (``service.domain.alerts``): ``price_above_threshold``
    (a run priced intervals above λ†; ``data.cause``: tariff, feeder_limit, tracking or supply, and
    ``data.intervals``), ``feeder_binding`` (the import at its limit in more than feeder_alert_share
    of a run's intervals), ``stale_state`` (a run started from measurements older than max_state_age),
    ``state_contradiction`` (a measurement farther than max_state_deviation from the firm schedule),
    ``run_failed`` (``data.problem``), ``slot_late`` / ``slot_skipped`` / ``slot_failed`` (a
    schedule's slot), ``meters_missing`` (a day became final while members that report meters lacked
    some; ``data.day``, ``data.agents``), ``schedule_failed`` (a schedule paused because deciding its
    slots raised; ``data.error``)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    kind: AlertKind
    at: datetime = Field(description="when it concerns: the first interval above λ†, a window's start, UTC")
    detail: str = Field(description="one sentence saying what happened and why")
    data: dict[str, Any] = Field(description="the facts behind it (the kind says which)")
    run_id: int | None = Field(description="the clearing run it is about, if any")
    created_at: datetime
    acknowledged_at: datetime | None = Field(description="when the admin acknowledged it (null: not yet)")
    acknowledged_by: str | None


class WebhookCreate(_Request):
    """An endpoint for the community's new alerts: each is POSTed as JSON with
    ``X-Microclear-Signature: sha256=<HMAC-SHA256 of the body under secret>`` (docs/service.md)."""

    url: Annotated[AnyHttpUrl, UrlConstraints(max_length=2000, allowed_schemes=["http", "https"])] = Field(
        description="where to POST, http:// or https://"
    )
    secret: Annotated[str, Field(min_length=16, max_length=200)] = Field(
        description="the HMAC key, 16 to 200 characters; kept to sign with, never shown again"
    )


class WebhookRead(BaseModel):
    """A registered webhook (its secret is never shown)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    url: str
    created_at: datetime


class DeliveryRead(BaseModel):
    """One alert sent to one webhook: ``pending`` (retried with backoff), ``delivered`` (a 2xx
    answer) or ``failed`` (out of attempts)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    alert_id: int
    webhook_id: int
    status: Literal["pending", "delivered", "failed"]
    attempts: int = Field(description="attempts made so far")
    next_attempt_at: datetime = Field(description="when a pending one is tried next, UTC")
    last_error: str | None = Field(description="why the last attempt failed (an HTTP status, a connection error)")
    delivered_at: datetime | None
    created_at: datetime


# --- dashboard -------------------------------------------------------------------------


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


class Health(BaseModel):
    """Liveness: the service is up and its database answers."""

    status: Literal["ok"]
    database: str = Field(description="the database's kind (sqlite, postgresql), never its URL")
    revision: str | None
    worker: bool
