"""Rows → bridge values: a community's inputs over a window, and its shaping cap, as frozen models;
the window a request names (:func:`clearing_window`, the rule clear and δ_max share).

The only place that reads ORM rows into :mod:`service.bridge` models; both job kinds
freeze their inputs here at submission, so a worker never reads half-changed rows.

For a window of N intervals from T (on the community's grid), as recorded by ``as_of``:

* a_i(t): for each interval the latest PV upload covering it (:func:`service.domain.series.resolve`);
* a building's tracking offset c_i(t) = (1 − a) θ_amb(t) from its ambient uploads, else from
  its registration (one temperature: constant; a list: the intervals it covered);
* x_i(0): the newest information carried to T (:func:`_x0`) — the latest measurement at or
  before T carried forward along the firm schedule of the latest run clearing T if it was taken
  after that run's window began; else the state that run predicted for T; else the latest
  measurement as it is (stale past the community's ``max_state_age``); else the registration's
  x0 — recorded as ``x0_source`` with the measurement's time and age;
* with the community's ``terminal`` ``cost_to_go``, λ̄ = the time-mean of the prices delivered over
  the local day before T (the firm price curve: after a day-ahead run, its delivery), recorded with
  the latest run of them (none: the window's own price; docs/terminal-cost.md).

A window that lacks data for some agent is refused (422 ``missing-forecast``, naming each agent,
the quantity and the first interval without it); nothing is invented.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from pydantic_core import from_json
from sqlalchemy.orm import Session

import service.store.repository as repo
import solver
from microclear_client.enums import ShapingMethod
from service import timegrid
from service.bridge import (
    AgentInput,
    CommunityInput,
    ForecastUsed,
    GridInput,
    JobInputs,
    ShapingCap,
    Tracking,
    heat_pump_tracking,
)
from service.bridge.arrays import decode_agents
from service.bulk import acyclic
from service.domain import solved as solved_runs
from service.domain.series import AMBIENT, BASE_LOAD, PV, hold_last, resolve
from service.domain.solved import Solved, SolvedRun
from service.problems import ProblemError
from service.store.models import Agent, AgentState, ClearingRun, Community, EvSession, Forecast, Tariff, utcnow


def iso_utc(dt: datetime) -> str:
    """An aware datetime as ISO 8601 with ``Z``."""
    return dt.isoformat().replace("+00:00", "Z")


@dataclass(frozen=True)
class Window:
    """``intervals`` intervals of the community's resolution from ``start`` (UTC, on the grid): the
    first ``delivery`` of them are the delivery (firm), the rest the lookahead (advisory)."""

    start: datetime
    intervals: int
    step: timedelta
    #: the delivery's length in intervals (None: the whole window, no lookahead)
    delivery: int | None = None

    @property
    def end(self) -> datetime:
        return self.start + self.intervals * self.step

    @property
    def delivery_intervals(self) -> int:
        return self.intervals if self.delivery is None else self.delivery

    @property
    def delivery_end(self) -> datetime:
        return self.at(self.delivery_intervals)

    def at(self, k: int) -> datetime:
        return self.start + k * self.step


def default_start(community: Community, now: datetime | None = None) -> datetime:
    """The default window's start: the next interval boundary after ``now`` (default: now) on the
    community's grid, or the grid's origin while that is still ahead."""
    now = now or utcnow()
    step = timedelta(minutes=community.interval_minutes)
    return max(community.start_at, timegrid.next_boundary(now, community.start_at, step))


def lookahead_intervals(lookahead: str, interval_minutes: int) -> int:
    """The number of intervals of a ``lookahead`` (canonical ISO 8601, ``PT0S`` none) on a grid of
    ``interval_minutes``; 422 naming ``lookahead`` when it is not a whole number of them."""
    if lookahead == "PT0S":
        return 0
    minutes = timegrid.parse_duration(lookahead, field="lookahead", at_most=timedelta.max).total_seconds() / 60
    if minutes % interval_minutes:
        raise ProblemError(
            422,
            "validation",
            f"lookahead = {lookahead} is not a whole number of the community's intervals (PT{interval_minutes}M)",
            field="lookahead",
            rule="whole-intervals",
        )
    return int(minutes // interval_minutes)


def default_window(community: Community, now: datetime | None = None) -> Window:
    """The community's default window: a delivery of ``horizon`` intervals from
    :func:`default_start`, then the community's ``lookahead``."""
    step = timedelta(minutes=community.interval_minutes)
    extra = lookahead_intervals(community.lookahead, community.interval_minutes)
    return Window(default_start(community, now), community.horizon + extra, step, community.horizon)


def clearing_window(
    c: Community,
    *,
    start: datetime | None = None,
    intervals: int | None = None,
    end: datetime | None = None,
    lookahead: str | None = None,
) -> Window:
    """The window of a clearing: its delivery from ``start`` (default the next interval boundary
    after now, not before the grid's origin) for ``intervals`` (or up to ``end``; default the
    community's horizon), on the community's grid (else 422), solved with ``lookahead`` more
    (default the community's)."""
    origin, step = c.start_at, timedelta(minutes=c.interval_minutes)
    extra = lookahead_intervals(c.lookahead if lookahead is None else lookahead, c.interval_minutes)
    first = default_start(c) if start is None else on_grid(start, origin, step, "start")
    if end is not None:
        last = on_grid(end, origin, step, "end")
        if last <= first:
            raise ProblemError(
                422, "validation", f"end {iso_utc(last)} is not after start {iso_utc(first)}", field="end"
            )
        intervals = int((last - first) / step)
    delivery = intervals or c.horizon
    return Window(first, delivery + extra, step, delivery)


def on_grid(ts: datetime, origin: datetime, step: timedelta, field: str) -> datetime:
    """``ts`` on the grid of ``step`` from ``origin``, else 422 ``off-grid`` naming ``field``."""
    try:
        return timegrid.require_on_grid(ts, origin, step, field=field)
    except timegrid.GridError as exc:
        raise ProblemError(422, "off-grid", str(exc), field=field, rule=exc.rule) from None


def _offset(
    agent: Agent, community: Community, window: Window, ambient: list[float | None]
) -> tuple[list[Any] | None, int | None]:
    """A building's c_i(t) over the window and the first interval without an ambient value."""
    record = agent.building
    assert record is not None
    stored = record["offset"]
    a = float(agent.a_matrix[0][0])
    per_interval = bool(stored) and isinstance(stored[0], list)
    values: list[Any] = []
    for k, theta in enumerate(ambient):
        if theta is not None:
            values.append([(1.0 - a) * theta])
        elif not per_interval:
            values.append(list(stored))
        else:  # the registration's ambient list covers the default window as it was then
            anchor = record.get("offset_start")
            origin = community.start_at if anchor is None else datetime.fromisoformat(anchor)
            j = int((window.at(k) - origin) / window.step)
            if not 0 <= j < len(stored):
                return None, k
            values.append(list(stored[j]))
    if not per_interval and all(t is None for t in ambient):
        return list(stored), None  # one temperature: one offset for every interval
    return values, None


def agent_fields(agent: Agent) -> dict[str, Any]:
    """An agent row under the solver's field names."""
    return {
        "name": agent.name,
        "A": agent.a_matrix,
        "B": agent.b_matrix,
        "H": agent.h_matrix,
        "R": agent.r_matrix,
        "x0": agent.x0,
        "q": agent.q,
        "Q": agent.q_matrix,
    }


def _registered(agent: Agent) -> dict[str, Any]:
    """An agent's fields as registered (its x0, no forecast), as :class:`AgentInput` takes them."""
    record = agent.building
    return {
        "id": agent.id,
        **agent_fields(agent),
        "forecast": None,
        "building": None if record is None else record["building"],
        "device": agent.device,
        "tracking": None if record is None else {"x_ref": record["x_ref"], "offset": record["offset"]},
    }


def agent_input(agent: Agent) -> AgentInput:
    """An agent as registered (its x0, no forecast): the window's values are filled in by freezing."""
    return AgentInput.model_validate(_registered(agent))


class _FirmRuns:
    """The succeeded runs whose window began before T and reaches it (latest window first), each
    read once however many agents ask, and only when asked: a run's snapshot and outcome hold
    every agent (megabytes for a large community), so reading them per agent made a window's
    inputs O(n²) in the community's size, and reading every covering run's made it grow with the
    community's history."""

    def __init__(self, session: Session, community_id: int, *, at: datetime, as_of: datetime) -> None:
        self._session = session
        self._at, self._as_of = at, as_of
        self.runs = list(repo.runs_covering(session, community_id, at=at, as_of=as_of))
        self._read: dict[int, SolvedRun] = {}

    def _of(self, run: ClearingRun) -> SolvedRun:
        """The run's prices and, by agent id, each agent as solved with its schedule (read once:
        kept in this process, where the worker that recorded it may already have put it)."""
        found = self._read.get(run.id)
        if found is not None:
            return found
        key = (repo.database_of(self._session), run.id, run.finished_at)
        found = solved_runs.recall(key)
        if found is None:
            snapshot_text, results_text, blob = repo.run_documents_text(self._session, run.id)
            if results_text is None:
                found = solved_runs.EMPTY
            else:
                with acyclic():
                    snapshot, results = from_json(snapshot_text), from_json(results_text)
                if blob is None:  # stored before 0031: the schedules are in the document
                    schedules = [(r["inputs"], r["states"]) for r in results["agents"]]
                else:
                    arrays = decode_agents(bytes(blob))
                    schedules = [(a.fields["inputs"].copy(), a.fields["states"].copy()) for a in arrays]
                found = solved_runs.solved_run(results["prices"], snapshot["inputs"]["agents"], schedules)
                solved_runs.remember(key, found)
        self._read[run.id] = found
        return found

    def agent(self, run: ClearingRun, agent_id: int) -> Solved | None:
        """The agent as the run solved it, with its schedule there, or None (not in that run)."""
        return self._of(run).agents.get(agent_id)

    def expected_price(self, community: Community) -> tuple[float, int | None]:
        """λ̄ for a cost-to-go terminal: the time-mean of the prices delivered over the local day
        before T — each interval's price that of the latest run finished by ``as_of`` that delivers
        it (its lookahead never does), the firm price curve where runs finish before their intervals
        begin — and the latest of those runs; (0, None) where no run delivers any interval of that
        day (the window then prices its end itself, :func:`solver.window_price`).  After a day-ahead
        run this is that run's delivery; beside an intraday schedule it is what the day's runs
        delivered, not one run's forecast of its own window, which a run ending in storage valued at
        λ̄ would feed back into the next."""
        tz = ZoneInfo(community.timezone)
        day_start = (self._at.astimezone(tz) - timedelta(days=1)).astimezone(UTC)
        step = timedelta(minutes=community.interval_minutes)
        n = int((self._at - day_start) / step)
        winner: list[ClearingRun | None] = [None] * n
        for run in repo.succeeded_runs_overlapping(self._session, community.id, start=day_start, end=self._at):
            if run.finished_at is None or run.finished_at > self._as_of:
                continue
            offset = int((run.window_start - day_start) / step)
            for k in range(max(offset, 0), min(offset + run.firm_intervals, n)):
                winner[k] = run  # runs come oldest finish first: the latest wins
        prices: dict[int, list[float]] = {}  # read once per winning run, never for one superseded
        known: list[float] = []
        for k, held in enumerate(winner):
            if held is None:
                continue
            if held.id not in prices:
                prices[held.id] = _summary_prices(held) or self._of(held).prices
            j = k - int((held.window_start - day_start) / step)
            if j < len(prices[held.id]):  # a run's prices cover its delivery
                known.append(float(prices[held.id][j]))
        if not known:
            return 0.0, None
        latest = max((r for r in winner if r is not None), key=lambda r: (r.finished_at, r.id))
        return float(np.mean(known)), latest.id

    def aligned_prices(self, window: Window) -> list[float] | None:
        """λ⁰ for the window: the latest run covering its start, its prices (delivery and lookahead)
        of the same UTC intervals, its last price held beyond its end (:func:`solver.aligned_prices`);
        None without such a run or a run on another grid."""
        for run in self.runs:
            prices = self._of(run).prices
            if not prices:
                continue
            shift, rest = divmod(window.start - run.window_start, window.step)
            if rest or shift < 0:
                return None
            return [float(v) for v in solver.aligned_prices(prices, int(shift), window.intervals)]
        return None


def _summary_prices(run: ClearingRun) -> list[float] | None:
    """The run's prices from its stored summary (None: a run stored before summaries)."""
    summary = run.summary
    if not summary:
        return None
    prices = summary.get("admin", {}).get("prices")
    return None if prices is None else [float(v) for v in prices]


def carry(agent: Solved, x: Sequence[float], first: int, last: int) -> list[float]:
    """x(last) from x(first) = ``x`` along the run's firm inputs: x(k+1) = A x(k) + B u(k) + c(k)
    for k = first … last − 1 (intervals of the run's window; c(k) the tracking offset, 0 without)."""
    A, B = np.asarray(agent.A, dtype=float), np.asarray(agent.B, dtype=float)
    state = np.asarray(x, dtype=float)
    offset = agent.offset or []
    per_interval = bool(offset) and isinstance(offset[0], list)
    for k in range(first, last):
        state = A @ state + B @ np.asarray(agent.inputs[k], dtype=float)
        if offset:
            state = state + np.asarray(offset[k] if per_interval else offset, dtype=float)
    return [float(v) for v in state]


def _x0(
    agent: Agent,
    measured: AgentState | None,
    community: Community,
    window: Window,
    firm: _FirmRuns,
    max_age: timedelta,
    *,
    solved_of: Callable[[ClearingRun], Solved | None] | None = None,
    registered: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """x_i(0) at the window's start T and where it came from (``AgentInput``'s ``x0_*`` fields): the
    newest information, carried to T.

    Let m be the latest measurement at or before T (``measured``, as recorded by the freeze's
    ``as_of``) and R the latest-window run covering T in which the agent was solved.  Taken after
    R's window began, m is carried from the interval boundary at or before it to T along R's firm
    schedule (``measurement_predicted``; at T itself it is used as it is); taken before, R's own
    prediction for T already started from it (``previous_run``).  With no such run, m is used as
    it is, marked stale when older than ``max_age`` (the community's ``max_state_age``); with no
    measurement either, the registration's x0 (``registered``: what stands in for it).  ``solved_of``
    (default: the agent in the run) gives the state a run solved, an EV's session's own."""
    start, step = window.start, window.step
    for run in firm.runs:
        solved = firm.agent(run, agent.id) if solved_of is None else solved_of(run)
        if solved is None:
            continue
        k_start = int((start - run.window_start) / step)
        if measured is None or measured.at <= run.window_start:
            x0 = [float(v) for v in solved.states[k_start]]
            return {"x0": x0, "x0_source": "previous_run", "x0_from": str(run.id)}
        age = timegrid.format_duration(start - measured.at)
        k_measured = int((timegrid.floor_to_grid(measured.at, community.start_at, step) - run.window_start) / step)
        if k_measured == k_start:  # measured at T
            break
        deviation = np.asarray(measured.x, dtype=float) - np.asarray(solved.states[k_measured], dtype=float)
        return {
            "x0": carry(solved, measured.x, k_measured, k_start),
            "x0_source": "measurement_predicted",
            "x0_from": iso_utc(measured.at),
            "x0_carried_by": str(run.id),
            "x0_age": age,
            "x0_deviation": [float(v) for v in deviation],
        }
    if measured is not None:
        return {
            "x0": list(measured.x),
            "x0_source": "measurement",
            "x0_from": iso_utc(measured.at),
            "x0_age": timegrid.format_duration(start - measured.at),
            "x0_stale": start - measured.at > max_age,
        }
    return registered or {"x0": list(agent.x0), "x0_source": "registration"}


#: how far below the reachable state of charge an unreachable target is set, kWh (docs/service.md, "An EV")
REACH_MARGIN_KWH = 1e-3


def _ev_window(
    agent: Agent,
    rows: Sequence[EvSession],
    measured: AgentState | None,
    community: Community,
    window: Window,
    firm: _FirmRuns,
    max_age: timedelta,
) -> dict[str, Any]:
    """An EV's sessions over the window (``device["sessions"]``, in its interval indices: it charges
    in the intervals wholly inside a session) and x(0), one state of charge per session: its
    ``soc_at_arrival_kwh``, except for a session under way at the window's start T, whose state is
    the newest information since its arrival carried to T (:func:`_x0`; ``session`` when there is
    none: nothing has charged it since)."""
    step, start = window.step, window.start
    sessions: list[dict[str, Any]] = []
    for r in rows:
        first = math.ceil((r.arrival - start) / step)
        last = math.floor((r.departure - start) / step)
        if last <= max(first, 0) or first >= window.intervals:
            continue  # no whole interval of the window inside it
        sessions.append(
            {
                "id": r.id,
                "arrival": first,
                "departure": last,
                "soc_at_arrival_kwh": r.soc_at_arrival_kwh,
                "target_soc_kwh": r.target_soc_kwh,
                "arrival_at": iso_utc(r.arrival),
                "departure_at": iso_utc(r.departure),
            }
        )
    device = {**(agent.device or {}), "sessions": sessions}
    if not sessions:
        return {"device": device, "x0": list(agent.x0), "x0_source": "registration"}
    first_session = sessions[0]
    here = {"x0": [first_session["soc_at_arrival_kwh"]], "x0_source": "session", "x0_from": str(first_session["id"])}
    arrived = datetime.fromisoformat(first_session["arrival_at"])
    if arrived < start:  # under way at T
        since = measured if measured is not None and measured.at >= arrived else None

        def solved_of(run: ClearingRun) -> Solved | None:
            solved = firm.agent(run, agent.id)
            return (
                None
                if solved is None
                else solved.session_state(first_session["arrival_at"], first_session["soc_at_arrival_kwh"])
            )

        here = _x0(agent, since, community, window, firm, max_age, solved_of=solved_of, registered=here)
    x0 = [float(here["x0"][0])] + [float(s["soc_at_arrival_kwh"]) for s in sessions[1:]]
    spec = (agent.device or {})["ev"]
    if first_session["departure"] <= window.intervals:
        # from a state carried or measured below the plan, the target may be out of reach by the
        # departure: the session then charges at full power to what it can reach (1 Wh short of it,
        # so that the bound keeps an interior), and the frozen session records what was asked
        plugged = first_session["departure"] - max(first_session["arrival"], 0)
        hours = plugged * community.interval_minutes / 60.0
        reach = x0[0] + float(spec["charge_efficiency"]) * float(spec["max_charge_kw"]) * hours
        if first_session["target_soc_kwh"] > reach - REACH_MARGIN_KWH:
            sessions[0] = {
                **first_session,
                "target_soc_kwh": max(reach - REACH_MARGIN_KWH, 0.0),
                "target_requested_kwh": first_session["target_soc_kwh"],
            }
    return {**here, "x0": x0, "device": device}


def _complete(
    values: Sequence[float | None], a: Agent, quantity: str, window: Window, missing: list[dict[str, Any]]
) -> bool:
    """``values`` cover the window; else the agent's first gap in ``quantity`` is added to ``missing``."""
    gap = next((k for k, v in enumerate(values) if v is None), None)
    if gap is not None:
        missing.append({"id": a.id, "name": a.name, "quantity": quantity, "first_missing": iso_utc(window.at(gap))})
    return gap is None


def freeze_inputs(
    session: Session, community: Community, window: Window | None = None, *, as_of: datetime | None = None
) -> JobInputs:
    """The community's inputs over ``window`` (default: its default window) as recorded by
    ``as_of`` (default: now); 422 ``missing-forecast`` when an agent lacks data for the window."""
    window = window or default_window(community)
    as_of = as_of or utcnow()
    agents = list(repo.list_agents(session, community.id))
    # hold_last looks back up to a day for the last value before the window
    lead = 0 if community.missing_data == "refuse" else int(timedelta(days=1) / window.step)
    first, n = window.start - lead * window.step, lead + window.intervals
    pv = repo.uploads_overlapping(session, community.id, PV, start=first, end=window.end, as_of=as_of)
    ambient = repo.uploads_overlapping(session, community.id, AMBIENT, start=first, end=window.end, as_of=as_of)
    base = repo.uploads_overlapping(session, community.id, BASE_LOAD, start=first, end=window.end, as_of=as_of)
    with_base = repo.agents_with_uploads(session, community.id, BASE_LOAD, as_of=as_of)

    def over_window(uploads: list[Forecast]) -> tuple[list[float | None], list[int], list[Forecast]]:
        resolved = resolve(uploads, start=first, intervals=n, step=window.step)
        if lead == 0:
            return resolved.values, [], resolved.uploads
        values, filled = hold_last(resolved.values, lead=lead)
        return values, filled, resolved.uploads

    frozen: list[AgentInput] = []
    missing: list[dict[str, Any]] = []
    firm = _FirmRuns(session, community.id, at=window.start, as_of=as_of)
    max_age = timegrid.parse_duration(community.max_state_age, field="max_state_age", at_most=timedelta.max)
    measured = repo.latest_states(session, [a.id for a in agents], at=window.start, as_of=as_of)
    evs = [a.id for a in agents if a.device is not None and "ev" in a.device]
    plugged = repo.sessions_overlapping(session, evs, start=window.start, end=window.end, as_of=as_of)
    for a in agents:
        supply, filled, used = over_window(pv.get(a.id, []))
        gap = next((k for k, v in enumerate(supply) if v is None), None)
        forecast = None
        if gap is not None and a.device is not None and not used:
            pass  # a battery without PV of its own: a_i(t) = 0
        elif gap is not None:
            missing.append({"id": a.id, "name": a.name, "quantity": PV, "first_missing": iso_utc(window.at(gap))})
        else:
            newest = max(used, key=lambda f: f.version)
            forecast = ForecastUsed(
                id=newest.id,
                version=newest.version,
                supply_kwh=[float(v) for v in supply if v is not None],
                created_at=iso_utc(newest.recorded_at),
                uploads=[f.version for f in used],
                filled=filled,
            )
        if forecast is not None and a.id in with_base:
            # once an agent has a base load, every window needs one: a_i(t) = PV_i(t) − base_i(t)
            load, _, load_used = over_window(base.get(a.id, []))
            if _complete(load, a, BASE_LOAD, window, missing):
                loads = [float(v) for v in load if v is not None]
                forecast = forecast.model_copy(
                    update={
                        "supply_kwh": [s - b for s, b in zip(forecast.supply_kwh, loads, strict=True)],
                        "base_load_kwh": loads,
                        "base_load_uploads": [f.version for f in load_used],
                    }
                )
        tracking = None
        device = a.device
        state = None
        if a.device is not None and "ev" in a.device:
            state = _ev_window(a, plugged.get(a.id, []), measured.get(a.id), community, window, firm, max_age)
            device = state.pop("device")
        elif a.device is not None and "heat_pump" in a.device:
            theta, _, _ = over_window(ambient.get(a.id, []))
            if _complete(theta, a, AMBIENT, window, missing):
                temps = [float(v) for v in theta if v is not None]
                device = {**a.device, "ambient_c": temps}
                minutes = community.interval_minutes
                tracking = heat_pump_tracking(a.device["heat_pump"], temps, interval_minutes=minutes)
        elif a.building is not None:
            theta, _, _ = over_window(ambient.get(a.id, []))
            offset, first_gap = _offset(a, community, window, theta)
            if offset is None:
                assert first_gap is not None
                missing.append(
                    {"id": a.id, "name": a.name, "quantity": AMBIENT, "first_missing": iso_utc(window.at(first_gap))}
                )
            else:
                tracking = Tracking(x_ref=a.building["x_ref"], offset=offset)
        update = {
            "forecast": forecast,
            "tracking": tracking,
            "device": device,
            **(state or _x0(a, measured.get(a.id), community, window, firm, max_age)),
        }
        agent = AgentInput.model_validate({**_registered(a), **update})  # validated once
        if state is not None:  # an EV's matrices are its window's, one state per session
            solved = agent.to_solver(interval_minutes=community.interval_minutes, horizon=window.intervals)
            agent = agent.model_copy(
                update={
                    "A": solved.A.tolist(),
                    "B": solved.B.tolist(),
                    "H": solved.H.tolist(),
                    "R": solved.R.tolist(),
                }
            )
        frozen.append(agent)
    if missing:
        names = "; ".join(
            f"'{m['name']}' (id {m['id']}): no {m['quantity']} from {m['first_missing']}" for m in missing
        )
        raise ProblemError(
            422,
            "missing-forecast",
            f"the window {iso_utc(window.start)} – {iso_utc(window.end)} lacks data: {names}; upload it first",
            agents=missing,
        )
    grid = grid_over(session, community, window, as_of=as_of)
    terminal: dict[str, Any] = {"terminal": community.terminal}
    if community.terminal == "cost_to_go":
        price, run_id = firm.expected_price(community)
        # without a run before the window, λ̄ is the window's own mean price, found in the solve process
        terminal.update(
            terminal_price=price if run_id is not None else None,
            terminal_run_id=run_id,
            terminal_source="previous_run" if run_id is not None else "own_window",
        )
    return JobInputs(
        grid=grid,
        community=CommunityInput(
            id=community.id,
            name=community.name,
            horizon=window.intervals,
            price_threshold=community.price_threshold,
            interval_minutes=community.interval_minutes,
            start=iso_utc(window.start),
            currency=community.currency,
            timezone=community.timezone,
            **terminal,
        ),
        agents=frozen,
        as_of=iso_utc(as_of),
        initial_prices=firm.aligned_prices(window),
    )


# --- the grid connection ---------------------------------------------------------------

PRICES = ("import_price", "export_price")
GRID_QUANTITIES = ("import_price", "export_price", "import_limit_kwh", "export_limit_kwh")


def tariff_over(
    c: Community, uploads: Sequence[Tariff], quantity: str, *, start: datetime, intervals: int
) -> tuple[list[float | None], list[Tariff]]:
    """One of the grid connection's quantities per interval: the latest upload covering it, else
    the community's constant (None: neither), and the uploads that contributed."""
    assert c.grid is not None
    got = resolve(uploads, start=start, intervals=intervals, step=timedelta(minutes=c.interval_minutes))
    constant = c.grid.get(quantity)
    return [constant if v is None else v for v in got.values], got.uploads


def first_export_above_import(pi: list[float | None], rho: list[float | None]) -> int | None:
    """The first interval where both prices are known and ρ_t > π_t, else None."""
    for k, (imp, exp) in enumerate(zip(pi, rho, strict=True)):
        if imp is not None and exp is not None and exp > imp:
            return k
    return None


def export_above_import(at: datetime, pi: float | None, rho: float | None) -> ProblemError:
    """422 naming the interval where the export price is above the import price."""
    return ProblemError(
        422,
        "validation",
        f"the grid's export price ρ = {rho:g} is above its import price π = {pi:g} in the interval starting "
        f"{iso_utc(at)}: ρ_t ≤ π_t, else importing to export pays without end",
        field="export_price",
        rule="export_above_import",
        interval=iso_utc(at),
    )


def grid_over(session: Session, c: Community, window: Window, *, as_of: datetime) -> GridInput | None:
    """The grid connection over ``window`` as recorded by ``as_of`` (None without one); 422
    ``missing-tariff`` naming the first interval without a price, 422 where ρ_t > π_t."""
    if c.grid is None:
        return None
    uploads = repo.tariffs_overlapping(session, c.id, start=window.start, end=window.end, as_of=as_of)
    values: dict[str, list[float | None]] = {}
    used: list[Tariff] = []
    for q in GRID_QUANTITIES:
        values[q], contributed = tariff_over(c, uploads.get(q, []), q, start=window.start, intervals=window.intervals)
        used.extend(contributed)
    missing = []
    for q in PRICES:
        gap = next((k for k, v in enumerate(values[q]) if v is None), None)
        if gap is not None:
            missing.append({"quantity": q, "first_missing": iso_utc(window.at(gap))})
    if missing:
        names = "; ".join(f"no {m['quantity']} from {m['first_missing']}" for m in missing)
        raise ProblemError(
            422,
            "missing-tariff",
            f"the window {iso_utc(window.start)} – {iso_utc(window.end)} lacks the grid connection's tariff: "
            f"{names}; upload it (PUT /communities/{c.id}/grid/series/<quantity>) or set a constant",
            tariffs=missing,
        )
    pi, rho = values["import_price"], values["export_price"]
    k = first_export_above_import(pi, rho)
    if k is not None:
        raise export_above_import(window.at(k), pi[k], rho[k])
    return GridInput(
        import_price=[float(v) for v in pi if v is not None],
        export_price=[float(v) for v in rho if v is not None],
        import_limit_kwh=values["import_limit_kwh"],
        export_limit_kwh=values["export_limit_kwh"],
        uploads=sorted(t.id for t in used),
    )


def shaping_cap(community: Community) -> ShapingCap | None:
    """The community's shaping cap δ_max in force, if the admin computed one (``delta_max`` None:
    computed and not needed)."""
    if community.cap_method is None or community.cap_fingerprint is None:
        return None
    return ShapingCap(
        delta_max=community.cap_delta_max,
        method=ShapingMethod(community.cap_method),
        fingerprint=community.cap_fingerprint,
        unreachable="exempt" if community.cap_unreachable == "exempt" else "refuse",
    )


def cap_is_stale(session: Session, community: Community, now: datetime | None = None) -> bool:
    """The inputs δ_max was computed from are not the default window's now: it is recomputed
    before the next clearing (the worker compares the true fingerprints, this is the display).

    Without freezing the community (issue 14, finding 6): stale when a write that can change
    δ_max's inputs happened since they were frozen (``inputs_version``), when they were frozen as of
    an earlier time, or when the default window moved.  A cap from before migration 0009 has no
    count: its inputs are frozen and fingerprinted once more, and count as stale if they cannot be."""
    if community.cap_window_start is not None:
        return (
            community.cap_inputs_version is None
            or community.cap_inputs_version != community.inputs_version
            or community.cap_window_intervals != default_window(community, now).intervals
            or community.cap_window_start != default_start(community, now)
        )
    try:
        return community.cap_fingerprint != freeze_inputs(session, community).fingerprint()
    except ProblemError:
        return True


__all__ = [
    "GRID_QUANTITIES",
    "PRICES",
    "Window",
    "agent_input",
    "cap_is_stale",
    "clearing_window",
    "default_start",
    "default_window",
    "export_above_import",
    "first_export_above_import",
    "freeze_inputs",
    "grid_over",
    "iso_utc",
    "lookahead_intervals",
    "on_grid",
    "shaping_cap",
    "tariff_over",
]
