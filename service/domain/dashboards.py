"""What users see: plots of a clearing run and the community dashboard's data.

Functions take a Session and the caller's :class:`~service.domain.auth.Principal` and apply the
same visibility as ``GET /clearings/{id}``: the admin sees every agent, an agent sees the
community's prices and its own schedule only.  Times are shown in the community's time
zone unless the caller names another.  Rendering is CPU work: routes call these on a
worker thread (``Caller.read``), never on the event loop.
"""

from __future__ import annotations

import bisect
import itertools
import math
from datetime import date, datetime, timedelta, tzinfo
from zoneinfo import ZoneInfo

from sqlalchemy.orm import Session

import service.domain.alerts as alerts
import service.domain.communities as communities
import service.domain.jobs as jobs
import service.domain.runs as runs
import service.domain.settlement as settlement
import service.domain.uploads as uploads
import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.enums import JobStatus
from microclear_client.models import (
    AlertRead,
    BuildingMoney,
    DashboardAgent,
    DashboardHistory,
    DashboardMoney,
    DashboardRead,
    EvSessionRead,
    GridMoney,
    HistoryDay,
    HistoryMark,
    MoneyPeriod,
    RunRead,
    RunSummary,
    Viewer,
)
from microclear_client.models.agents import AgentKind
from service.bridge import q_norm
from service.domain.auth import Principal, can_see_agent, require_member
from service.problems import ProblemError
from service.store.models import Community, utcnow

#: an agent's device description's key → its kind on the dashboard
KINDS: dict[str, AgentKind] = {"battery": "battery", "heat_pump": "heat_pump", "ev": "ev"}

#: how many recent runs the dashboard lists
RECENT_RUNS = 10
#: the newest open alerts the dashboard shows
DASHBOARD_ALERTS = 20
#: the most local days one history answer covers, and the most alerts it lists
HISTORY_DAYS = 31
HISTORY_ALERTS = 200


def _succeeded(run: RunRead) -> RunRead:
    if run.status != JobStatus.SUCCEEDED or run.intervals is None:
        raise ProblemError(409, "conflict", f"clearing run {run.id} is {run.status}; it has no prices to plot")
    return run


def _community_zone(session: Session, run: RunRead) -> tzinfo:
    """The time zone of the run's community."""
    c = repo.get_community(session, run.community_id)
    return ZoneInfo(c.timezone if c is not None else "UTC")


def _times(run: RunRead, tz: tzinfo) -> list[datetime]:
    assert run.intervals is not None
    return [i.start.astimezone(tz) for i in run.intervals]


def prices_plot(session: Session, p: Principal, run_id: int, fmt: str, tz: str | None = None) -> bytes:
    """λ*_t over the interval start times in ``tz`` (default: the community's time zone) as
    :func:`charts.price_figure` draws it (λ† dashed or noted off the scale, prices above λ† in
    red, binding intervals shaded), and the grid's π_t and ρ_t when the run had a grid connection."""
    import service.domain.charts as charts  # matplotlib on the first plot, not at start-up

    run = _succeeded(runs.read_run(session, p, run_id, schedules=False))
    zone = ZoneInfo(tz) if tz is not None else _community_zone(session, run)  # tz: validated at the API
    assert run.intervals is not None and run.prices is not None
    pi = [i.import_price for i in run.intervals if i.import_price is not None]
    rho = [i.export_price for i in run.intervals if i.export_price is not None]
    grid = len(pi) == len(rho) == len(run.intervals)  # the run had a grid connection
    fig = charts.price_figure(
        run.prices,
        price_threshold=run.price_threshold,
        binding=[i.binding for i in run.intervals],
        times=_times(run, zone),
        title=f"Clearing run {run.id}: price λ*(t)",
        import_price=pi if grid else None,
        export_price=rho if grid else None,
        currency=run.settlement.currency if run.settlement is not None else "currency",
    )
    return charts.render(fig, fmt)


def schedule_plot(session: Session, p: Principal, run_id: int, fmt: str, tz: str | None = None) -> bytes:
    """Each visible agent's energy use h_i(t) and trade e_i(t) (an agent sees only its own),
    over the interval start times in ``tz`` (default: the community's time zone)."""
    import service.domain.charts as charts  # matplotlib on the first plot, not at start-up

    run = _succeeded(runs.read_run(session, p, run_id))
    zone = ZoneInfo(tz) if tz is not None else _community_zone(session, run)  # tz: validated at the API
    data = {a.name: {"h": a.resource_use, "e": a.trades} for a in run.agents or []}
    soc = _states_of_charge(session, run)
    return charts.render(charts.schedule_figure(data, times=_times(run, zone), soc=soc), fmt)


def _states_of_charge(session: Session, run: RunRead) -> dict[str, list[float]]:
    """Each visible battery's and EV's state of charge x_i(t), kWh, at the window's interval edges
    t = 0 … N: a battery's one state; an EV's state is the column of the session plugged in at
    that edge (arrival ≤ edge ≤ departure), NaN while it is away (docs/devices.md, "An EV")."""
    assert run.intervals is not None
    edges = [i.start for i in run.intervals] + [run.intervals[-1].end] if run.intervals else []
    devices = {a.id: a.device for a in repo.list_agents(session, run.community_id) if a.device}
    out: dict[str, list[float]] = {}
    for a in run.agents or []:
        device = devices.get(a.agent_id)
        if device is None or not {"battery", "ev"} & device.keys():
            continue
        if "battery" in device:
            out[a.name] = [x[0] for x in a.states]
            continue
        soc = [math.nan] * len(a.states)
        for s in a.sessions or []:  # the edges in [arrival, departure], found by bisection: one pass over them
            first, last = bisect.bisect_left(edges, s.arrival), bisect.bisect_right(edges, s.departure)
            for t in range(first, min(last, len(soc))):
                soc[t] = a.states[t][s.column]
        out[a.name] = soc
    return out


def payments_plot(session: Session, p: Principal, run_id: int, fmt: str, tz: str | None = None) -> bytes:
    """Each visible building's payment λ*_t e_i(t) per interval and its total (an agent sees only
    its own), over the interval start times in ``tz`` (default: the community's time zone)."""
    import service.domain.charts as charts  # matplotlib on the first plot, not at start-up

    run = _succeeded(runs.read_run(session, p, run_id))
    zone = ZoneInfo(tz) if tz is not None else _community_zone(session, run)  # tz: validated at the API
    assert run.settlement is not None
    data = {a.name: [float(x) for x in a.payments] for a in run.agents or []}
    fig = charts.payments_figure(
        data, times=_times(run, zone), currency=run.settlement.currency, title=f"Clearing run {run.id}: payments"
    )
    return charts.render(fig, fmt)


# --- the dashboard ---------------------------------------------------------------------


def _local_today(c: Community) -> date:
    """The community's current local day, by the process's clock."""
    return utcnow().astimezone(ZoneInfo(c.timezone)).date()


def _today(c: Community) -> tuple[datetime, datetime]:
    """The community's current local day (by the process's clock) widened to whole grid intervals."""
    tz = ZoneInfo(c.timezone)
    start, end = timegrid.local_day(_local_today(c), tz)
    origin, step = c.start_at, timedelta(minutes=c.interval_minutes)
    first, last = timegrid.floor_to_grid(start, origin, step), timegrid.floor_to_grid(end, origin, step)
    return first, last if last == end else last + step


def _last_run_money(run: RunRead, households: dict[int, str]) -> MoneyPeriod:
    assert run.window is not None and run.settlement is not None
    return MoneyPeriod(
        start=run.window.start,
        end=run.window.end,
        run_id=run.id,
        unsettled_intervals=0,
        buildings=[
            BuildingMoney(
                agent_id=a.agent_id,
                name=a.name,
                trade_kwh=sum(a.trades),
                payment=a.payment_total,
                imbalance=None,
                total=a.payment_total,
                household=households.get(a.agent_id),
            )
            for a in run.agents or []
        ],
        grid=None
        if (g := run.settlement.grid) is None
        else GridMoney(import_kwh=g.import_kwh, export_kwh=g.export_kwh, cost=g.cost),
        community_balance=run.settlement.community_balance,
    )


def money_view(session: Session, p: Principal, c: Community, latest: RunRead | None) -> DashboardMoney:
    """Per building its trades and payments in the latest run and in the current local day (at
    the firm prices, with its metered imbalance), and the community's balance (admin)."""
    start, end = _today(c)
    intervals = int((end - start) / timedelta(minutes=c.interval_minutes))
    day = settlement.statement(session, p, c.id, start=start, end=end, max_intervals=intervals)
    return DashboardMoney(
        currency=c.currency,
        last_run=None if latest is None else _last_run_money(latest, repo.households(session, c.id)),
        today=MoneyPeriod(
            start=day.start,
            end=day.end,
            run_id=None,
            unsettled_intervals=day.unsettled_intervals,
            buildings=[
                BuildingMoney(
                    agent_id=t.agent_id,
                    name=t.name,
                    trade_kwh=t.trade_kwh,
                    payment=t.payment,
                    imbalance=t.imbalance,
                    total=t.total,
                    household=t.household,
                )
                for t in day.totals
            ],
            grid=None
            if not day.grid
            else GridMoney(
                import_kwh=sum(r.import_kwh for r in day.grid),
                export_kwh=sum(r.export_kwh for r in day.grid),
                cost=None if day.community is None else day.community.grid_cost,
            ),
            community_balance=None if day.community is None else day.community.balance,
        ),
    )


def _run_summary(run: RunRead) -> RunSummary:
    shared = run.model_dump(include=set(RunSummary.model_fields) - {"failure_detail"})
    return RunSummary(**shared, failure_detail=(run.failure or {}).get("detail"))


def dashboard_data(session: Session, p: Principal, community_id: int) -> DashboardRead:
    """Everything the dashboard shows, as the caller may see it.

    The latest succeeded run (prices, λ†, intervals, visible schedules), the cap δ_max and
    each visible agent's q against it, the forecasts in use, the recent runs with their
    status, the community's unfinished jobs with their progress (admin: every job; an
    agent: clearing jobs only, as ``GET /jobs/{id}`` allows), and the admin's open alerts
    (the newest :data:`DASHBOARD_ALERTS`).
    """
    require_member(p, community_id)
    c = communities.community_or_404(session, community_id)
    recent = runs.list_runs(session, p, community_id, repo.RunQuery(limit=RECENT_RUNS))
    latest = runs.latest_succeeded_run(session, p, community_id)
    forecasts = repo.latest_forecasts(session, community_id)
    members = [a for a in repo.list_agents(session, community_id) if can_see_agent(p, a.id)]
    now = utcnow()
    evs = [a.id for a in members if a.device is not None and "ev" in a.device]
    plugged = repo.current_sessions(session, evs, since=now)
    agents = []
    for a in members:
        f = forecasts.get(a.id)
        norm = q_norm(a.q, a.q_matrix)
        kind: AgentKind = (
            "building" if a.building is not None else KINDS[next(iter(a.device))] if a.device else "matrices"
        )
        agents.append(
            DashboardAgent(
                id=a.id,
                name=a.name,
                q_norm=norm,
                above_shaping_cap=c.cap_delta_max is not None and norm > c.cap_delta_max,
                forecast=uploads.forecast_read(f) if f is not None else None,
                kind=kind,
                sessions=[EvSessionRead.model_validate(s) for s in plugged.get(a.id, [])] if a.id in evs else None,
                household=a.household,
            )
        )
    active = jobs.unfinished_jobs(session, p, community_id)
    open_alerts = (
        alerts.list_alerts(session, p, community_id, repo.AlertQuery(acknowledged=False, limit=DASHBOARD_ALERTS))
        if p.role == "admin"
        else []
    )
    return DashboardRead(
        money=money_view(session, p, c, latest),
        community=communities.community_read(session, c),
        viewer=Viewer(role=p.role, agent_id=p.agent_id),
        latest_run=latest,
        agents=agents,
        runs=[_run_summary(r) for r in recent],
        jobs=active,
        alerts=open_alerts,
    )


def _marks(alert: AlertRead, step: timedelta) -> list[HistoryMark]:
    """The intervals ``alert`` names (``data.intervals``: ISO starts, or objects with a ``start``)."""
    out = []
    for item in alert.data.get("intervals") or []:
        text = item["start"] if isinstance(item, dict) else item
        start = datetime.fromisoformat(str(text))
        cause = alert.data.get("cause")
        out.append(
            HistoryMark(
                start=start,
                end=start + step,
                alert_id=alert.id,
                kind=alert.kind,
                cause=None if cause is None else str(cause),
            )
        )
    return out


def history(
    session: Session, p: Principal, community_id: int, *, first: date | None, last: date | None
) -> DashboardHistory:
    """The dashboard's history over the community's local days ``first`` … ``last`` (default: the
    six days before today, today and tomorrow, whose prices a day-ahead run has set): the firm price
    curve with the λ†, π_t and ρ_t each interval was cleared against (:func:`runs.price_curve`), each
    day's statement in brief (:func:`settlement.statement`, whose lines sum to it), and for the admin
    the alerts whose interval falls in the days with the intervals they name.  At most
    :data:`HISTORY_DAYS` days; the days run from local midnight to local midnight, so a DST day has
    23 or 25 hours."""
    require_member(p, community_id)
    c = communities.community_or_404(session, community_id)
    today = _local_today(c)
    last = last if last is not None else (today + timedelta(days=1) if first is None else first + timedelta(days=7))
    first = first if first is not None else last - timedelta(days=7)
    if last < first:
        raise ProblemError(
            422, "validation", f"to = {last} is before from = {first}: give the days in order", field="to", rule="order"
        )
    if (last - first).days + 1 > HISTORY_DAYS:
        raise ProblemError(
            422,
            "validation",
            f"from = {first} to = {last} is {(last - first).days + 1} days; the history shows at most {HISTORY_DAYS}",
            field="to",
            rule="range",
        )
    step = timedelta(minutes=c.interval_minutes)
    # each day from its local midnight's interval to the next day's: the days partition the range
    # even where a midnight is not on the grid (a zone at +05:30 on an hourly grid)
    tz, origin = ZoneInfo(c.timezone), c.start_at
    bounds = [
        timegrid.floor_to_grid(timegrid.local_day(first + timedelta(days=k), tz)[0], origin, step)
        for k in range((last - first).days + 2)
    ]
    spans = list(itertools.pairwise(bounds))
    start, end = bounds[0], bounds[-1]
    total = int((end - start) / step)
    curve = runs.price_curve(session, p, community_id, start=start, end=end, max_intervals=total)
    days = []
    for k, (a, b) in enumerate(spans):
        n = int((b - a) / step)
        statement = settlement.statement(session, p, community_id, start=a, end=b, max_intervals=n)
        own = next((t for t in statement.totals if t.agent_id == p.agent_id), None) if p.role == "agent" else None
        days.append(
            HistoryDay(
                day=first + timedelta(days=k),
                start=a,
                end=b,
                intervals=n,
                unsettled_intervals=statement.unsettled_intervals,
                final_intervals=statement.final_intervals,
                community=statement.community,
                own=own,
            )
        )
    listed: list[AlertRead] = []
    if p.role == "admin":
        query = repo.AlertQuery(since=start, until=end, limit=HISTORY_ALERTS)
        listed = alerts.list_alerts(session, p, community_id, query)[::-1]  # oldest first
    marks = sorted((m for a in listed for m in _marks(a, step)), key=lambda m: (m.start, m.alert_id))
    return DashboardHistory(
        community_id=c.id,
        timezone=c.timezone,
        currency=c.currency,
        first_day=first,
        last_day=last,
        prices=curve,
        alerts=listed,
        marks=marks,
        days=days,
    )
