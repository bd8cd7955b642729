"""Builders for a community's devices, in honest units (docs/devices.md): a home battery, an EV's
charging session and a heat pump heating a building.

Every quantity is per interval of Δt = ``interval_minutes`` at the community's resolution:
energies in kWh per interval, powers in kW (× Δt gives the kWh an interval can move), states in
kWh (a state of charge) or °C (an indoor temperature), costs in the community's currency.  Each
builder returns an :class:`solver.Agent` whose resource use h_i(u) = uᵀH u + g(t)ᵀu is the
device's electricity in kWh per interval (> 0 drawn from the community, < 0 delivered), with
H = 0 where the electricity is linear in the input: exactly the meter's, not a calibrated
quadratic.  Their bounds make them device agents, cleared by the interior engine
(:mod:`solver.interior`).  Errors name the device, the field and the rule.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from .errors import InvalidMarketError, refuse_unknown
from .model import Agent, FloatArray, as_array

__all__ = ["battery_agent", "ev_agent", "ev_session_agent", "heat_pump_agent"]

#: the default quadratic weight (currency/kWh² per interval) that keeps a device's best response
#: unique where its costs are otherwise linear; small against any price of energy
DEFAULT_EFFORT_WEIGHT = 1e-3


def _number(value: Any, *, agent: str, name: str, positive: bool = False, low: float | None = None) -> float:
    v = float(as_array(value, agent=agent, name=name, ndim=0))
    if positive and v <= 0.0:
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be positive, got {v:g}", agent=agent, field=name, rule="range"
        )
    if low is not None and v < low:
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be ≥ {low:g}, got {v:g}", agent=agent, field=name, rule="range"
        )
    return v


def _fraction(value: Any, *, agent: str, name: str) -> float:
    v = _number(value, agent=agent, name=name)
    if not 0.0 < v <= 1.0:
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be in (0, 1], got {v:g}", agent=agent, field=name, rule="range"
        )
    return v


def _per_interval(value: Any, horizon: int, *, agent: str, name: str) -> FloatArray:
    arr = np.atleast_1d(as_array(value, agent=agent, name=name, ndim=int(np.ndim(value))))
    if arr.size == 1:
        return np.full(horizon, float(arr[0]))
    if arr.ndim != 1 or arr.size != horizon:
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be one number or N = {horizon} values, got {arr.size}",
            agent=agent,
            field=name,
            rule="length",
        )
    return arr


def battery_agent(
    name: str,
    *,
    horizon: int,
    capacity_kwh: float,
    max_charge_kw: float,
    max_discharge_kw: float,
    initial_soc_kwh: float,
    charge_efficiency: float = 0.95,
    discharge_efficiency: float = 0.95,
    soc_min_kwh: float = 0.0,
    soc_max_kwh: float | None = None,
    cycle_cost_per_kwh: float = 0.0,
    target_soc_kwh: float | None = None,
    soc_weight: float = 1e-4,
    effort_weight: float = DEFAULT_EFFORT_WEIGHT,
    supply_kwh: Any = 0.0,
    interval_minutes: float = 60.0,
) -> Agent:
    """A home battery: state x = its state of charge (kWh), input u = (charge, discharge) energy per interval (kWh).

    x(t+1) = x(t) + η_c u_c(t) − u_d(t)/η_d; electricity h = u_c − u_d (H = 0, g = (1, −1));
    0 ≤ u_c ≤ P_c Δt, 0 ≤ u_d ≤ P_d Δt, soc_min ≤ x ≤ soc_max (default the capacity).  The
    utility is −c (u_c + u_d) (``cycle_cost_per_kwh``: wear per kWh through the battery), −w (u_c² + u_d²)
    (``effort_weight``, small: it keeps the schedule unique) and −q (x − x̄)² around
    ``target_soc_kwh`` (default the initial state; ``soc_weight``, currency/kWh² per interval) so that
    the window does not empty the battery for nothing at its end.
    """
    cap = _number(capacity_kwh, agent=name, name="capacity_kwh", positive=True)
    dt = _number(interval_minutes, agent=name, name="interval_minutes", positive=True) / 60.0
    pc = _number(max_charge_kw, agent=name, name="max_charge_kw", low=0.0)
    pd = _number(max_discharge_kw, agent=name, name="max_discharge_kw", low=0.0)
    eta_c = _fraction(charge_efficiency, agent=name, name="charge_efficiency")
    eta_d = _fraction(discharge_efficiency, agent=name, name="discharge_efficiency")
    lo = _number(soc_min_kwh, agent=name, name="soc_min_kwh", low=0.0)
    hi = cap if soc_max_kwh is None else _number(soc_max_kwh, agent=name, name="soc_max_kwh", low=0.0)
    if hi > cap or lo >= hi:
        raise InvalidMarketError(
            f"agent '{name}': need 0 ≤ soc_min_kwh < soc_max_kwh ≤ capacity_kwh ({cap:g}), got {lo:g} and {hi:g}",
            agent=name,
            field="soc_max_kwh" if hi > cap else "soc_min_kwh",
            rule="range",
        )
    x0 = _number(initial_soc_kwh, agent=name, name="initial_soc_kwh", low=0.0)
    if x0 > cap:
        raise InvalidMarketError(
            f"agent '{name}': initial_soc_kwh {x0:g} exceeds capacity_kwh {cap:g}",
            agent=name,
            field="initial_soc_kwh",
            rule="range",
        )
    target = x0 if target_soc_kwh is None else _number(target_soc_kwh, agent=name, name="target_soc_kwh", low=0.0)
    cost = _number(cycle_cost_per_kwh, agent=name, name="cycle_cost_per_kwh", low=0.0)
    w = _number(effort_weight, agent=name, name="effort_weight", positive=True)
    q = _number(soc_weight, agent=name, name="soc_weight", positive=True)
    return Agent(
        name=name,
        A=np.array([[1.0]]),
        B=np.array([[eta_c, -1.0 / eta_d]]),
        H=np.array([[0.0, 0.0], [0.0, 0.0]]),
        R=np.array([[w, 0.0], [0.0, w]]),
        Q=np.array([[q]]),
        x0=np.array([x0]),
        supply=_per_interval(supply_kwh, horizon, agent=name, name="supply_kwh"),
        x_ref=np.array([target]),
        g=np.array([1.0, -1.0]),
        input_cost=np.array([cost, cost]),
        u_min=np.array([0.0, 0.0]),
        u_max=np.array([pc * dt, pd * dt]),
        x_min=np.array([lo]),
        x_max=np.array([hi]),
    )


def ev_session_agent(
    name: str,
    *,
    horizon: int,
    capacity_kwh: float,
    max_charge_kw: float,
    arrival: int,
    departure: int,
    soc_at_arrival_kwh: float,
    target_soc_kwh: float,
    charge_efficiency: float = 0.9,
    max_discharge_kw: float = 0.0,
    discharge_efficiency: float = 0.9,
    effort_weight: float = DEFAULT_EFFORT_WEIGHT,
    soc_weight: float = 1e-4,
    interval_minutes: float = 60.0,
    session: str = "sessions[0]",
) -> Agent:
    """One charging session of an EV: plugged in over intervals ``arrival``..``departure``−1 of the window.

    State x = the state of charge (kWh), x(0) = ``soc_at_arrival_kwh`` (the car's own state before it
    arrives does not matter: its input is fixed at 0 outside the session, so x stays there).  Input u =
    charge (and, with ``max_discharge_kw`` > 0, a V2G discharge) energy per interval (kWh), electricity
    h = u_c (− u_d); the target is a hard bound x(departure) ≥ ``target_soc_kwh`` (a contract with the
    driver, not a preference: the session's schedule meets it, or the market is refused as infeasible),
    x ≤ capacity throughout.  ``arrival`` ≤ 0 is a car already plugged in (its x(0) the measured state);
    ``departure`` > N a car that leaves after the window (no target inside it).  A target no charging
    at full power reaches by the departure is refused here, naming the session.
    """
    cap = _number(capacity_kwh, agent=name, name="capacity_kwh", positive=True)
    dt = _number(interval_minutes, agent=name, name="interval_minutes", positive=True) / 60.0
    pc = _number(max_charge_kw, agent=name, name="max_charge_kw", positive=True)
    pd = _number(max_discharge_kw, agent=name, name="max_discharge_kw", low=0.0)
    eta_c = _fraction(charge_efficiency, agent=name, name="charge_efficiency")
    eta_d = _fraction(discharge_efficiency, agent=name, name="discharge_efficiency")
    x0 = _number(soc_at_arrival_kwh, agent=name, name=f"{session}.soc_at_arrival_kwh", low=0.0)
    target = _number(target_soc_kwh, agent=name, name=f"{session}.target_soc_kwh", low=0.0)
    for field, value in (("soc_at_arrival_kwh", x0), ("target_soc_kwh", target)):
        if value > cap:
            raise InvalidMarketError(
                f"agent '{name}': {session}.{field} {value:g} exceeds capacity_kwh {cap:g}",
                agent=name,
                field=f"{session}.{field}",
                rule="range",
            )
    if (
        isinstance(arrival, bool)
        or isinstance(departure, bool)
        or not (isinstance(arrival, (int, np.integer)) and isinstance(departure, (int, np.integer)))
    ):
        raise InvalidMarketError(
            f"agent '{name}': {session}.arrival and departure must be interval indices",
            agent=name,
            field=f"{session}.arrival",
            rule="type",
        )
    start, stop = max(0, int(arrival)), min(horizon, int(departure))
    if stop <= start:
        raise InvalidMarketError(
            f"agent '{name}': {session} must overlap the window (0..{horizon}) with arrival < departure, got "
            f"{arrival}..{departure}",
            agent=name,
            field=f"{session}.departure",
            rule="range",
        )
    reach = x0 + eta_c * pc * dt * (stop - start)
    if departure <= horizon and reach < target - 1e-9:
        raise InvalidMarketError(
            f"agent '{name}': {session} cannot reach its target: {x0:g} kWh at arrival + {stop - start} intervals "
            f"at {pc:g} kW (efficiency {eta_c:g}) gives {reach:.6g} kWh < target_soc_kwh {target:g}",
            agent=name,
            field=f"{session}.target_soc_kwh",
            rule="unreachable",
        )
    two = pd > 0.0
    m = 2 if two else 1
    u_max = np.zeros((horizon, m))
    u_max[start:stop, 0] = pc * dt
    if two:
        u_max[start:stop, 1] = pd * dt
    x_min = np.full((horizon, 1), 0.0)
    if departure <= horizon:
        x_min[stop - 1, 0] = target  # row t bounds x(t+1): the state of charge at the departure instant
    w = _number(effort_weight, agent=name, name="effort_weight", positive=True)
    q = _number(soc_weight, agent=name, name="soc_weight", positive=True)
    return Agent(
        name=name,
        A=np.array([[1.0]]),
        B=np.array([[eta_c, -1.0 / eta_d]] if two else [[eta_c]]),
        H=np.zeros((m, m)),
        R=w * np.eye(m),
        Q=np.array([[q]]),
        x0=np.array([x0]),
        supply=np.zeros(horizon),
        x_ref=np.array([min(cap, max(target, x0))]),
        g=np.array([1.0, -1.0] if two else [1.0]),
        u_min=np.zeros((horizon, m)),
        u_max=u_max,
        x_min=x_min,
        x_max=np.array([cap]),
    )


def ev_agent(
    name: str,
    *,
    horizon: int,
    capacity_kwh: float,
    max_charge_kw: float,
    sessions: Sequence[Mapping[str, Any]],
    charge_efficiency: float = 0.9,
    max_discharge_kw: float = 0.0,
    discharge_efficiency: float = 0.9,
    effort_weight: float = DEFAULT_EFFORT_WEIGHT,
    soc_weight: float = 1e-4,
    supply_kwh: Any = 0.0,
    interval_minutes: float = 60.0,
) -> Agent:
    """An EV over the window with K charging ``sessions``, one car: the K sessions of
    :func:`ev_session_agent` side by side in one agent (block-diagonal A = I_K, B, R, Q = q I_K, g
    and bounds), so that state k is the state of charge during session k (x_k(0) its
    ``soc_at_arrival_kwh``) and input k its charge (and discharge) energy, fixed at 0 outside it.

    Each session is ``{"arrival", "departure", "soc_at_arrival_kwh", "target_soc_kwh"}`` (interval
    indices as in :func:`ev_session_agent`; an optional ``"label"`` names it in errors, default
    ``sessions[k]``), in time order, one at a time: session k + 1 arrives at or after session k
    departs.  The electricity is h = Σ_k u_k (− V2G), at most one session drawing at a time.  With no
    session, the car is away all window: one state, its input fixed at 0.
    """
    cap = _number(capacity_kwh, agent=name, name="capacity_kwh", positive=True)
    common: dict[str, Any] = {
        "horizon": horizon,
        "capacity_kwh": capacity_kwh,
        "max_charge_kw": max_charge_kw,
        "charge_efficiency": charge_efficiency,
        "max_discharge_kw": max_discharge_kw,
        "discharge_efficiency": discharge_efficiency,
        "effort_weight": effort_weight,
        "soc_weight": soc_weight,
        "interval_minutes": interval_minutes,
    }
    if not isinstance(sessions, Sequence) or isinstance(sessions, (str, bytes)):
        raise InvalidMarketError(
            f"agent '{name}': sessions must be a list of sessions", agent=name, field="sessions", rule="type"
        )
    blocks: list[Agent] = []
    previous: tuple[str, int] | None = None
    for k, data in enumerate(sessions):
        label = str(data.get("label", f"sessions[{k}]")) if isinstance(data, Mapping) else f"sessions[{k}]"
        if not isinstance(data, Mapping):
            raise InvalidMarketError(f"agent '{name}': {label} must be an object", agent=name, field=label, rule="type")
        refuse_unknown(
            {key: v for key, v in data.items() if key != "label"},
            ["arrival", "departure", "soc_at_arrival_kwh", "target_soc_kwh"],
            what=f"{label} field",
            agent=name,
        )
        for key in ("arrival", "departure", "soc_at_arrival_kwh", "target_soc_kwh"):
            if key not in data:
                raise InvalidMarketError(
                    f"agent '{name}': {label} is missing {key}", agent=name, field=f"{label}.{key}", rule="required"
                )
        block = ev_session_agent(
            name,
            arrival=data["arrival"],
            departure=data["departure"],
            soc_at_arrival_kwh=data["soc_at_arrival_kwh"],
            target_soc_kwh=data["target_soc_kwh"],
            session=label,
            **common,
        )
        if previous is not None and int(data["arrival"]) < previous[1]:
            raise InvalidMarketError(
                f"agent '{name}': {label} arrives at interval {int(data['arrival'])}, before {previous[0]} departs at "
                f"{previous[1]}: one car charges one session at a time",
                agent=name,
                field=f"{label}.arrival",
                rule="overlap",
            )
        previous = (label, int(data["departure"]))
        blocks.append(block)
    if not blocks:  # away all window: its input is fixed at 0
        away = ev_session_agent(
            name, arrival=0, departure=horizon + 1, soc_at_arrival_kwh=0.0, target_soc_kwh=0.0, **common
        )
        m = away.B.shape[1]
        return replace(
            away, supply=_per_interval(supply_kwh, horizon, agent=name, name="supply_kwh"), u_max=np.zeros((horizon, m))
        )
    K, m = len(blocks), blocks[0].B.shape[1]
    B = np.zeros((K, K * m))
    for k, b in enumerate(blocks):
        B[k, k * m : (k + 1) * m] = b.B[0]
    q = _number(soc_weight, agent=name, name="soc_weight", positive=True)
    w = _number(effort_weight, agent=name, name="effort_weight", positive=True)
    return Agent(
        name=name,
        A=np.eye(K),
        B=B,
        H=np.zeros((K * m, K * m)),
        R=w * np.eye(K * m),
        Q=q * np.eye(K),
        x0=np.concatenate([b.x0 for b in blocks]),
        supply=_per_interval(supply_kwh, horizon, agent=name, name="supply_kwh"),
        x_ref=np.concatenate([b.x_ref for b in blocks if b.x_ref is not None]),
        g=np.concatenate([b.g for b in blocks if b.g is not None]),
        u_min=np.hstack([b.u_min for b in blocks if b.u_min is not None]),
        u_max=np.hstack([b.u_max for b in blocks if b.u_max is not None]),
        x_min=np.hstack([b.x_min for b in blocks if b.x_min is not None]),
        x_max=np.full(K, cap),
    )


def heat_pump_agent(
    name: str,
    *,
    horizon: int,
    thermal_resistance_c_per_kw: float,
    thermal_capacitance_kwh_per_c: float,
    cop: Any,
    rated_kw: float,
    setpoint_c: float,
    ambient_c: Any,
    initial_c: float,
    comfort_weight: float,
    effort_weight: float = DEFAULT_EFFORT_WEIGHT,
    comfort_band_c: Sequence[float] | None = None,
    supply_kwh: Any = 0.0,
    interval_minutes: float = 60.0,
) -> Agent:
    """A building heated by a heat pump: state x = the indoor temperature (°C), input u = the heat delivered
    per interval (kWh of heat).

    The thermal model of :mod:`solver.microgrid` heating: x(t+1) = a x(t) + (1 − a)(θ_amb(t) + R_th u(t)/Δt),
    a = exp(−Δt/(R_th C_th)); the electricity is the heat over the COP, h = u/COP(t) (H = 0, g(t) = 1/COP(t);
    ``cop`` one number or one per interval, e.g. from the ambient forecast), with 0 ≤ u(t) ≤ COP(t)·P·Δt
    (``rated_kw`` P, electric).  The utility is −q (x − x̄)² − w (u − ū(t))² around the setpoint x̄ and the heat
    ū(t) holding it; ``comfort_band_c`` (low, high) adds hard bounds on the temperature.
    """
    R_th = _number(thermal_resistance_c_per_kw, agent=name, name="thermal_resistance_c_per_kw", positive=True)
    C_th = _number(thermal_capacitance_kwh_per_c, agent=name, name="thermal_capacitance_kwh_per_c", positive=True)
    dt = _number(interval_minutes, agent=name, name="interval_minutes", positive=True) / 60.0
    rated = _number(rated_kw, agent=name, name="rated_kw", positive=True)
    cops = _per_interval(cop, horizon, agent=name, name="cop")
    if np.any(cops <= 0.0):
        raise InvalidMarketError(f"agent '{name}': cop must be positive", agent=name, field="cop", rule="range")
    amb = _per_interval(ambient_c, horizon, agent=name, name="ambient_c")
    a = float(np.exp(-dt / (R_th * C_th)))
    b = (1.0 - a) * R_th / dt
    x_min: FloatArray | None = None
    x_max: FloatArray | None = None
    if comfort_band_c is not None:
        band = as_array(list(comfort_band_c), agent=name, name="comfort_band_c", ndim=1)
        if band.shape != (2,) or band[0] >= band[1]:
            raise InvalidMarketError(
                f"agent '{name}': comfort_band_c must be [low, high] with low < high",
                agent=name,
                field="comfort_band_c",
                rule="range",
            )
        x_min, x_max = np.array([float(band[0])]), np.array([float(band[1])])
    return Agent(
        name=name,
        A=np.array([[a]]),
        B=np.array([[b]]),
        H=np.array([[0.0]]),
        R=np.array([[_number(effort_weight, agent=name, name="effort_weight", positive=True)]]),
        Q=np.array([[_number(comfort_weight, agent=name, name="comfort_weight", positive=True)]]),
        x0=np.array([_number(initial_c, agent=name, name="initial_c")]),
        supply=_per_interval(supply_kwh, horizon, agent=name, name="supply_kwh"),
        x_ref=np.array([_number(setpoint_c, agent=name, name="setpoint_c")]),
        offset=((1.0 - a) * amb)[:, None],
        g=(1.0 / cops)[:, None],
        u_min=np.array([0.0]),
        u_max=(cops * rated * dt)[:, None],
        x_min=x_min,
        x_max=x_max,
    )


#: a scenario's device objects: the key and its builder, whose keyword fields (units in the names) the
#: object holds; those without a default are required
_BUILDERS: dict[str, Callable[..., Agent]] = {
    "battery": battery_agent,
    "ev_session": ev_session_agent,
    "ev": ev_agent,
    "heat_pump": heat_pump_agent,
}
#: the keys of a scenario agent that describe a device (docs/devices.md)
DEVICE_KINDS = tuple(_BUILDERS)


def _builder_fields(kind: str) -> tuple[list[str], list[str]]:
    """(every field, the required ones) of a device object: its builder's keyword parameters but the
    ones the scenario supplies itself (``name``, ``horizon``, ``session``)."""
    params = [
        p
        for p in inspect.signature(_BUILDERS[kind]).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name not in ("horizon", "session")
    ]
    return [p.name for p in params], [p.name for p in params if p.default is inspect.Parameter.empty]


def device_from_dict(kind: str, name: str, data: Any, *, horizon: int) -> Agent:
    """An Agent from a scenario's ``"battery"``, ``"ev_session"`` or ``"heat_pump"`` object over N = ``horizon``
    intervals (the builders above; errors name the agent, the object and the field)."""
    if not isinstance(data, dict):
        raise InvalidMarketError(f"agent '{name}': {kind} must be an object", agent=name, field=kind, rule="type")
    allowed, required = _builder_fields(kind)
    refuse_unknown(data, allowed, what=f"{kind} field", agent=name)
    for key in required:
        if key not in data:
            raise InvalidMarketError(
                f"agent '{name}': {kind} is missing {key}", agent=name, field=f"{kind}.{key}", rule="required"
            )
    return _BUILDERS[kind](name, horizon=horizon, **data)
