"""Statements: what each member is paid or pays over a period, at the firm prices.

Each interval of the period settles at its firm price — the price of the latest run that
cleared it before it began (:func:`service.domain.runs.firm_runs`, the stitched price curve) —
and each member's trade in that run (the sign conventions of :mod:`service.domain.money`):

    payment_i(t) = λ*_t · e_i(t)        currency; > 0 the community pays the member (it sells, e_i > 0)

Where a member uploaded its metered net energy m_i(t) (> 0 exported), its deviation
d_i(t) = m_i(t) − e_i(t) is settled on an imbalance line at the community's imbalance price:

    imbalance_i(t) = p · d_i(t)         p = the shortfall price (d < 0) or the surplus price (d ≥ 0)

(``community.imbalance_price``: a number, the firm price λ*_t, or the grid's π_t / ρ_t; by default
π_t / ρ_t with a grid connection and λ*_t without one).  The community's balance is what it keeps:
−Σ payments − Σ imbalance.

Amounts are ``Decimal``: each row is the exact product of two binary floats, rounded once to the
currency's minor unit (ISO 4217, half to even); totals are the sums of the rows, so the rows sum
exactly to them.

With a grid connection the grid lines' cost counts too.  The community's ``surplus`` rule says
what becomes of each interval's balance b_t = −Σ_i payment_i(t) − Σ_i imbalance_i(t) − grid_cost(t)
(a binding feeder's merchandising surplus g_t(λ*_t − π_t), the imbalance settled, the rows'
rounding): ``keep`` it, or return it to the interval's members as return lines, in proportion to
w_i = what each bought, max(−e_i(t), 0) (``return_by_consumption``; equally where nobody bought) or
w_i = 1 (``return_equally``).  Each share is b_t·w_i/Σw rounded to the minor unit by the largest
remainder, so the interval's lines sum exactly to b_t and the community keeps 0 exactly: members'
payments + imbalance + returns + grid cost = 0, to the cent; the rounding moved between members
is reported (``return_rounding``).

Statements become final: a local day's lines are stored (``settled_day``) once its meter window
closed, ``settle_after`` after the day ended (:func:`settle_due`, from the worker's tick and before
each statement), and read from then on — never recomputed, so deleting or editing a building, a
new imbalance or surplus rule or a late meter (refused: 409) never changes a final day.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import date, datetime, timedelta
from decimal import Decimal
from fractions import Fraction
from typing import Any, Literal
from zoneinfo import ZoneInfo

from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.models import (
    GridRow,
    HouseholdTotal,
    ImbalanceRow,
    ReturnRow,
    StatementCommunity,
    StatementRead,
    StatementRow,
    StatementTotal,
)
from service.bridge import Snapshot
from service.domain import alerts
from service.domain.auth import Principal, can_see_solved, require_member
from service.domain.communities import community_or_404
from service.domain.inputs import iso_utc
from service.domain.money import ZERO, amount, quantum
from service.domain.runs import Firm, Period, firm_runs, period
from service.domain.series import METERED, csv_text, resolve, spreadsheet_text
from service.store.db import SessionFactory, unit_of_work
from service.store.models import Community, SettledDay, utcnow

SIGN = (
    "payment = price × trade, imbalance = imbalance price × (metered − trade); trade and metered > 0: the member "
    "sells (kWh); an amount > 0: the community pays the member"
)

Side = Literal["shortfall", "surplus"]
Basis = Literal["fixed", "price", "import_price", "export_price"]


def imbalance_price(rule: Mapping[str, Any] | None, firm: Firm, deviation: float) -> tuple[Side, Basis, float]:
    """(side, basis, price) of a deviation (metered − trade) in the firm run's interval under the
    community's ``rule``.  None: the default — π_t for a shortfall and ρ_t for a surplus when the
    firm run cleared with a grid connection, the firm price λ*_t without one (and for a rule naming
    the grid's tariff when that run had no grid)."""
    side: Side = "shortfall" if deviation < 0 else "surplus"
    grid = firm.outcome.grid
    chosen = ("import_price" if side == "shortfall" else "export_price") if rule is None else rule[side]
    if isinstance(chosen, int | float):
        return side, "fixed", float(chosen)
    if grid is not None and chosen == "import_price":
        return side, "import_price", grid.import_price[firm.k]
    if grid is not None and chosen == "export_price":
        return side, "export_price", grid.export_price[firm.k]
    return side, "price", firm.price


def split(total: Decimal, weights: list[float], unit: Decimal, *, first: int = 0) -> tuple[list[Decimal], Decimal]:
    """``total`` (a multiple of ``unit``) in shares proportional to ``weights`` (all equal where they
    sum to 0), each a multiple of ``unit`` and summing exactly to ``total`` (largest remainder, ties
    to the member ``first`` and those after it, cyclically); and Σ |exact share − share|."""
    n = len(weights)
    if n == 0:
        return [], ZERO
    w = [Fraction(x) for x in weights] if sum(weights) > 0 else [Fraction(1)] * n
    units = int(total / unit)
    exact = [Fraction(units) * wi / sum(w) for wi in w]
    shares = [math.floor(e) for e in exact]
    for i in sorted(range(n), key=lambda i: (-(exact[i] - shares[i]), (i - first) % n))[: units - sum(shares)]:
        shares[i] += 1
    moved = sum((abs(e - s) for e, s in zip(exact, shares, strict=True)), Fraction(0))
    return [unit * s for s in shares], unit * Decimal(moved.numerator) / Decimal(moved.denominator)


class _Interval(BaseModel):
    """One interval's lines for every member (visible or not), as computed or as stored final."""

    start: datetime
    end: datetime
    run_id: int | None = None
    #: when the firm run was created: who may see a member's lines (``can_see_solved``)
    run_created_at: datetime | None = None
    rows: list[StatementRow] = []
    imbalance: list[ImbalanceRow] = []
    grid: GridRow | None = None
    returns: list[ReturnRow] = []
    #: Σ |exact share − share| of the return lines, currency
    moved: str = "0"
    #: members of the firm run without a metered value for this (ended) interval
    unmetered: list[int] = []
    #: the community's surplus rule these lines applied
    surplus: str = "keep"


@dataclass
class _Member:
    """A member's running totals over the statement."""

    name: str
    trade_kwh: float = 0.0
    payment: Decimal = ZERO
    imbalance_kwh: float = 0.0
    imbalance: Decimal = ZERO
    returned: Decimal = ZERO
    visible: bool = False

    def total(self, agent_id: int, household: str | None) -> StatementTotal:
        return StatementTotal(
            agent_id=agent_id,
            name=self.name,
            trade_kwh=self.trade_kwh,
            payment=str(self.payment),
            imbalance_kwh=self.imbalance_kwh,
            imbalance=str(self.imbalance),
            returned=str(self.returned),
            total=str(self.payment + self.imbalance + self.returned),
            household=household,
        )


def households(totals: list[StatementTotal], zero: Decimal) -> list[HouseholdTotal]:
    """One member per household label: the sums of its agents' totals (exact decimals), by label."""
    groups: dict[str, list[StatementTotal]] = {}
    for s in totals:
        if s.household is not None:
            groups.setdefault(s.household, []).append(s)
    out = []
    for label, members in sorted(groups.items()):
        payment = sum((Decimal(s.payment) for s in members), zero)
        imbalance = sum((Decimal(s.imbalance) for s in members), zero)
        returned = sum((Decimal(s.returned) for s in members), zero)
        out.append(
            HouseholdTotal(
                household=label,
                agent_ids=[s.agent_id for s in members],
                trade_kwh=math.fsum(s.trade_kwh for s in members),
                payment=str(payment),
                imbalance_kwh=math.fsum(s.imbalance_kwh for s in members),
                imbalance=str(imbalance),
                returned=str(returned),
                total=str(payment + imbalance + returned),
            )
        )
    return out


def settle_after(c: Community) -> timedelta:
    """The community's meter window: how long after a local day ends its statement becomes final."""
    return timegrid.parse_duration(c.settle_after, field="settle_after", at_most=timedelta.max)


def final_until(c: Community, now: datetime) -> datetime:
    """The start of the first local day that is not final at ``now``: every day that ended at or
    before ``now − settle_after`` is final (UTC)."""
    return timegrid.final_until(now, settle_after(c), ZoneInfo(c.timezone))


def _intervals(session: Session, c: Community, span: Period, now: datetime) -> list[_Interval]:
    """The lines of every interval of ``span`` for every member, computed from the firm runs, the
    meters recorded by ``now`` and the community's rules as they are now."""
    unit = quantum(c.currency)
    uploads = repo.uploads_overlapping(session, c.id, METERED, start=span.first, end=span.at(span.n), as_of=now)
    metered = {
        aid: resolve(us, start=span.first, intervals=span.n, step=span.step).values for aid, us in uploads.items()
    }
    out: list[_Interval] = []
    snapshots: dict[int, Snapshot] = {}
    for k, firm in enumerate(firm_runs(session, c.id, span)):
        t0, t1 = span.at(k), span.at(k + 1)
        if firm is None:
            out.append(_Interval(start=t0, end=t1))
            continue
        snap = snapshots.get(firm.run.id)
        if snap is None:  # once per run, not per interval (a snapshot holds every agent)
            snap = snapshots[firm.run.id] = Snapshot.model_validate(firm.run.snapshot)
        block = _Interval(start=t0, end=t1, run_id=firm.run.id, run_created_at=firm.run.created_at, surplus=c.surplus)
        g = firm.outcome.grid
        balance = ZERO.quantize(unit)  # b_t: what this interval leaves the community
        if g is not None:
            j = firm.k
            bought = amount(g.import_price[j], g.import_kwh[j], unit)
            sold = amount(g.export_price[j], g.export_kwh[j], unit)
            block.grid = GridRow(
                start=t0,
                end=t1,
                import_kwh=g.import_kwh[j],
                export_kwh=g.export_kwh[j],
                import_price=g.import_price[j],
                export_price=g.export_price[j],
                import_cost=str(bought),
                export_revenue=str(sold),
                cost=str(bought - sold),
                run_id=firm.run.id,
            )
            balance -= bought - sold
        for pref, result, solved in zip(snap.preferences, firm.outcome.agents, snap.inputs.agents, strict=True):
            aid, trade = pref.agent_id, result.trades[firm.k]
            payment = amount(firm.price, trade, unit)
            balance -= payment
            loads = None if solved.forecast is None else solved.forecast.base_load_kwh
            base_kwh = None if loads is None else loads[firm.k]
            block.rows.append(
                StatementRow(
                    start=t0,
                    end=t1,
                    agent_id=aid,
                    name=pref.name,
                    price=firm.price,
                    trade_kwh=trade,
                    payment=str(payment),
                    run_id=firm.run.id,
                    base_load_kwh=base_kwh,
                    base_load_payment=None if base_kwh is None else str(amount(firm.price, -base_kwh, unit)),
                )
            )
            m = metered.get(aid, [None] * span.n)[k]
            if m is None:
                if t1 <= now:
                    block.unmetered.append(aid)
                continue
            deviation = m - trade
            side, basis, price = imbalance_price(c.imbalance_price, firm, deviation)
            charge = amount(price, deviation, unit)
            balance -= charge
            block.imbalance.append(
                ImbalanceRow(
                    start=t0,
                    end=t1,
                    agent_id=aid,
                    name=pref.name,
                    metered_kwh=m,
                    trade_kwh=trade,
                    deviation_kwh=deviation,
                    side=side,
                    basis=basis,
                    price=price,
                    amount=str(charge),
                    run_id=firm.run.id,
                )
            )
        if c.surplus != "keep":
            _return(block, c.surplus, balance, unit, c.start_at)
        out.append(block)
    return out


def _return(block: _Interval, rule: str, balance: Decimal, unit: Decimal, origin: datetime) -> None:
    """The interval's balance b_t returned to its members by ``rule`` (module docstring)."""
    trades = [(r.agent_id, r.name, r.trade_kwh) for r in block.rows]
    weights = [max(-trade, 0.0) if rule == "return_by_consumption" else 1.0 for _, _, trade in trades]
    if sum(weights) <= 0.0:
        weights = [1.0] * len(trades)
    # ties go round the members interval by interval: equal members get the odd cent in turn
    k = int((block.start - origin) / (block.end - block.start))
    shares, moved = split(balance, weights, unit, first=k % max(len(weights), 1))
    block.moved = str(moved)
    for (aid, name, _), weight, share in zip(trades, weights, shares, strict=True):
        block.returns.append(
            ReturnRow(
                start=block.start,
                end=block.end,
                agent_id=aid,
                name=name,
                weight=weight,
                amount=str(share),
                run_id=block.run_id or 0,
            )
        )


def _days(c: Community, first: datetime, last: datetime) -> list[tuple[date, datetime, datetime]]:
    """The community's local days that overlap [first, last): (date, start, end), UTC."""
    tz = ZoneInfo(c.timezone)
    day, out = first.astimezone(tz).date(), list[tuple[date, datetime, datetime]]()
    while True:
        start, end = timegrid.local_day(day, tz)
        if start >= last:
            return out
        if end > first:
            out.append((day, start, end))
        day += timedelta(days=1)


def _day_period(c: Community, start: datetime, end: datetime) -> Period:
    """The grid's intervals that start in [start, end)."""
    step = timedelta(minutes=c.interval_minutes)
    first = timegrid.next_boundary(start - timedelta(microseconds=1), c.start_at, step)
    return Period(first, max(0, -((first - end) // step)), step)


def settle_due(session: Session, c: Community, now: datetime | None = None, *, max_days: int = 400) -> int:
    """Store the lines of every local day of ``c`` that is final at ``now`` and not stored yet, from
    the day of its first firm run (at most ``max_days`` per call, oldest first), and raise a
    ``meters_missing`` alert for each day whose metered members lack meters; the days stored."""
    now = now or utcnow()
    until = final_until(c, now)
    latest = repo.latest_settled_day(session, c.id)
    if latest is not None:
        begin = latest.end_at
    else:
        span = repo.succeeded_runs_span(session, c.id)
        if span is None:
            return 0
        tz = ZoneInfo(c.timezone)
        begin = timegrid.local_day(span[0].astimezone(tz).date(), tz)[0]  # the first run's local day
    if begin >= until:
        return 0
    metering = repo.agents_with_uploads(session, c.id, METERED)
    stored = 0
    for day, start, end in _days(c, begin, until)[:max_days]:
        if start < begin or end > until:
            continue  # a day the last stored one overlaps (a grid off local midnight), or not final
        lines = _intervals(session, c, _day_period(c, start, end), now)
        missing: dict[int, int] = {}
        for i in lines:
            for aid in i.unmetered:
                if aid in metering:
                    missing[aid] = missing.get(aid, 0) + 1
        names = {r.agent_id: r.name for i in lines for r in i.rows}
        try:
            with session.begin_nested():  # another worker may store the same day first: it is final
                repo.add_settled_day(
                    session,
                    SettledDay(
                        community_id=c.id,
                        day=day.isoformat(),
                        start_at=start,
                        end_at=end,
                        lines={"intervals": [i.model_dump(mode="json") for i in lines]},
                        settled_at=now,
                    ),
                )
                if missing:
                    gaps = {a: (names[a], n) for a, n in missing.items()}
                    alerts.meters_missing(session, c.id, day.isoformat(), start, gaps)
        except IntegrityError:
            return stored
        stored += 1
    return stored


def settle_all(factory: SessionFactory, now: datetime | None = None) -> int:
    """:func:`settle_due` for every community, each in its own unit of work (the worker's tick)."""
    with unit_of_work(factory) as session:
        ids = [c.id for c in repo.list_communities(session)]
    stored = 0
    for cid in ids:
        with unit_of_work(factory) as session:
            c = repo.get_community(session, cid)
            if c is not None:
                stored += settle_due(session, c, now)
    return stored


def settle_community(session: Session, p: Principal, community_id: int, now: datetime | None = None) -> int:
    """:func:`settle_due` for a community a caller may read (before its statement is read)."""
    require_member(p, community_id)
    return settle_due(session, community_or_404(session, community_id), now)


def _lines(session: Session, c: Community, span: Period, now: datetime) -> tuple[list[_Interval], int]:
    """The period's lines: stored ones for its final days, computed ones after them (a final day
    not stored yet is computed too); and how many of its intervals are final."""
    until = final_until(c, now)
    stored: dict[datetime, _Interval] = {}
    if span.first < until:
        for day in repo.settled_days(session, c.id, start=span.first, end=min(span.at(span.n), until)):
            for raw in day.lines["intervals"]:
                block = _Interval.model_validate(raw)
                stored[block.start] = block
    k = 0  # the stored days are a prefix of the period (final days are): compute from the first gap
    while k < span.n and span.at(k) in stored:
        k += 1
    live = {i.start: i for i in _intervals(session, c, Period(span.at(k), span.n - k, span.step), now)}
    final = sum(1 for j in range(span.n) if span.at(j + 1) <= until)
    return [stored[t] if (t := span.at(j)) in stored else live[t] for j in range(span.n)], final


def statement(
    session: Session,
    p: Principal,
    community_id: int,
    *,
    start: datetime,
    end: datetime,
    max_intervals: int,
    now: datetime | None = None,
) -> StatementRead:
    """The statement over [start, end): per interval and member its trade and payment at the firm
    price, its imbalance where metered, its surplus return, the members' totals and the community's
    (admin: every member and the community; an agent: its own rows and total).  A final day's lines
    are the ones stored when it became final."""
    require_member(p, community_id)
    c = community_or_404(session, community_id)
    now = now or utcnow()
    span = period(c, start, end, max_intervals=max_intervals)
    unit = quantum(c.currency)
    zero = ZERO.quantize(unit)
    blocks, final = _lines(session, c, span, now)
    members: dict[int, _Member] = {}
    rows: list[StatementRow] = []
    imbalance: list[ImbalanceRow] = []
    returns: list[ReturnRow] = []
    grid: list[GridRow] = []
    moved, unsettled, unmetered = ZERO, 0, 0
    rules = set()
    for block in blocks:
        if block.run_id is None:
            unsettled += 1
            continue
        rules.add(block.surplus)
        assert block.run_created_at is not None
        unmetered += len(block.unmetered)
        moved += Decimal(block.moved)
        if block.grid is not None:
            grid.append(block.grid)

        def seen(aid: int, name: str, created: datetime = block.run_created_at) -> _Member:
            m = members.setdefault(aid, _Member(name, payment=zero, imbalance=zero, returned=zero))
            m.visible = m.visible or can_see_solved(p, aid, created)
            return m

        for r in block.rows:
            m = seen(r.agent_id, r.name)
            m.trade_kwh += r.trade_kwh
            m.payment += Decimal(r.payment)
            if can_see_solved(p, r.agent_id, block.run_created_at):
                rows.append(r)
        for b in block.imbalance:
            m = seen(b.agent_id, b.name)
            m.imbalance_kwh += b.deviation_kwh
            m.imbalance += Decimal(b.amount)
            if can_see_solved(p, b.agent_id, block.run_created_at):
                imbalance.append(b)
        for ret in block.returns:
            m = seen(ret.agent_id, ret.name)
            m.returned += Decimal(ret.amount)
            if can_see_solved(p, ret.agent_id, block.run_created_at):
                returns.append(ret)
    payments = sum((m.payment for m in members.values()), zero)
    imbalanced = sum((m.imbalance for m in members.values()), zero)
    returned = sum((m.returned for m in members.values()), zero)
    grid_cost = sum((Decimal(r.cost) for r in grid), zero)
    community = StatementCommunity(
        payments=str(payments),
        imbalance=str(imbalanced),
        grid_cost=str(grid_cost),
        returned=str(returned),
        return_rounding=str(moved.quantize(unit / 100)),
        surplus=rules.pop() if len(rules) == 1 else ("mixed" if rules else c.surplus),
        balance=str(-payments - imbalanced - grid_cost - returned),
    )
    admin = p.role == "admin"
    label = repo.households(session, c.id)  # each agent's current household (a deleted one's: none)
    totals = [m.total(aid, label.get(aid)) for aid, m in sorted(members.items()) if m.visible]
    return StatementRead(
        community_id=c.id,
        currency=c.currency,
        timezone=c.timezone,
        start=span.first,
        end=span.at(span.n),
        sign=SIGN,
        unsettled_intervals=unsettled,
        final_until=final_until(c, now),
        final_intervals=final,
        unmetered=unmetered,
        rows=rows,
        imbalance=imbalance,
        grid=grid if admin else [],
        totals=totals,
        households=households(totals, zero),
        returns=returns,
        community=community if admin else None,
    )


def statement_csv(s: StatementRead) -> str:
    """The statement's lines as CSV, interval by interval: ``start,end,line,agent_id,name,
    price_<CUR>_per_kWh,energy_kWh,amount_<CUR>,run_id,local_start,household`` with ``line`` = ``trade``
    (energy: the trade) or ``imbalance`` (energy: metered − trade) or ``surplus_return`` (energy: its
    weight, kWh bought or 1); or (admin) ``grid_import`` / ``grid_export`` (energy: g_t / y_t).  One
    sign for every line, as the JSON's: an amount > 0 the community pays the line's party (the
    member; the grid: an import's amount is π_t g_t, its JSON ``import_cost``, an export's −ρ_t y_t),
    so the amounts sum to −balance.  ``local_start`` is the start in the community's time zone with
    its UTC offset (two lines of a DST fold differ by it); ``household`` the agent's.  A name or a
    household that starts like a spreadsheet formula (``=``, ``+``, ``-``, ``@``) is written with a
    leading ``'`` (:func:`~service.domain.series.spreadsheet_text`)."""
    cur = s.currency
    zone = ZoneInfo(s.timezone)
    header = [
        "start",
        "end",
        "line",
        "agent_id",
        "name",
        f"price_{cur}_per_kWh",
        "energy_kWh",
        f"amount_{cur}",
        "run_id",
        "local_start",
        "household",
    ]
    household: dict[object, str] = {s.agent_id: spreadsheet_text(s.household or "") for s in s.totals}
    lines: list[tuple[datetime, datetime, int, list[object]]] = []
    for r in s.rows:
        fields = ["trade", r.agent_id, spreadsheet_text(r.name), repr(r.price), repr(r.trade_kwh), r.payment, r.run_id]
        lines.append((r.start, r.end, 0, fields))
    for b in s.imbalance:
        fields = [
            "imbalance",
            b.agent_id,
            spreadsheet_text(b.name),
            repr(b.price),
            repr(b.deviation_kwh),
            b.amount,
            b.run_id,
        ]
        lines.append((b.start, b.end, 1, fields))
    for ret in s.returns:
        fields = [
            "surplus_return",
            ret.agent_id,
            spreadsheet_text(ret.name),
            "",
            repr(ret.weight),
            ret.amount,
            ret.run_id,
        ]
        lines.append((ret.start, ret.end, 2, fields))
    for g in s.grid:  # the grid's lines: amount > 0 the community pays the grid, as for a member
        bought = ["grid_import", "", "", repr(g.import_price), repr(g.import_kwh), g.import_cost, g.run_id]
        sold = [
            "grid_export",
            "",
            "",
            repr(g.export_price),
            repr(g.export_kwh),
            str(-Decimal(g.export_revenue)),
            g.run_id,
        ]
        lines += [(g.start, g.end, 3, bought), (g.start, g.end, 4, sold)]
    lines.sort(key=lambda x: (x[0], x[2]))  # stable: members in their order within an interval
    return csv_text(
        header,
        (
            [iso_utc(t0), iso_utc(t1), *fields, t0.astimezone(zone).isoformat(), household.get(fields[1], "")]
            for t0, t1, _, fields in lines
        ),
    )


__all__ = [
    "SIGN",
    "final_until",
    "imbalance_price",
    "settle_after",
    "settle_all",
    "settle_community",
    "settle_due",
    "split",
    "statement",
    "statement_csv",
]
