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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from decimal import Decimal
from fractions import Fraction
from typing import Any, Literal

from sqlalchemy.orm import Session

import service.store.repository as repo
from service.bridge import Snapshot
from service.domain.auth import Principal, can_see_solved, require_member
from service.domain.communities import community_or_404
from service.domain.inputs import iso_utc
from service.domain.money import ZERO, amount, quantum
from service.domain.runs import Firm, firm_runs, period
from service.domain.series import METERED, csv_text, resolve
from service.schemas import (
    GridRow,
    ImbalanceRow,
    ReturnRow,
    StatementCommunity,
    StatementRead,
    StatementRow,
    StatementTotal,
)
from service.store.models import utcnow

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


def split(total: Decimal, weights: list[float], unit: Decimal) -> tuple[list[Decimal], Decimal]:
    """``total`` (a multiple of ``unit``) in shares proportional to ``weights`` (all equal where they
    sum to 0), each a multiple of ``unit`` and summing exactly to ``total`` (largest remainder, ties
    to the first); and Σ |exact share − share|."""
    n = len(weights)
    if n == 0:
        return [], ZERO
    w = [Fraction(x) for x in weights] if sum(weights) > 0 else [Fraction(1)] * n
    units = int(total / unit)
    exact = [Fraction(units) * wi / sum(w) for wi in w]
    shares = [math.floor(e) for e in exact]
    for i in sorted(range(n), key=lambda i: (-(exact[i] - shares[i]), i))[: units - sum(shares)]:
        shares[i] += 1
    moved = sum((abs(e - s) for e, s in zip(exact, shares, strict=True)), Fraction(0))
    return [unit * s for s in shares], unit * Decimal(moved.numerator) / Decimal(moved.denominator)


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

    def total(self, agent_id: int) -> StatementTotal:
        return StatementTotal(
            agent_id=agent_id,
            name=self.name,
            trade_kwh=self.trade_kwh,
            payment=str(self.payment),
            imbalance_kwh=self.imbalance_kwh,
            imbalance=str(self.imbalance),
            returned=str(self.returned),
            total=str(self.payment + self.imbalance + self.returned),
        )


@dataclass
class _Book:
    """The statement being written: its rows and every member's totals (visible or not)."""

    unit: Decimal
    rows: list[StatementRow] = field(default_factory=list)
    imbalance: list[ImbalanceRow] = field(default_factory=list)
    grid: list[GridRow] = field(default_factory=list)
    returns: list[ReturnRow] = field(default_factory=list)
    members: dict[int, _Member] = field(default_factory=dict)
    return_rounding: Decimal = ZERO

    @property
    def zero(self) -> Decimal:
        """0 at the currency's minor unit ("0.00"), where every sum starts."""
        return ZERO.quantize(self.unit)

    def member(self, agent_id: int, name: str) -> _Member:
        zero = self.zero
        return self.members.setdefault(agent_id, _Member(name, payment=zero, imbalance=zero, returned=zero))


def statement(
    session: Session, p: Principal, community_id: int, *, start: datetime, end: datetime, max_intervals: int
) -> StatementRead:
    """The statement over [start, end): per interval and member its trade and payment at the firm
    price, its imbalance where metered, the members' totals and the community's (admin: every
    member and the community; an agent: its own rows and total)."""
    require_member(p, community_id)
    c = community_or_404(session, community_id)
    span = period(c, start, end, max_intervals=max_intervals)
    book = _Book(quantum(c.currency))
    uploads = repo.uploads_overlapping(
        session, community_id, METERED, start=span.first, end=span.at(span.n), as_of=utcnow()
    )
    metered = {
        aid: resolve(us, start=span.first, intervals=span.n, step=span.step).values for aid, us in uploads.items()
    }
    unsettled = 0
    snapshots: dict[int, Snapshot] = {}
    for k, firm in enumerate(firm_runs(session, community_id, span)):
        if firm is None:
            unsettled += 1
            continue
        snap = snapshots.setdefault(firm.run.id, Snapshot.model_validate(firm.run.snapshot))
        t0, t1 = span.at(k), span.at(k + 1)
        g = firm.outcome.grid
        balance = book.zero  # b_t: what this interval leaves the community
        if g is not None:
            j = firm.k
            bought = amount(g.import_price[j], g.import_kwh[j], book.unit)
            sold = amount(g.export_price[j], g.export_kwh[j], book.unit)
            book.grid.append(
                GridRow(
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
            )
            balance -= bought - sold
        interval: list[tuple[int, str, float, bool]] = []  # (agent id, name, trade, visible)
        for pref, result in zip(snap.preferences, firm.outcome.agents, strict=True):
            aid, trade = pref.agent_id, result.trades[firm.k]
            member = book.member(aid, pref.name)
            visible = member.visible = can_see_solved(p, aid, firm.run.created_at)
            payment = amount(firm.price, trade, book.unit)
            member.trade_kwh += trade
            member.payment += payment
            balance -= payment
            interval.append((aid, pref.name, trade, visible))
            if visible:
                book.rows.append(
                    StatementRow(
                        start=t0,
                        end=t1,
                        agent_id=aid,
                        name=pref.name,
                        price=firm.price,
                        trade_kwh=trade,
                        payment=str(payment),
                        run_id=firm.run.id,
                    )
                )
            m = metered.get(aid, [None] * span.n)[k]
            if m is None:
                continue
            deviation = m - trade
            side, basis, price = imbalance_price(c.imbalance_price, firm, deviation)
            charge = amount(price, deviation, book.unit)
            member.imbalance_kwh += deviation
            member.imbalance += charge
            balance -= charge
            if visible:
                book.imbalance.append(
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
            _return(book, c.surplus, balance, interval, t0, t1, firm.run.id)
    payments = sum((m.payment for m in book.members.values()), book.zero)
    imbalance = sum((m.imbalance for m in book.members.values()), book.zero)
    returned = sum((m.returned for m in book.members.values()), book.zero)
    grid_cost = sum((Decimal(r.cost) for r in book.grid), book.zero)
    community = StatementCommunity(
        payments=str(payments),
        imbalance=str(imbalance),
        grid_cost=str(grid_cost),
        returned=str(returned),
        return_rounding=str(book.return_rounding.quantize(book.unit / 100)),
        surplus=c.surplus,
        balance=str(-payments - imbalance - grid_cost - returned),
    )
    admin = p.role == "admin"
    return StatementRead(
        community_id=c.id,
        currency=c.currency,
        start=span.first,
        end=span.at(span.n),
        sign=SIGN,
        unsettled_intervals=unsettled,
        rows=book.rows,
        imbalance=book.imbalance,
        grid=book.grid if admin else [],
        totals=[m.total(aid) for aid, m in sorted(book.members.items()) if m.visible],
        returns=book.returns,
        community=community if admin else None,
    )


def _return(
    book: _Book,
    rule: str,
    balance: Decimal,
    interval: list[tuple[int, str, float, bool]],
    t0: datetime,
    t1: datetime,
    run_id: int,
) -> None:
    """The interval's balance b_t returned to its members by ``rule`` (module docstring)."""
    weights = [max(-trade, 0.0) if rule == "return_by_consumption" else 1.0 for _, _, trade, _ in interval]
    if sum(weights) <= 0.0:
        weights = [1.0] * len(interval)
    shares, moved = split(balance, weights, book.unit)
    book.return_rounding += moved
    for (aid, name, _, visible), weight, share in zip(interval, weights, shares, strict=True):
        book.members[aid].returned += share
        if visible:
            book.returns.append(
                ReturnRow(start=t0, end=t1, agent_id=aid, name=name, weight=weight, amount=str(share), run_id=run_id)
            )


def statement_csv(s: StatementRead) -> str:
    """The statement's lines as CSV, interval by interval: ``start,end,line,agent_id,name,
    price_<CUR>_per_kWh,energy_kWh,amount_<CUR>,run_id`` with ``line`` = ``trade`` (energy: the
    trade) or ``imbalance`` (energy: metered − trade) or ``surplus_return`` (energy: its weight, kWh
    bought or 1), amount > 0: the community pays the member;
    or (admin) ``grid_import`` / ``grid_export`` (energy: g_t / y_t), amount > 0: the community
    receives it (an import's amount is −π_t g_t)."""
    cur = s.currency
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
    ]
    lines: list[tuple[datetime, datetime, int, list[object]]] = []
    for r in s.rows:
        fields = ["trade", r.agent_id, r.name, repr(r.price), repr(r.trade_kwh), r.payment, r.run_id]
        lines.append((r.start, r.end, 0, fields))
    for b in s.imbalance:
        fields = ["imbalance", b.agent_id, b.name, repr(b.price), repr(b.deviation_kwh), b.amount, b.run_id]
        lines.append((b.start, b.end, 1, fields))
    for ret in s.returns:
        fields = ["surplus_return", ret.agent_id, ret.name, "", repr(ret.weight), ret.amount, ret.run_id]
        lines.append((ret.start, ret.end, 2, fields))
    for g in s.grid:  # the community's lines: amount > 0 the community receives it
        bought = [
            "grid_import",
            "",
            "",
            repr(g.import_price),
            repr(g.import_kwh),
            str(-Decimal(g.import_cost)),
            g.run_id,
        ]
        sold = ["grid_export", "", "", repr(g.export_price), repr(g.export_kwh), g.export_revenue, g.run_id]
        lines += [(g.start, g.end, 3, bought), (g.start, g.end, 4, sold)]
    lines.sort(key=lambda x: (x[0], x[2]))  # stable: members in their order within an interval
    return csv_text(header, ([iso_utc(t0), iso_utc(t1), *fields] for t0, t1, _, fields in lines))


__all__ = ["SIGN", "imbalance_price", "split", "statement", "statement_csv"]
