"""The service layer for communities, agents and forecasts.

Functions take a Session and the caller's :class:`~service.domain.auth.Principal`, check
authorization, validate against the solver's rules, write through the repository (flush
only) and return response schemas.  The caller's unit of work commits.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta
from typing import Any, TypeVar
from zoneinfo import ZoneInfo

import numpy as np
from pydantic import BaseModel, ValidationError
from sqlalchemy.orm import Session

import service.bridge as bridge
import service.domain.series as series
import service.store.repository as repo
import service.timegrid as timegrid
import solver
from service.config import Settings
from service.domain.auth import (
    Principal,
    hash_token,
    new_token,
    require_admin,
    require_enroller,
    require_member,
    require_self,
)
from service.domain.inputs import agent_input, cap_is_stale, default_start, iso_utc, lookahead_intervals
from service.enums import ShapingMethod
from service.problems import ProblemError, limit_exceeded, not_found
from service.schemas import (
    AgentChangeRead,
    AgentCreate,
    AgentCreated,
    AgentRead,
    AgentUpdate,
    AmbientPut,
    AmbientRead,
    BuildingSpec,
    CommunityChangeRead,
    CommunityCreate,
    CommunityCreated,
    CommunityRead,
    CommunityUpdate,
    EnrollmentKeyIssued,
    ForecastPut,
    ForecastRead,
    MeteredPut,
    MeteredRead,
    ShapingCapRead,
    StatePut,
    StateRead,
    TokenIssued,
)
from service.store.models import Agent, Community, Forecast, utcnow

M = TypeVar("M", bound=BaseModel)


# --- the shaping cap and agents' fields ------------------------------------------------


def enforce_cap(community: Community, *, q: float | None, Q: list[Any] | None) -> None:
    """422 ``shaping-cap-exceeded`` when the community has a shaping cap δ_max and q (or ‖Q‖₂) is above it."""
    if community.cap_delta_max is None:
        return
    check = (
        solver.check_cap(community.cap_delta_max, q=q)
        if q is not None
        else solver.check_cap(community.cap_delta_max, Q=np.asarray(Q, dtype=float))
    )
    if not check.accepted:
        raise ProblemError(
            422,
            "shaping-cap-exceeded",
            f"{check.reason}; submit a value ≤ {check.cap:.6g}",
            field="q" if q is not None else "Q",
            value=check.value,
            delta_max=check.cap,
            method=community.cap_method,
        )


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


def building_description(spec: dict[str, Any]) -> dict[str, Any]:
    """What a building agent keeps of its description (PV is a forecast, not a property)."""
    return {k: v for k, v in spec.items() if v is not None and k != "supply_kwh"}


# --- communities -----------------------------------------------------------------------


def community_read(session: Session, c: Community) -> CommunityRead:
    cap = None
    if c.cap_method is not None:  # delta_max None: the grid bounds every price, no cap is needed
        record = None if c.cap_fingerprint is None else repo.shaping_record_for(session, c.id, c.cap_fingerprint)
        outcome = {} if record is None else record.result
        window = outcome.get("window_start")
        cap = ShapingCapRead(
            delta_max=c.cap_delta_max,
            needed=c.cap_delta_max is not None,
            reason=None if c.cap_delta_max is not None else outcome.get("reason"),
            method=ShapingMethod(c.cap_method),
            computed_at=c.cap_updated_at,
            stale=cap_is_stale(session, c),
            window_start=None if window is None else datetime.fromisoformat(window.replace("Z", "+00:00")),
            fingerprint=c.cap_fingerprint or "",
        )
    columns = (
        "id",
        "name",
        "horizon",
        "price_threshold",
        "interval_minutes",
        "timezone",
        "currency",
        "missing_data",
        "max_state_age",
        "lookahead",
        "settle_after",
        "terminal",
        "feeder_alert_share",
        "max_state_deviation",
        "surplus",
        "imbalance_price",
        "grid",
        "created_at",
        "archived_at",
    )
    return CommunityRead(
        **{k: getattr(c, k) for k in columns},
        resolution=timegrid.format_resolution(timedelta(minutes=c.interval_minutes)),
        start=c.start_at,
        agent_count=repo.count_agents(session, c.id),
        shaping_cap=cap,
    )


def check_dimensions(fields: dict[str, Any], limits: Settings | None) -> None:
    """422 ``limit-exceeded`` when d (len x0, rows of A/B) or m (columns of B) is above its limit."""
    if limits is None:
        return
    d = max(len(fields.get("x0") or []), len(fields.get("A") or []), len(fields.get("B") or []))
    m = max((len(row) for row in fields.get("B") or []), default=0)
    if d > limits.max_state_dim:
        raise limit_exceeded("max_state_dim", d, limits.max_state_dim, "the state dimension d", field="x0")
    if m > limits.max_input_dim:
        raise limit_exceeded("max_input_dim", m, limits.max_input_dim, "the input dimension m", field="B")


#: the imbalance prices that refer to the grid's tariff (side → name)
_GRID_PRICES = {"shortfall": "import_price", "surplus": "export_price"}


def check_imbalance(imbalance: dict[str, Any] | None, *, has_grid: bool) -> None:
    """422 when an imbalance price refers to the grid's tariff (π_t, ρ_t) and the community has (or
    would have) no grid connection."""
    for side, name in _GRID_PRICES.items():
        if imbalance is not None and imbalance[side] == name and not has_grid:
            raise ProblemError(
                422,
                "validation",
                f"imbalance_price.{side} = {name!r} needs a grid connection, and the community would have none; "
                "give a price in currency/kWh or 'price' (the firm price), or keep the grid connection",
                field=f"imbalance_price.{side}",
                rule="needs-grid",
            )


def create_community(
    session: Session, p: Principal, body: CommunityCreate, *, limits: Settings | None = None
) -> CommunityCreated:
    require_admin(p)
    if limits is not None and body.horizon > limits.max_horizon:
        raise limit_exceeded("max_horizon", body.horizon, limits.max_horizon, "horizon", field="horizon")
    imbalance = None if body.imbalance_price is None else body.imbalance_price.model_dump()
    grid = None if body.grid is None else body.grid.model_dump()
    check_imbalance(imbalance, has_grid=grid is not None)
    _community_name_free(session, body.name)
    lookahead_intervals(body.lookahead, body.minutes)
    if body.start is not None:
        start = body.start.astimezone(UTC)
    else:  # the next interval boundary after now, on the grid through the current hour
        now = utcnow()
        hour = now.replace(minute=0, second=0, microsecond=0)
        start = timegrid.next_boundary(now, hour, timedelta(minutes=body.minutes))
    key = new_token()
    c = repo.add_community(
        session,
        Community(
            name=body.name,
            horizon=body.horizon,
            price_threshold=body.price_threshold,
            interval_minutes=body.minutes,
            start_at=start,
            timezone=body.timezone,
            currency=body.currency,
            missing_data=body.missing_data,
            max_state_age=body.max_state_age,
            lookahead=body.lookahead,
            settle_after=body.settle_after,
            terminal=body.terminal,
            feeder_alert_share=body.feeder_alert_share,
            max_state_deviation=body.max_state_deviation,
            surplus=body.surplus,
            imbalance_price=imbalance,
            grid=grid,
            enrollment_key_hash=hash_token(key),
        ),
    )
    return CommunityCreated(**community_read(session, c).model_dump(), enrollment_key=key)


def update_community(
    session: Session, p: Principal, community_id: int, body: CommunityUpdate, *, limits: Settings | None = None
) -> CommunityRead:
    """Change λ†, the default window, the name, the time zone, the missing-data policy or the
    imbalance prices (admin); each change is kept in the community's history and applies to the
    next clearing or statement (a new λ† makes the cap stale)."""
    require_admin(p)
    c = active_community_or_404(session, community_id)
    changes = body.model_dump(exclude_unset=True)
    if "horizon" in changes and limits is not None and changes["horizon"] > limits.max_horizon:
        raise limit_exceeded("max_horizon", changes["horizon"], limits.max_horizon, "horizon", field="horizon")
    if "imbalance_price" in changes or "grid" in changes:
        grid = changes.get("grid", c.grid)
        check_imbalance(changes.get("imbalance_price", c.imbalance_price), has_grid=grid is not None)
    if "name" in changes:
        _community_name_free(session, changes["name"], exclude_id=c.id)
    if changes.get("lookahead") is not None:
        lookahead_intervals(changes["lookahead"], c.interval_minutes)
    changed = False
    for field, new in changes.items():
        old = getattr(c, field)
        if old != new:
            repo.add_change(session, c.id, field=field, old=old, new=new, by=p.label)
            setattr(c, field, new)
            changed = True
    repo.flush(session)
    if changed:  # λ†, the window, the grid, the missing-data rule: what δ_max depends on (a name too, harmlessly)
        repo.touch_inputs(session, c.id)
    return community_read(session, c)


def community_history(session: Session, p: Principal, community_id: int) -> list[CommunityChangeRead]:
    """Every change of the community's settings, oldest first (admin)."""
    require_admin(p)
    community_or_404(session, community_id)
    return [CommunityChangeRead.model_validate(ch) for ch in repo.list_changes(session, community_id)]


def community_or_404(session: Session, community_id: int) -> Community:
    """The community, or 404 ``not-found``."""
    c = repo.get_community(session, community_id)
    if c is None:
        raise not_found("community", community_id)
    return c


def require_active(c: Community) -> None:
    """409 ``conflict`` when the community is archived: its data is kept, nothing new happens."""
    if c.archived_at is not None:
        raise ProblemError(
            409,
            "conflict",
            f"community {c.id} ('{c.name}') was archived at {iso_utc(c.archived_at)}: its data is kept and can be "
            "read, but it is not cleared, changed or joined any more",
            rule="archived",
        )


def active_community_or_404(session: Session, community_id: int) -> Community:
    """The community, or 404; 409 when it is archived."""
    c = community_or_404(session, community_id)
    require_active(c)
    return c


def archive_community(session: Session, p: Principal, community_id: int) -> CommunityRead:
    """Archive a community (admin): its data is kept; its enrollment key and every agent's token
    are revoked, its schedules paused, and it is cleared, changed or joined no more (409)."""
    require_admin(p)
    c = active_community_or_404(session, community_id)
    now = utcnow()
    c.archived_at = now
    c.enrollment_key_hash = hash_token(new_token())  # a key nobody holds
    for a in repo.list_agents(session, c.id):
        a.token_hash = hash_token(new_token())
    repo.pause_schedules(session, c.id)
    repo.add_change(session, c.id, field="archived_at", old=None, new=iso_utc(now), by=p.label)
    repo.flush(session)
    return community_read(session, c)


def get_community(session: Session, p: Principal, community_id: int) -> CommunityRead:
    require_member(p, community_id)
    return community_read(session, community_or_404(session, community_id))


def list_communities(
    session: Session, p: Principal, *, limit: int | None = None, after: int | None = None
) -> list[CommunityRead]:
    """Communities by id: at most ``limit``, those with an id above ``after``."""
    require_admin(p)
    return [community_read(session, c) for c in repo.list_communities(session, limit=limit, after=after)]


# --- agents ----------------------------------------------------------------------------


def agent_read(session: Session, a: Agent) -> AgentRead:
    """An agent as stored, in the solver's field names (as a job would freeze it)."""
    f = repo.latest_forecast(session, a.id)
    frozen = agent_input(a)
    return AgentRead(
        **frozen.model_dump(include={"id", "name", "A", "B", "H", "R", "x0", "q", "Q"}),
        community_id=a.community_id,
        q_norm=frozen.q_norm,
        forecast_version=f.version if f else None,
        building=None if frozen.building is None else BuildingSpec(**frozen.building),
        created_at=a.created_at,
        updated_at=a.updated_at,
    )


def agent_history(session: Session, p: Principal, community_id: int, agent_id: int) -> list[AgentChangeRead]:
    """Every change of an agent's description, oldest first (itself or admin)."""
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    return [AgentChangeRead.model_validate(ch) for ch in repo.list_agent_changes(session, a.id)]


def _community_name_free(session: Session, name: str, exclude_id: int | None = None) -> None:
    """409 naming the field when another community has this name (names are unique: migration 0010)."""
    if repo.community_name_taken(session, name, exclude_id=exclude_id):
        raise ProblemError(
            409, "conflict", f"a community named '{name}' already exists; names are unique", field="name", rule="unique"
        )


def _name_free(session: Session, community_id: int, name: str, exclude_id: int | None = None) -> None:
    if repo.agent_name_taken(session, community_id, name, exclude_id=exclude_id):
        raise ProblemError(
            409, "conflict", f"community {community_id} already has an agent named '{name}'", field="name"
        )


def _require_physical(spec: dict[str, Any]) -> None:
    """422 where a building's PV or ambient temperature is outside its physical range."""
    pv, ambient = spec.get("supply_kwh"), spec.get("ambient_c")
    if pv is not None:
        kwh = pv if isinstance(pv, list) else [pv]
        what = "a building's PV per interval"
        series.require_within(kwh, series.MAX_BUILDING_KWH, what=what, unit="kWh", field="building.supply_kwh")
    if ambient is not None:
        temps = ambient if isinstance(ambient, list) else [ambient]
        what = "an ambient temperature"
        series.require_within(temps, series.MAX_AMBIENT_C, what=what, unit="°C", field="building.ambient_c")


def _register_building(session: Session, c: Community, body: AgentCreate) -> AgentCreated:
    """A building from its physical description; its PV excess, if given, is forecast version 1."""
    assert body.building is not None
    spec = body.building.model_dump()
    _require_physical(spec)
    derived = bridge.derive_building(body.name, spec, horizon=c.horizon, interval_minutes=c.interval_minutes)
    pv = spec.get("supply_kwh")
    supply = None if pv is None else (list(pv) if isinstance(pv, list) else [float(pv)] * c.horizon)
    ambient = spec["ambient_c"]
    tracking = derived.tracking.model_dump()
    if not isinstance(ambient, list):  # one temperature: one offset for every window
        tracking["offset"] = tracking["offset"][0]
    # the short forms (a list of N values) cover the default window as it is now
    start, minutes = default_start(c), c.interval_minutes
    tracking["offset_start"] = iso_utc(start)
    enforce_cap(c, q=derived.q, Q=None)
    _name_free(session, c.id, body.name)
    token = new_token()
    a = repo.add_agent(
        session,
        Agent(
            community_id=c.id,
            name=body.name,
            a_matrix=derived.A,
            b_matrix=derived.B,
            h_matrix=derived.H,
            r_matrix=derived.R,
            x0=derived.x0,
            q=derived.q,
            building={"building": building_description(spec), **tracking},
            token_hash=hash_token(token),
        ),
    )
    if supply is not None:
        repo.add_forecast(session, a.id, supply, start_at=start, resolution_minutes=minutes)
    if isinstance(ambient, list):  # the ambient forecast over the default window is an upload too
        repo.add_forecast(
            session, a.id, list(ambient), start_at=start, resolution_minutes=minutes, quantity=series.AMBIENT, unit="°C"
        )
    return AgentCreated(**agent_read(session, a).model_dump(), token=token)


def register_agent(
    session: Session, p: Principal, community_id: int, body: AgentCreate, *, limits: Settings | None = None
) -> AgentCreated:
    require_enroller(p, community_id)
    c = active_community_or_404(session, community_id)
    if limits is not None:
        repo.serialize(session, f"agents:{community_id}")  # the count and the insert it allows, atomically
        n = repo.count_agents(session, community_id)
        if n >= limits.max_agents_per_community:
            raise limit_exceeded(
                "max_agents_per_community",
                n + 1,
                limits.max_agents_per_community,
                f"the number of agents of community {community_id}",
            )
    if body.building is not None:
        return _register_building(session, c, body)
    fields = body.model_dump()
    check_dimensions(fields, limits)
    bridge.validate_agent(fields, horizon=c.horizon)
    enforce_cap(c, q=body.q, Q=body.Q)
    _name_free(session, community_id, body.name)
    token = new_token()
    a = repo.add_agent(
        session,
        Agent(
            community_id=community_id,
            name=body.name,
            a_matrix=body.A or [],
            b_matrix=body.B or [],
            h_matrix=body.H or [],
            r_matrix=body.R or [],
            x0=body.x0 or [],
            q=body.q,
            q_matrix=body.Q,
            token_hash=hash_token(token),
        ),
    )
    return AgentCreated(**agent_read(session, a).model_dump(), token=token)


def _agent(session: Session, community_id: int, agent_id: int) -> Agent:
    community_or_404(session, community_id)
    a = repo.get_agent(session, community_id, agent_id)
    if a is None:
        raise not_found("agent", agent_id)
    return a


def get_agent(session: Session, p: Principal, community_id: int, agent_id: int) -> AgentRead:
    require_self(p, community_id, agent_id)
    return agent_read(session, _agent(session, community_id, agent_id))


def list_agents(session: Session, p: Principal, community_id: int) -> list[AgentRead]:
    require_admin(p)
    community_or_404(session, community_id)
    return [agent_read(session, a) for a in repo.list_agents(session, community_id)]


def update_agent(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: AgentUpdate,
    *,
    limits: Settings | None = None,
) -> AgentRead:
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    merged: dict[str, Any] = agent_fields(a)
    changes = body.model_dump(exclude_unset=True)
    building = a.building
    if "building" in changes and building is None:
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' was registered with matrices, not a building description: give A, B, H, R",
            field="building",
        )
    if building is not None:
        return _update_building(session, p, c, a, building, changes)
    if "q" in changes:
        merged["Q"] = None
    if "Q" in changes:
        merged["q"] = None
    merged.update(changes)
    check_dimensions(merged, limits)
    bridge.validate_agent(merged, horizon=c.horizon)
    if "q" in changes or "Q" in changes:
        enforce_cap(c, q=merged["q"], Q=merged["Q"])
    if "name" in changes:
        _name_free(session, community_id, merged["name"], exclude_id=a.id)
    dynamics = (a.a_matrix, a.b_matrix, a.h_matrix, a.r_matrix, a.x0)
    a.name = merged["name"]
    a.a_matrix, a.b_matrix, a.h_matrix, a.r_matrix = merged["A"], merged["B"], merged["H"], merged["R"]
    a.x0, a.q, a.q_matrix = merged["x0"], merged["q"], merged["Q"]
    repo.flush(session)
    if dynamics != (a.a_matrix, a.b_matrix, a.h_matrix, a.r_matrix, a.x0):  # δ_max ignores q, Q and the name
        repo.touch_inputs(session, community_id)
    return agent_read(session, a)


def _update_building(
    session: Session, p: Principal, c: Community, a: Agent, building: dict[str, Any], changes: dict[str, Any]
) -> AgentRead:
    """A building agent may change its name, its q (its comfort weight) and its physical
    description (``building``): its A, B, H, R, q and tracking terms are derived again, for the
    windows frozen from now on; each changed field is kept in its history.  Its matrices are not
    given directly."""
    fixed = sorted(set(changes) - {"name", "q", "building"})
    if fixed:
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' was registered from a building description: {', '.join(fixed)} cannot be changed "
            "directly; change its physical description (building) instead",
            field=fixed[0],
        )
    patch = dict(changes.get("building") or {})
    if "q" in changes:
        patch["comfort_weight"] = changes.pop("q")
    old = dict(building["building"])
    if patch:
        spec = {**old, **patch}
        _require_physical({"ambient_c": patch.get("ambient_c")})
        ambient = spec["ambient_c"]
        horizon = len(ambient) if isinstance(ambient, list) else c.horizon
        derived = bridge.derive_building(a.name, spec, horizon=horizon, interval_minutes=c.interval_minutes)
        enforce_cap(c, q=derived.q, Q=None)
        tracking: dict[str, Any] = derived.tracking.model_dump() | {"offset_start": building.get("offset_start")}
        if not isinstance(ambient, list):  # one temperature: one offset for every window
            tracking["offset"] = tracking["offset"][0]
        a.a_matrix, a.b_matrix, a.h_matrix, a.r_matrix = derived.A, derived.B, derived.H, derived.R
        a.q = derived.q
        a.building = {**building, "building": building_description(spec), **tracking}
        for key in sorted(patch):
            if old.get(key) != spec[key]:
                repo.add_agent_change(
                    session, a.id, field=f"building.{key}", old=old.get(key), new=spec[key], by=p.label
                )
        repo.touch_inputs(session, c.id)
    if "name" in changes and changes["name"] != a.name:
        _name_free(session, c.id, changes["name"], exclude_id=a.id)
        repo.add_agent_change(session, a.id, field="name", old=a.name, new=changes["name"], by=p.label)
        a.name = changes["name"]
    repo.flush(session)
    return agent_read(session, a)


def rotate_agent_token(session: Session, p: Principal, community_id: int, agent_id: int) -> TokenIssued:
    """A new bearer token for an agent (admin): the previous one stops working at once.

    Tokens are stored only as their SHA-256, so a lost one cannot be shown again, only replaced."""
    require_admin(p)
    a = _agent(session, community_id, agent_id)
    token = new_token()
    repo.set_agent_token_hash(session, a.id, hash_token(token))
    return TokenIssued(community_id=community_id, agent_id=a.id, token=token)


def rotate_enrollment_key(session: Session, p: Principal, community_id: int) -> EnrollmentKeyIssued:
    """A new enrollment key for a community (admin): the previous one stops working at once;
    agents already registered keep their tokens."""
    require_admin(p)
    c = community_or_404(session, community_id)
    key = new_token()
    c.enrollment_key_hash = hash_token(key)
    session.flush()
    return EnrollmentKeyIssued(community_id=c.id, enrollment_key=key)


def delete_agent(session: Session, p: Principal, community_id: int, agent_id: int) -> None:
    require_self(p, community_id, agent_id)
    repo.delete_agent(session, _agent(session, community_id, agent_id))


# --- forecasts, ambient temperatures, measured states ---------------------------------


def series_read(f: Forecast) -> ForecastRead | AmbientRead | MeteredRead:
    """An upload as its Read model (PV in kWh, ambient in °C)."""
    common = {
        "agent_id": f.agent_id,
        "version": f.version,
        "start": f.start_at,
        "end": f.end_at,
        "resolution": timegrid.format_resolution(timedelta(minutes=f.resolution_minutes)),
        "unit": f.unit,
        "recorded_at": f.recorded_at,
    }
    if f.quantity == series.AMBIENT:
        return AmbientRead(**common, ambient_c=f.supply_kwh)
    if f.quantity == series.METERED:
        return MeteredRead(**common, metered_kwh=f.supply_kwh)
    return ForecastRead(**common, supply_kwh=f.supply_kwh)


def forecast_read(f: Forecast) -> ForecastRead:
    out = series_read(f)
    assert isinstance(out, ForecastRead)
    return out


def _from_csv(c: Community, model: type[M], raw: bytes, quantity: str) -> M:
    data = series.parse_csv(raw, quantity=quantity, step=timedelta(minutes=c.interval_minutes))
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
    a = _agent(session, community_id, agent_id)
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
        start, values, unit = default_start(c), list(body.supply_kwh), "kWh"
    else:
        assert body.start is not None and body.values is not None
        start, step = series.check_series(c, start=body.start, resolution=body.resolution)
        values, unit = series.to_kwh(body.values, body.unit, step), body.unit
    field = "supply_kwh" if body.supply_kwh is not None else "values"
    series.require_within(values, series.MAX_BUILDING_KWH, what="a building's PV per interval", unit="kWh", field=field)
    require_series_room(session, a, values, limits)
    f = repo.add_forecast(session, a.id, values, start_at=start, resolution_minutes=c.interval_minutes, unit=unit)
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
    a = _agent(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if isinstance(body, bytes):
        body = _from_csv(c, AmbientPut, body, series.AMBIENT)
    if a.building is None:
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' was registered with matrices: an ambient temperature applies to building agents",
            field="agent",
        )
    start, _ = series.check_series(c, start=body.start, resolution=body.resolution)
    series.require_within(body.values, series.MAX_AMBIENT_C, what="an ambient temperature", unit="°C")
    require_series_room(session, a, list(body.values), limits)
    f = repo.add_forecast(
        session,
        a.id,
        list(body.values),
        start_at=start,
        resolution_minutes=c.interval_minutes,
        quantity=series.AMBIENT,
        unit="°C",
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
    a = _agent(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    if isinstance(body, bytes):
        body = _from_csv(c, MeteredPut, body, series.METERED)
    start, step = series.check_series(c, start=body.start, resolution=body.resolution)
    now = utcnow()
    if start + step * len(body.values) > now:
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
    values = series.to_kwh(body.values, body.unit, step)
    series.require_within(values, series.MAX_BUILDING_KWH, what="a building's metered energy per interval", unit="kWh")
    require_series_room(session, a, values, limits)
    f = repo.add_forecast(
        session,
        a.id,
        values,
        start_at=start,
        resolution_minutes=c.interval_minutes,
        quantity=series.METERED,
        unit=body.unit,
    )
    out = series_read(f)
    assert isinstance(out, MeteredRead)
    return out


def list_metered(session: Session, p: Principal, community_id: int, agent_id: int) -> list[MeteredRead]:
    """Every metered upload of an agent, oldest first (itself or admin)."""
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    reads = [series_read(f) for f in repo.list_forecasts(session, a.id, series.METERED)]
    return [r for r in reads if isinstance(r, MeteredRead)]


def get_forecast(session: Session, p: Principal, community_id: int, agent_id: int) -> ForecastRead:
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    f = repo.latest_forecast(session, a.id)
    if f is None:
        raise ProblemError(404, "not-found", f"agent {agent_id} has no forecast yet", resource="forecast")
    return forecast_read(f)


def list_forecasts(session: Session, p: Principal, community_id: int, agent_id: int) -> list[ForecastRead]:
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    return [forecast_read(f) for f in repo.list_forecasts(session, a.id)]


def list_ambient(session: Session, p: Principal, community_id: int, agent_id: int) -> list[AmbientRead]:
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    reads = [series_read(f) for f in repo.list_forecasts(session, a.id, series.AMBIENT)]
    return [r for r in reads if isinstance(r, AmbientRead)]


def put_state(session: Session, p: Principal, community_id: int, agent_id: int, body: StatePut) -> StateRead:
    """A measured state x_i at a time (a building: its indoor temperature); d values, finite."""
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    d = len(a.x0)
    if body.indoor_c is not None:
        if a.building is None:
            raise ProblemError(
                422, "validation", f"agent '{a.name}' is not a building: give x ({d} values)", field="indoor_c"
            )
        x = [float(body.indoor_c)]
    else:
        assert body.x is not None
        x = [float(v) for v in body.x]
        if len(x) != d:
            raise ProblemError(
                422, "validation", f"agent '{a.name}': x must have d = {d} values, got {len(x)}", field="x"
            )
    if body.indoor_c is not None:
        what = "an indoor temperature"
        series.require_within(x, series.MAX_AMBIENT_C, what=what, unit="°C", field="indoor_c")
    else:
        series.require_within(x, series.MAX_STATE, what="a state component", unit="(the state's units)", field="x")
    return StateRead.model_validate(repo.add_state(session, a.id, at=body.at.astimezone(UTC), x=x))


def get_state(session: Session, p: Principal, community_id: int, agent_id: int) -> StateRead:
    """The agent's latest measured state."""
    require_self(p, community_id, agent_id)
    a = _agent(session, community_id, agent_id)
    state = repo.latest_state(session, a.id, at=datetime.max.replace(tzinfo=UTC), as_of=utcnow())
    if state is None:
        raise ProblemError(404, "not-found", f"agent {agent_id} has no measured state yet", resource="state")
    return StateRead.model_validate(state)
