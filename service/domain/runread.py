"""A clearing run as its readers see it (:class:`~microclear_client.models.RunRead`), from the run's row,
its snapshot and its outcome: plain values in, no session and no ORM, so that the solve process
builds a finished run's summary (:func:`summary_document`) and the API reads the rest.

A run's row is any :class:`RunRow`: the stored :class:`~service.store.models.ClearingRun`, or the
columns a job took of it (:class:`service.domain.compute.RunFrame`).
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any, Protocol

import service.timegrid as timegrid
from microclear_client.models import (
    AgentSchedule,
    CappedAgent,
    IntervalPrice,
    OverThresholdRead,
    RunGridSettlement,
    RunRead,
    RunSettlement,
    RunTerminal,
    RunWindow,
    SessionOutcome,
    ShapingCapApplied,
)
from service.bridge import AgentResult, ClearingOutcome, Snapshot
from service.bulk import acyclic
from service.domain.money import RunMoney, run_money
from service.domain.principal import Principal, can_see_solved


class RunRow(Protocol):
    """The columns of a run's row that :class:`~microclear_client.models.RunRead` reads (``from_attributes``)."""

    @property
    def id(self) -> int: ...
    @property
    def community_id(self) -> int: ...
    @property
    def status(self) -> str: ...
    @property
    def created_at(self) -> datetime: ...
    @property
    def started_at(self) -> datetime | None: ...
    @property
    def finished_at(self) -> datetime | None: ...
    @property
    def snapshot_hash(self) -> str | None: ...
    @property
    def failure(self) -> dict[str, Any] | None: ...
    @property
    def window_start(self) -> datetime: ...
    @property
    def window_end(self) -> datetime: ...
    @property
    def window_intervals(self) -> int: ...
    @property
    def firm_intervals(self) -> int: ...


#: RunRead's fields read from the run's row; the rest of a finished run's summary is stored (:func:`summary_document`)
ROW_FIELDS = ("id", "community_id", "status", "created_at", "started_at", "finished_at", "snapshot_hash", "failure")
#: the principal a member's summary is built for: an agent that sees no other agent's part
MEMBER = Principal(role="agent")
ADMIN = Principal(role="admin")


def summary_document(
    run: RunRow, snap: Snapshot, res: ClearingOutcome, *, money: RunMoney | None = None
) -> dict[str, Any]:
    """A succeeded run's summary (:func:`service.domain.runs.run_read` with ``schedules=False``) without the row's own
    fields (:data:`ROW_FIELDS`), as the admin sees it (``admin``) and as a member does (``member``:
    no admin-only money; its capped agents are the admin's, filtered per reader): computed once
    when the run finishes, so a summary never reads the snapshot or the schedules again."""
    c = snap.inputs.community
    money = run_money(res, c.currency, firm=run.firm_intervals) if money is None else money
    docs = {}
    for name, p in (("admin", ADMIN), ("member", MEMBER)):
        doc = read(run, snap, res, p, schedules=False, money=money)
        docs[name] = doc.model_dump(mode="json", exclude=set(ROW_FIELDS))
    return docs


def read(
    run: RunRow,
    snap: Snapshot,
    res: ClearingOutcome | None,
    principal: Principal,
    *,
    schedules: bool,
    money: RunMoney | None = None,
) -> RunRead:
    """:func:`service.domain.runs.run_read` of ``run`` with its snapshot and outcome (None: not succeeded) read."""
    out = RunRead.model_validate(run)  # status, times, hash, failure: the row's own columns
    c = snap.inputs.community
    start = datetime.fromisoformat(c.start.replace("Z", "+00:00"))
    step = timedelta(minutes=c.interval_minutes)
    firm = run.firm_intervals
    out.window = RunWindow(
        start=run.window_start,
        end=run.window_end,
        interval_count=run.window_intervals,
        resolution=timegrid.format_resolution(step),
        delivery_end=run.window_start + firm * step,
        delivery_intervals=firm,
        lookahead=timegrid.format_duration((run.window_intervals - firm) * step),
    )
    cost_to_go = c.terminal == "cost_to_go"
    source = c.terminal_source or ("previous_run" if c.terminal_run_id is not None else None)
    out.terminal = RunTerminal(
        kind=c.terminal,
        price=c.terminal_price if c.own_window_price else c.solver_terminal_price,
        from_run=c.terminal_run_id if cost_to_go else None,
        source=source if cost_to_go else None,
    )
    if res is None:
        return out
    out.prices = res.prices
    out.max_price = res.max_price
    out.argmax_t = res.argmax_t
    out.price_threshold = res.price_threshold
    out.within_threshold = res.within_threshold
    if res.over_threshold is not None:
        out.over_threshold = [
            OverThresholdRead(t=o.t, start=start + o.t * step, price=o.price, cause=o.cause) for o in res.over_threshold
        ]
    out.welfare = res.welfare
    out.equilibrium = res.equilibrium
    out.kkt = res.kkt
    out.certificate = None if res.certificate is None else res.certificate.model_dump()
    out.solver = res.solver.model_dump()
    with acyclic():
        return succeeded_read(out, snap, run, res, principal, schedules=schedules, money=money)


#: how far below its target an EV's state of charge at departure may be and still meet it, kWh
#: (an interior point's rounding; the target itself is a hard bound of the solve)
MET_TOLERANCE_KWH = 1e-6


def sessions(device: dict[str, Any] | None, states: list[list[float]]) -> list[SessionOutcome] | None:
    """An EV's sessions in the run's window, each with its state of charge at the departure and
    whether that holds the requested target (None for other agents)."""
    if device is None or "ev" not in device:
        return None
    out = []
    for k, s in enumerate(device.get("sessions", [])):
        at = s["departure"] if s["departure"] < len(states) else None
        soc = None if at is None else float(states[at][k])
        asked = float(s.get("target_requested_kwh", s["target_soc_kwh"]))
        out.append(
            SessionOutcome(
                id=s["id"],
                arrival=datetime.fromisoformat(s["arrival_at"]),
                departure=datetime.fromisoformat(s["departure_at"]),
                column=k,
                target_soc_kwh=float(s["target_soc_kwh"]),
                target_requested_kwh=s.get("target_requested_kwh"),
                soc_at_departure_kwh=soc,
                met=None if soc is None else soc >= asked - MET_TOLERANCE_KWH,
            )
        )
    return out


def succeeded_read(
    out: RunRead,
    snap: Snapshot,
    run: RunRow,
    res: ClearingOutcome,
    principal: Principal,
    *,
    schedules: bool,
    money: RunMoney | None,
) -> RunRead:
    """:func:`service.domain.runs.run_read` of a succeeded run: ``out`` with its prices, intervals,
    money and schedules."""
    c = snap.inputs.community
    start = datetime.fromisoformat(c.start.replace("Z", "+00:00"))
    step = timedelta(minutes=c.interval_minutes)
    firm = run.firm_intervals
    money = run_money(res, c.currency, firm=firm) if money is None else money
    admin = principal.role == "admin"
    g = res.grid
    out.intervals = []
    for t, (p, dm, sp, b) in enumerate(zip(res.prices, res.demand_kwh, res.supply_kwh, res.binding, strict=True)):
        interval = IntervalPrice(
            t=t,
            start=start + t * step,
            end=start + (t + 1) * step,
            price=p,
            demand_kwh=dm,
            supply_kwh=sp,
            binding=b,
            advisory=t >= firm,
        )
        if admin:
            interval.community_balance = str(money.balance(t))
        if g is not None:
            interval.import_kwh, interval.export_kwh = g.import_kwh[t], g.export_kwh[t]
            interval.import_price, interval.export_price = g.import_price[t], g.export_price[t]
            if admin:
                interval.grid_cost = str(money.grid_cost(t))
                interval.merchandising_surplus = g.merchandising_surplus[t]
        out.intervals.append(interval)
    out.settlement = RunSettlement(
        currency=c.currency,
        members_total=str(money.members_total) if admin else None,
        grid=None
        if g is None
        else RunGridSettlement(
            import_kwh=sum(g.import_kwh[:firm]),
            export_kwh=sum(g.export_kwh[:firm]),
            cost=str(money.grid_cost_total) if admin else None,
            merchandising_surplus=sum(g.merchandising_surplus[:firm]) if admin else None,
            method=g.method,
        ),
        community_balance=str(money.balance_total) if admin else None,
    )
    seen = []
    solved = zip(snap.preferences, snap.inputs.agents, res.agents, strict=True) if schedules else ()
    for i, (pref, agent, r) in enumerate(solved):
        if can_see_solved(principal, pref.agent_id, run.created_at):
            # every field comes from validated models (the stored outcome and snapshot): built as
            # they are, not validated a second time (a large run's schedules are megabytes)
            seen.append(
                AgentSchedule.model_construct(
                    agent_id=pref.agent_id,
                    name=pref.name,
                    q_norm_submitted=pref.q_norm_submitted,
                    q_norm_solved=pref.q_norm_solved,
                    capped_by_shaping=pref.capped_by_shaping,
                    x0_source=agent.x0_source,
                    x0_from=agent.x0_from,
                    x0_carried_by=agent.x0_carried_by,
                    x0_age=agent.x0_age,
                    x0_stale=agent.x0_stale,
                    x0_deviation=agent.x0_deviation,
                    filled_intervals=agent.forecast.filled if agent.forecast else [],
                    payments=[str(x) for x in money.payments(i)],
                    payment_total=str(money.agent_total(i)),
                    sessions=sessions(agent.device, r.states),
                    **{name: getattr(r, name) for name in AgentResult.model_fields},
                )
            )
    out.agents = seen if schedules else None
    cap = snap.shaping_cap
    if cap is not None:
        out.shaping_cap = ShapingCapApplied(
            delta_max=cap.delta_max,
            needed=cap.delta_max is not None,
            method=cap.method,
            recomputed=cap.recomputed,
            # the worker recomputes a cap whose inputs (window included) are not this run's
            computed_for=None if cap.is_stale_for(snap.inputs) else out.window,
            fingerprint=cap.fingerprint,
            capped_agents=[
                CappedAgent(
                    agent_id=s.agent_id,
                    name=s.name,
                    q_norm_submitted=s.q_norm_submitted,
                    q_norm_solved=s.q_norm_solved,
                )
                for s in snap.preferences
                if s.capped_by_shaping and can_see_solved(principal, s.agent_id, run.created_at)
            ],
        )
    return out


__all__ = [
    "ADMIN",
    "MEMBER",
    "MET_TOLERANCE_KWH",
    "ROW_FIELDS",
    "RunRow",
    "read",
    "sessions",
    "succeeded_read",
    "summary_document",
]
