"""The service layer for an agent's uploads: PV forecasts, ambient temperatures, metered energy
(series on the community's grid, JSON or CSV) and measured states.

Functions take a Session and the caller's :class:`~service.domain.auth.Principal`, check
authorization, validate against the solver's rules, write through the repository (flush
only) and return response schemas.  The caller's unit of work commits.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from typing import Any, TypeVar
from zoneinfo import ZoneInfo

from pydantic import BaseModel, ValidationError
from sqlalchemy.orm import Session

import service.domain.series as series
import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.models import (
    AmbientPut,
    AmbientRead,
    BaseLoadPut,
    BaseLoadRead,
    EvSessionRead,
    EvSessionsPut,
    EvSessionsRead,
    ForecastPut,
    ForecastRead,
    MeteredPut,
    MeteredRead,
    StatePut,
    StateRead,
)
from service.config import Settings
from service.domain.agents import agent_or_404
from service.domain.auth import Principal, require_self
from service.domain.communities import community_or_404
from service.domain.inputs import default_start, iso_utc
from service.problems import ProblemError, limit_exceeded
from service.store.models import Agent, Community, Forecast, utcnow

M = TypeVar("M", bound=BaseModel)


def _energy_on_grid(
    c: Community, *, start: datetime, resolution: str | None, values: list[float], unit: str
) -> tuple[datetime, list[float], dict[str, Any] | None]:
    """An energy series (kWh, Wh, or average kW, W) as kWh per interval of the community's grid: its
    start in UTC, the values, and how an upload at another resolution was converted (None: it was not)."""
    start_at, own = series.check_series(c, start=start, resolution=resolution, convertible=True)
    step = timedelta(minutes=c.interval_minutes)
    on_grid, conversion = series.to_grid(values, kind=series.kind_of(unit), own=own, step=step)
    return start_at, series.to_kwh(on_grid, unit, step), conversion


def _store_energy(
    session: Session,
    a: Agent,
    c: Community,
    values: list[float],
    start: datetime,
    quantity: str,
    unit: str,
    conversion: dict[str, Any] | None,
    *,
    what: str,
    limits: Settings | None,
) -> Forecast:
    """A new upload of kWh per interval on the grid, within a building's physical range (422 naming
    ``what``) and the agent's series budget."""
    series.require_within(values, series.MAX_BUILDING_KWH, what=what, unit="kWh")
    require_series_room(session, a, values, limits)
    return repo.add_forecast(
        session,
        a.id,
        values,
        start_at=start,
        resolution_minutes=c.interval_minutes,
        quantity=quantity,
        unit=unit,
        conversion=conversion,
    )


def series_read(f: Forecast) -> ForecastRead | AmbientRead | MeteredRead | BaseLoadRead:
    """An upload as its Read model (PV in kWh, ambient in °C)."""
    common = {
        "agent_id": f.agent_id,
        "version": f.version,
        "start": f.start_at,
        "end": f.end_at,
        "resolution": timegrid.format_resolution(timedelta(minutes=f.resolution_minutes)),
        "unit": f.unit,
        "recorded_at": f.recorded_at,
        "converted_from": f.conversion,
    }
    if f.quantity == series.AMBIENT:
        return AmbientRead(**common, ambient_c=f.supply_kwh)
    if f.quantity == series.METERED:
        return MeteredRead(**common, metered_kwh=f.supply_kwh)
    if f.quantity == series.BASE_LOAD:
        return BaseLoadRead(**common, base_load_kwh=f.supply_kwh)
    return ForecastRead(**common, supply_kwh=f.supply_kwh)


def forecast_read(f: Forecast) -> ForecastRead:
    out = series_read(f)
    assert isinstance(out, ForecastRead)
    return out


def _from_csv(c: Community, model: type[M], raw: bytes, quantity: str) -> M:
    data = series.parse_csv(raw, quantity=quantity, step=timedelta(minutes=c.interval_minutes), own_step=True)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise series.validation_problem(exc) from None


def require_series_room(session: Session, a: Agent, values: list[float], limits: Settings | None) -> None:
    """422 ``limit-exceeded`` when one more upload of ``values`` would take the agent's stored series
    past ``max_series_versions_per_agent`` uploads or ``max_series_bytes_per_agent`` bytes."""
    if limits is None:
        return
    count, size = repo.series_usage(session, a.id)
    if count + 1 > limits.max_series_versions_per_agent:
        raise limit_exceeded(
            "max_series_versions_per_agent",
            count + 1,
            limits.max_series_versions_per_agent,
            f"agent '{a.name}''s stored series uploads with this one",
            field="values",
        )
    size += len(json.dumps(values))
    if size > limits.max_series_bytes_per_agent:
        raise limit_exceeded(
            "max_series_bytes_per_agent",
            size,
            limits.max_series_bytes_per_agent,
            f"the bytes of agent '{a.name}''s stored series with this upload",
            field="values",
        )


def put_forecast(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: ForecastPut | bytes,
    *,
    limits: Settings | None = None,
) -> ForecastRead:
    """A new PV upload: a series on the grid (JSON, or ``text/csv`` bytes; converted to kWh per
    interval), or N values for the default window (the short form)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if isinstance(body, bytes):
        body = _from_csv(c, ForecastPut, body, series.PV)
    if body.supply_kwh is not None:
        n = len(body.supply_kwh)
        if n != c.horizon:
            raise ProblemError(
                422,
                "invalid-market",
                f"agent '{a.name}': supply_kwh must have N = {c.horizon} values (one per interval of the "
                f"default window, from {iso_utc(default_start(c))}), got {n}; or upload a series with start "
                "and values",
                rule="length",
                field="supply_kwh",
                agent=a.name,
            )
        start, values, unit, conversion = default_start(c), list(body.supply_kwh), "kWh", None
    else:
        assert body.start is not None and body.values is not None
        start, values, conversion = _energy_on_grid(
            c, start=body.start, resolution=body.resolution, values=body.values, unit=body.unit
        )
        unit = body.unit
    field = "supply_kwh" if body.supply_kwh is not None else "values"
    series.require_within(values, series.MAX_BUILDING_KWH, what="a building's PV per interval", unit="kWh", field=field)
    require_series_room(session, a, values, limits)
    f = repo.add_forecast(
        session, a.id, values, start_at=start, resolution_minutes=c.interval_minutes, unit=unit, conversion=conversion
    )
    return forecast_read(f)


def put_ambient(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: AmbientPut | bytes,
    *,
    limits: Settings | None = None,
) -> AmbientRead:
    """A building's ambient-temperature forecast θ_amb(t), °C, as a series on the grid (JSON or CSV)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if isinstance(body, bytes):
        body = _from_csv(c, AmbientPut, body, series.AMBIENT)
    if a.building is None and (a.device is None or "heat_pump" not in a.device):
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' was registered with matrices: an ambient temperature applies to buildings and "
            "heat pumps",
            field="agent",
        )
    start, own = series.check_series(c, start=body.start, resolution=body.resolution, convertible=True)
    series.require_within(body.values, series.MAX_AMBIENT_C, what="an ambient temperature", unit="°C")
    step = timedelta(minutes=c.interval_minutes)
    values, conversion = series.to_grid(body.values, kind="level", own=own, step=step)
    require_series_room(session, a, values, limits)
    f = repo.add_forecast(
        session,
        a.id,
        values,
        start_at=start,
        resolution_minutes=c.interval_minutes,
        quantity=series.AMBIENT,
        unit="°C",
        conversion=conversion,
    )
    out = series_read(f)
    assert isinstance(out, AmbientRead)
    return out


def put_metered(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: MeteredPut | bytes,
    *,
    limits: Settings | None = None,
) -> MeteredRead:
    """A building's metered net energy (> 0 exported), a series on the grid (JSON or CSV; converted
    to kWh per interval) of intervals that have ended by now."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if isinstance(body, bytes):
        body = _from_csv(c, MeteredPut, body, series.METERED)
    start, values, conversion = _energy_on_grid(
        c, start=body.start, resolution=body.resolution, values=body.values, unit=body.unit
    )
    step = timedelta(minutes=c.interval_minutes)
    now = utcnow()
    if start + step * len(values) > now:
        first = max(0, (now - start) // step)  # interval k ends at start + (k + 1)·step
        raise ProblemError(
            422,
            "validation",
            f"values[{first}]: the interval starting {(start + first * step).isoformat()} has not ended "
            f"(now {now.isoformat()}); only intervals that have ended can be metered",
            field=f"values[{first}]",
            rule="not-ended",
        )
    settle = timegrid.parse_duration(c.settle_after, field="settle_after", at_most=timedelta.max)
    closed = timegrid.final_until(now, settle, ZoneInfo(c.timezone))
    if start < closed:
        raise ProblemError(
            409,
            "conflict",
            f"the interval starting {start.isoformat()} is final: its day's meter window closed (settle_after = "
            f"{c.settle_after} after the day ended; every interval before {closed.isoformat()} is final), and its "
            "statement is stored as it was",
            field="start",
            rule="meter-window-closed",
        )
    what = "a building's metered energy per interval"
    f = _store_energy(session, a, c, values, start, series.METERED, body.unit, conversion, what=what, limits=limits)
    out = series_read(f)
    assert isinstance(out, MeteredRead)
    return out


def put_base_load(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: BaseLoadPut | bytes,
    *,
    limits: Settings | None = None,
) -> BaseLoadRead:
    """An agent's base load, energy per interval ≥ 0 (JSON or CSV, converted to kWh on the grid),
    taken from its PV in every window it covers (:func:`service.domain.inputs.freeze_inputs`)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if a.device is not None:
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' is a device: its electricity is its schedule; upload the household's base load "
            "on the agent whose PV it shares",
            field="agent",
        )
    if isinstance(body, bytes):
        body = _from_csv(c, BaseLoadPut, body, series.BASE_LOAD)
    negative = next((k for k, v in enumerate(body.values) if v < 0), None)
    if negative is not None:
        raise ProblemError(
            422,
            "validation",
            f"values[{negative}] = {body.values[negative]:g} {body.unit}: a base load is ≥ 0 (PV is its own upload)",
            field=f"values[{negative}]",
            rule="range",
        )
    start, values, conversion = _energy_on_grid(
        c, start=body.start, resolution=body.resolution, values=body.values, unit=body.unit
    )
    what = "a base load per interval"
    f = _store_energy(session, a, c, values, start, series.BASE_LOAD, body.unit, conversion, what=what, limits=limits)
    out = series_read(f)
    assert isinstance(out, BaseLoadRead)
    return out


def list_base_load(session: Session, p: Principal, community_id: int, agent_id: int) -> list[BaseLoadRead]:
    """Every base-load upload of an agent, oldest first (itself or admin)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    reads = [series_read(f) for f in repo.list_forecasts(session, a.id, series.BASE_LOAD)]
    return [r for r in reads if isinstance(r, BaseLoadRead)]


def list_metered(session: Session, p: Principal, community_id: int, agent_id: int) -> list[MeteredRead]:
    """Every metered upload of an agent, oldest first (itself or admin)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    reads = [series_read(f) for f in repo.list_forecasts(session, a.id, series.METERED)]
    return [r for r in reads if isinstance(r, MeteredRead)]


def get_forecast(session: Session, p: Principal, community_id: int, agent_id: int) -> ForecastRead:
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    f = repo.latest_forecast(session, a.id)
    if f is None:
        raise ProblemError(404, "not-found", f"agent {agent_id} has no forecast yet", resource="forecast")
    return forecast_read(f)


def list_forecasts(session: Session, p: Principal, community_id: int, agent_id: int) -> list[ForecastRead]:
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    return [forecast_read(f) for f in repo.list_forecasts(session, a.id)]


def list_ambient(session: Session, p: Principal, community_id: int, agent_id: int) -> list[AmbientRead]:
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    reads = [series_read(f) for f in repo.list_forecasts(session, a.id, series.AMBIENT)]
    return [r for r in reads if isinstance(r, AmbientRead)]


def put_state(session: Session, p: Principal, community_id: int, agent_id: int, body: StatePut) -> StateRead:
    """A measured state x_i at a time (a building: its indoor temperature); d values, finite."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    d = len(a.x0)
    if body.soc_kwh is not None:
        if a.device is None or not ({"battery", "ev"} & set(a.device)):
            raise ProblemError(
                422,
                "validation",
                f"agent '{a.name}' is not a battery or an EV: give x ({d} values)",
                field="soc_kwh",
            )
        spec = a.device.get("battery") or a.device["ev"]
        if body.soc_kwh > float(spec["capacity_kwh"]):
            raise ProblemError(
                422,
                "validation",
                f"agent '{a.name}': soc_kwh {body.soc_kwh:g} exceeds its capacity_kwh {float(spec['capacity_kwh']):g}",
                field="soc_kwh",
                rule="range",
            )
        x = [float(body.soc_kwh)]
    elif body.indoor_c is not None:
        if a.building is None and (a.device is None or "heat_pump" not in a.device):
            raise ProblemError(
                422,
                "validation",
                f"agent '{a.name}' is not a building or a heat pump: give x ({d} values)",
                field="indoor_c",
            )
        x = [float(body.indoor_c)]
    else:
        assert body.x is not None
        x = [float(v) for v in body.x]
        if len(x) != d:
            raise ProblemError(
                422, "validation", f"agent '{a.name}': x must have d = {d} values, got {len(x)}", field="x"
            )
    if body.soc_kwh is not None:
        pass  # within [0, capacity], checked above
    elif body.indoor_c is not None:
        what = "an indoor temperature"
        series.require_within(x, series.MAX_AMBIENT_C, what=what, unit="°C", field="indoor_c")
    else:
        series.require_within(x, series.MAX_STATE, what="a state component", unit="(the state's units)", field="x")
    return StateRead.model_validate(repo.add_state(session, a.id, at=body.at.astimezone(UTC), x=x))


def _ev_or_422(a: Agent) -> dict[str, Any]:
    """The EV's description; a 422 for an agent that is not an EV."""
    if a.device is None or "ev" not in a.device:
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' is not an EV: only an EV (registered with \"ev\") has charging sessions",
            field="agent",
        )
    return dict(a.device["ev"])


def _grid_intervals(c: Community, arrival: datetime, departure: datetime) -> int:
    """The number of the community's intervals wholly inside [arrival, departure): the ones a session
    can charge in."""
    step = timedelta(minutes=c.interval_minutes)
    first = timegrid.floor_to_grid(arrival, c.start_at, step)
    if first < arrival:
        first += step
    last = timegrid.floor_to_grid(departure, c.start_at, step)
    return max(0, int((last - first) / step))


def put_sessions(
    session: Session, p: Principal, community_id: int, agent_id: int, body: EvSessionsPut
) -> EvSessionsRead:
    """An EV's charging sessions over a span, replacing the ones known there (docs/service.md, "An EV"):
    each after its arrival, within the battery's capacity, one at a time, and its target reachable by
    charging at full power in the community's intervals it spans; a 422 names the session and the rule."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    spec = _ev_or_422(a)
    cap = float(spec["capacity_kwh"])
    ordered = sorted(enumerate(body.sessions), key=lambda item: item[1].arrival)
    rows: list[dict[str, Any]] = []
    previous: tuple[int, datetime] | None = None
    for k, s in ordered:
        arrival, departure = s.arrival.astimezone(UTC), s.departure.astimezone(UTC)
        where = f"sessions[{k}]"
        if departure <= arrival:
            raise ProblemError(
                422, "validation", f"{where}: departure must be after arrival", field=f"{where}.departure", rule="order"
            )
        if previous is not None and arrival < previous[1]:
            raise ProblemError(
                422,
                "validation",
                f"{where} arrives at {iso_utc(arrival)}, before sessions[{previous[0]}] departs at "
                f"{iso_utc(previous[1])}: one car charges one session at a time",
                field=f"{where}.arrival",
                rule="overlap",
            )
        for name in ("soc_at_arrival_kwh", "target_soc_kwh"):
            value = float(getattr(s, name))
            if value > cap:
                raise ProblemError(
                    422,
                    "validation",
                    f"{where}.{name} {value:g} exceeds the EV's capacity_kwh {cap:g}",
                    field=f"{where}.{name}",
                    rule="range",
                )
        n = _grid_intervals(c, arrival, departure)
        reach = s.soc_at_arrival_kwh + float(spec["charge_efficiency"]) * float(spec["max_charge_kw"]) * (
            n * c.interval_minutes / 60.0
        )
        if reach < s.target_soc_kwh - 1e-9:
            raise ProblemError(
                422,
                "validation",
                f"{where} cannot reach its target: {s.soc_at_arrival_kwh:g} kWh at arrival + {n} intervals of "
                f"{c.interval_minutes} min at {float(spec['max_charge_kw']):g} kW (efficiency "
                f"{float(spec['charge_efficiency']):g}) gives {reach:.6g} kWh < target_soc_kwh {s.target_soc_kwh:g}",
                field=f"{where}.target_soc_kwh",
                rule="unreachable",
            )
        previous = (k, departure)
        rows.append(
            {
                "arrival": arrival,
                "departure": departure,
                "soc_at_arrival_kwh": float(s.soc_at_arrival_kwh),
                "target_soc_kwh": float(s.target_soc_kwh),
            }
        )
    start = body.start.astimezone(UTC) if body.start is not None else (rows[0]["arrival"] if rows else None)
    end = body.end.astimezone(UTC) if body.end is not None else (rows[-1]["departure"] if rows else None)
    if start is None or end is None:
        raise ProblemError(
            422, "validation", "give from and to to cancel the sessions of a span with no session", field="from"
        )
    if end <= start:
        raise ProblemError(422, "validation", "to must be after from", field="to", rule="order")
    outside = next((i for i, r in enumerate(rows) if r["arrival"] < start or r["departure"] > end), None)
    if outside is not None:
        k = ordered[outside][0]
        raise ProblemError(
            422,
            "validation",
            f"sessions[{k}] lies outside the span {iso_utc(start)} – {iso_utc(end)} it replaces",
            field=f"sessions[{k}].arrival",
            rule="range",
        )
    stored, replaced = repo.replace_sessions(session, a.id, start=start, end=end, sessions=rows)
    return EvSessionsRead(agent_id=a.id, sessions=[EvSessionRead.model_validate(r) for r in stored], replaced=replaced)


def list_sessions(session: Session, p: Principal, community_id: int, agent_id: int) -> EvSessionsRead:
    """An EV's sessions known now that have not yet ended, by arrival (the agent itself or the admin)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    _ev_or_422(a)
    rows = repo.current_sessions(session, [a.id], since=utcnow()).get(a.id, [])
    return EvSessionsRead(agent_id=a.id, sessions=[EvSessionRead.model_validate(r) for r in rows])


def get_state(session: Session, p: Principal, community_id: int, agent_id: int) -> StateRead:
    """The agent's latest measured state."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    state = repo.latest_state(session, a.id, at=datetime.max.replace(tzinfo=UTC), as_of=utcnow())
    if state is None:
        raise ProblemError(404, "not-found", f"agent {agent_id} has no measured state yet", resource="state")
    return StateRead.model_validate(state)
