"""Statements: what each member is paid or pays over a period, at the firm prices.

Each interval of the period settles at its firm price — the price of the latest run that
cleared it before it began (:func:`service.domain.runs.firm_runs`, the stitched price curve) —
and each member's trade in that run:

    payment_i(t) = λ*_t · e_i(t)        currency; > 0: the member is paid (it sells, e_i > 0)

with e_i(t) in kWh (> 0 sells, the solver's sign) and λ*_t ≥ 0 in currency/kWh.  Amounts are
``Decimal``: each row is the exact product of the two binary floats, rounded once to the
currency's minor unit (ISO 4217, half to even); totals are the sums of the rows, so the rows
sum exactly to them.  The community's balance Σ_i payment_i(t) is reported, not dropped (the
trades balance, so it is zero up to the rounding of the rows).
"""

from __future__ import annotations

from datetime import datetime
from decimal import ROUND_HALF_EVEN, Decimal

from sqlalchemy.orm import Session

import service.domain.timegrid as timegrid
from service.bridge import Snapshot
from service.domain.auth import Principal, can_see_agent, require_member
from service.domain.communities import community_or_404
from service.domain.inputs import iso_utc
from service.domain.runs import firm_runs, period
from service.domain.series import csv_text
from service.schemas import StatementRead, StatementRow, StatementTotal

SIGN = "payment = price × trade; trade > 0: the member sells (kWh), payment > 0: the member is paid"


def statement(
    session: Session, p: Principal, community_id: int, *, start: datetime, end: datetime, max_intervals: int
) -> StatementRead:
    """The statement over [start, end): per interval and member its trade and payment at the
    firm price, the members' totals and the community's balance (admin: every member; an
    agent: its own rows and total, no community balance)."""
    require_member(p, community_id)
    c = community_or_404(session, community_id)
    span = period(c, start, end, max_intervals=max_intervals)
    unit = Decimal(1).scaleb(-timegrid.minor_unit(c.currency))
    rows: list[StatementRow] = []
    totals: dict[int, tuple[str, Decimal, float]] = {}
    balance, unsettled = Decimal(0), 0
    snapshots: dict[int, Snapshot] = {}
    for k, firm in enumerate(firm_runs(session, community_id, span)):
        if firm is None:
            unsettled += 1
            continue
        snap = snapshots.setdefault(firm.run.id, Snapshot.model_validate(firm.run.snapshot))
        for pref, result in zip(snap.preferences, firm.outcome.agents, strict=True):
            trade = result.trades[firm.k]
            payment = (Decimal(firm.price) * Decimal(trade)).quantize(unit, rounding=ROUND_HALF_EVEN)
            balance += payment
            if not can_see_agent(p, pref.agent_id):
                continue
            rows.append(
                StatementRow(
                    start=span.at(k),
                    end=span.at(k + 1),
                    agent_id=pref.agent_id,
                    name=pref.name,
                    price=firm.price,
                    trade_kwh=trade,
                    payment=str(payment),
                    run_id=firm.run.id,
                )
            )
            name, paid, energy = totals.get(pref.agent_id, (pref.name, Decimal(0), 0.0))
            totals[pref.agent_id] = (name, paid + payment, energy + trade)
    return StatementRead(
        community_id=c.id,
        currency=c.currency,
        start=span.first,
        end=span.at(span.n),
        sign=SIGN,
        unsettled_intervals=unsettled,
        rows=rows,
        totals=[
            StatementTotal(agent_id=aid, name=name, trade_kwh=energy, payment=str(paid))
            for aid, (name, paid, energy) in sorted(totals.items())
        ],
        community_balance=str(balance) if p.role == "admin" else None,
    )


def statement_csv(s: StatementRead) -> str:
    """The statement's rows as CSV (``start,end,agent_id,name,price_<CUR>_per_kWh,trade_kWh,payment_<CUR>,run_id``)."""
    cur = s.currency
    header = ["start", "end", "agent_id", "name", f"price_{cur}_per_kWh", "trade_kWh", f"payment_{cur}", "run_id"]
    return csv_text(
        header,
        (
            [
                iso_utc(r.start),
                iso_utc(r.end),
                r.agent_id,
                r.name,
                repr(r.price),
                repr(r.trade_kwh),
                r.payment,
                r.run_id,
            ]
            for r in s.rows
        ),
    )


__all__ = ["SIGN", "statement", "statement_csv"]
