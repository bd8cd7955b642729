"""Communities: their settings (window, grid, imbalance, surplus, lookahead…), changes and cap."""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

import microclear_client.units as timegrid
from microclear_client.enums import ShapingMethod
from microclear_client.models._common import (
    LOOKAHEAD,
    TERMINAL,
    Lookahead,
    Name,
    PositiveFloat,
    Resolution,
    Terminal,
    Timestamp,
    TimeZoneName,
    _Request,
)


def _currency(value: str) -> str:
    return timegrid.check_currency(value)


Currency = Annotated[str, Field(description="ISO 4217 code, e.g. EUR, AUD, USD"), AfterValidator(_currency)]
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
