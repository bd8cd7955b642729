"""The service layer for a community's agents: registration (matrices or a building's physical
description), reading, PATCH, deletion, their history and their tokens; the shaping cap's check
of a submitted q (or Q) and the agent's fields under the solver's names.

Functions take a Session and the caller's :class:`~service.domain.auth.Principal`, check
authorization, validate against the solver's rules, write through the repository (flush
only) and return response schemas.  The caller's unit of work commits.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

import service.bridge as bridge
import service.domain.series as series
import service.store.repository as repo
import solver
from microclear_client.models import (
    AgentChangeRead,
    AgentCreate,
    AgentCreated,
    AgentRead,
    AgentUpdate,
    BatterySpec,
    BuildingSpec,
    EvSpec,
    HeatPumpSpec,
    TokenIssued,
)
from service.config import Settings
from service.domain.auth import Principal, hash_token, new_token, require_admin, require_enroller, require_self
from service.domain.communities import active_community_or_404, community_or_404
from service.domain.inputs import agent_fields, agent_input, default_start, iso_utc
from service.problems import ProblemError, limit_exceeded, not_found
from service.store.models import Agent, Community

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


def building_description(spec: dict[str, Any]) -> dict[str, Any]:
    """What a building agent keeps of its description (PV is a forecast, not a property)."""
    return {k: v for k, v in spec.items() if v is not None and k != "supply_kwh"}


# --- agents ----------------------------------------------------------------------------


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
        battery=None if a.device is None or "battery" not in a.device else BatterySpec(**a.device["battery"]),
        heat_pump=None if a.device is None or "heat_pump" not in a.device else HeatPumpSpec(**a.device["heat_pump"]),
        ev=None if a.device is None or "ev" not in a.device else EvSpec(**a.device["ev"]),
        household=a.household,
        created_at=a.created_at,
        updated_at=a.updated_at,
    )


def agent_history(session: Session, p: Principal, community_id: int, agent_id: int) -> list[AgentChangeRead]:
    """Every change of an agent's description, oldest first (itself or admin)."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    return [AgentChangeRead.model_validate(ch) for ch in repo.list_agent_changes(session, a.id)]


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
    a, token = _add_described(
        session,
        c,
        body.name,
        derived,
        derived.q,
        building={"building": building_description(spec), **tracking},
        household=body.household,
    )
    if supply is not None:
        repo.add_forecast(session, a.id, supply, start_at=start, resolution_minutes=minutes)
    if isinstance(ambient, list):  # the ambient forecast over the default window is an upload too
        repo.add_forecast(
            session, a.id, list(ambient), start_at=start, resolution_minutes=minutes, quantity=series.AMBIENT, unit="°C"
        )
    return AgentCreated(**agent_read(session, a).model_dump(), token=token)


#: a device's description → its matrices now and its q (Q = q·I: a battery's or an EV's weight of its
#: state of charge, a heat pump's comfort weight); each window derives its bounds (a heat pump's COP
#: from its ambient uploads, an EV's matrices from its sessions) again
DERIVE = {"battery": bridge.derive_battery, "heat_pump": bridge.derive_heat_pump, "ev": bridge.derive_ev}


def _register_device(session: Session, c: Community, body: AgentCreate, kind: str) -> AgentCreated:
    """A device agent (``kind``: battery, heat_pump or ev) from its description."""
    spec = getattr(body, kind).model_dump()
    derived = DERIVE[kind](body.name, spec, horizon=c.horizon, interval_minutes=c.interval_minutes)
    a, token = _add_described(session, c, body.name, derived, derived.q, device={kind: spec}, household=body.household)
    return AgentCreated(**agent_read(session, a).model_dump(), token=token)


def _add_described(
    session: Session, c: Community, name: str, derived: bridge.Dynamics, q: float, **description: Any
) -> tuple[Agent, str]:
    """An agent registered from a description (``building=`` or ``device=``, and its ``household``)
    with the matrices derived from it, under the community's cap and a free name; the agent and its
    bearer token."""
    enforce_cap(c, q=q, Q=None)
    _name_free(session, c.id, name)
    token = new_token()
    agent = Agent(
        community_id=c.id,
        name=name,
        a_matrix=derived.A,
        b_matrix=derived.B,
        h_matrix=derived.H,
        r_matrix=derived.R,
        x0=derived.x0,
        q=q,
        token_hash=hash_token(token),
        **description,
    )
    return repo.add_agent(session, agent), token


def register_agent(
    session: Session, p: Principal, community_id: int, body: AgentCreate, *, limits: Settings | None = None
) -> AgentCreated:
    """A new agent of the community (by the admin or the enrollment key), in its household if it names one."""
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
    for kind in DERIVE:
        if getattr(body, kind) is not None:
            return _register_device(session, c, body, kind)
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
            household=body.household,
            token_hash=hash_token(token),
        ),
    )
    return AgentCreated(**agent_read(session, a).model_dump(), token=token)


def agent_or_404(session: Session, community_id: int, agent_id: int) -> Agent:
    """The community's agent, or 404 ``not-found`` (for the community first, then the agent)."""
    community_or_404(session, community_id)
    a = repo.get_agent(session, community_id, agent_id)
    if a is None:
        raise not_found("agent", agent_id)
    return a


def get_agent(session: Session, p: Principal, community_id: int, agent_id: int) -> AgentRead:
    require_self(p, community_id, agent_id)
    return agent_read(session, agent_or_404(session, community_id, agent_id))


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
    a = agent_or_404(session, community_id, agent_id)
    c = community_or_404(session, community_id)
    merged: dict[str, Any] = agent_fields(a)
    changes = body.model_dump(exclude_unset=True)
    if "household" in changes:  # how it settles, not what it solves: any agent may change it
        a.household = changes.pop("household")
        repo.flush(session)
        if not changes:
            return agent_read(session, a)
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
    if a.device is not None:
        return _update_device(session, c, a, changes)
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


def _update_device(session: Session, c: Community, a: Agent, changes: dict[str, Any]) -> AgentRead:
    """A device may change its name and its q (a battery's weight of its state of charge, a heat pump's
    comfort weight); its matrices are its description's (a new description is a new agent)."""
    fixed = sorted(set(changes) - {"name", "q"})
    if fixed:
        kind = {"heat_pump": "a heat pump", "ev": "an EV"}.get(next(iter(a.device or {"battery": {}})), "a battery")
        raise ProblemError(
            422,
            "validation",
            f"agent '{a.name}' was registered as {kind}: {', '.join(fixed)} cannot be changed; register it again "
            "with its new description",
            field=fixed[0],
        )
    if "q" in changes:
        enforce_cap(c, q=changes["q"], Q=None)
        a.q = changes["q"]
    if "name" in changes:
        _name_free(session, c.id, changes["name"], exclude_id=a.id)
        a.name = changes["name"]
    repo.flush(session)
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
    a = agent_or_404(session, community_id, agent_id)
    token = new_token()
    repo.set_agent_token_hash(session, a.id, hash_token(token))
    return TokenIssued(community_id=community_id, agent_id=a.id, token=token)


def delete_agent(session: Session, p: Principal, community_id: int, agent_id: int) -> None:
    require_self(p, community_id, agent_id)
    repo.delete_agent(session, agent_or_404(session, community_id, agent_id))
