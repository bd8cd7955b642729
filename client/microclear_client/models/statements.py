"""Statements (the money per member and interval at the firm prices) and replays."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field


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
    base_load_kwh: float | None = Field(
        default=None,
        exclude_if=lambda v: v is None,
        description="the member's base load in this interval, kWh (PUT …/base-load): part of trade_kwh, which is "
        "PV − base load − the flexible use; absent without one",
    )
    base_load_payment: str | None = Field(
        default=None,
        exclude_if=lambda v: v is None,
        description="what the base load cost at the firm price, −λ*_t · base, currency: the part of payment it "
        "accounts for (already in payment, not an extra charge); absent without a base load",
    )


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
    household: str | None = Field(
        default=None, description="the household the agent settles in (its current label); null: a member by itself"
    )


class HouseholdTotal(BaseModel):
    """A household's total over the period: the sums of the totals of its agents this statement shows
    (a building, its battery, its EV, … registered with one ``household`` label)."""

    household: str
    agent_ids: list[int] = Field(description="its agents in this statement, each with its own total and lines")
    trade_kwh: float = Field(description="Σ of its agents' trade_kwh, kWh; > 0: sold on balance")
    payment: str = Field(description="Σ of its agents' payments, currency: exactly the sum of their totals")
    imbalance_kwh: float = Field(description="Σ of its agents' deviations, kWh")
    imbalance: str = Field(description="Σ of its agents' imbalance amounts, currency")
    returned: str = Field(description="Σ of its agents' surplus returns, currency")
    total: str = Field(description="payment + imbalance + returned, currency; > 0 the community pays the household")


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
    timezone: str = Field(description="the community's IANA time zone (the CSV's local_start column)")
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
    households: list[HouseholdTotal] = Field(
        default_factory=list,
        description="one member per household: its agents' totals summed (agents without a household are members "
        "by themselves and appear in totals only)",
    )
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
