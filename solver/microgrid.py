"""The community microgrid of Section II: a building (a TCL with rooftop PV) as an agent.

Each building is a thermostatically controlled load (TCL) with the standard first-order
equivalent-thermal-parameter model (Callaway 2009, "Tapping the energy storage potential
in electric loads to deliver load following and regulation, with application to wind
energy", Energy Conversion and Management 50(5); Mathieu, Koch and Callaway 2013, "State
estimation and control of electric loads to manage real-time energy imbalance", IEEE
Trans. Power Systems 28(1)), discretised exactly over one interval of Δt hours:

    x(t+1) = a x(t) + (1 − a)(θ_amb(t) − η R_th P(t)),     a = exp(−Δt / (R_th C_th)),

with x the indoor temperature (°C), θ_amb the ambient temperature (°C), R_th the thermal
resistance (°C/kW), C_th the thermal capacitance (kWh/°C), η the cooling efficiency
(coefficient of performance, kW of heat removed per kW of electricity) and P(t) the
electric power of the air conditioner (kW), held over the interval.  The agent's input is
the energy u(t) = P(t)·Δt (kWh), so in the paper's form x(t+1) = A x + B u + B̃ w:

    A = a,   B = −(1 − a) η R_th / Δt   (°C/kWh),   c(t) = B̃ w(t) = (1 − a) θ_amb(t)   (°C).

u > 0 cools; the linear model also allows u < 0 (heating at the same efficiency), which
only happens when the ambient is below the setpoint.  The reference is the setpoint,
x̄ = setpoint, and the steady-state input holding it is ū(t) = (θ_amb(t) − x̄)Δt/(η R_th)
(kWh).  The utility is −q (x − x̄)² − R (u − ū)² (q in currency/°C² per interval, R in
currency/kWh²) and the resource use h(u) = H u² (H = 1 by default: the paper's quadratic
resource model, numerically h = u²).  ``pv_excess`` is a_i(t), the rooftop PV energy left
after the building's own base load (kWh per interval); prices are then in currency/kWh.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import InvalidMarketError
from .model import Agent, FloatArray, as_array

#: keys of a scenario's ``"building": {...}`` object (units in the names)
BUILDING_KEYS = {
    "thermal_resistance_c_per_kw",
    "thermal_capacitance_kwh_per_c",
    "cop",
    "setpoint_c",
    "ambient_c",
    "initial_c",
    "comfort_weight",
    "effort_weight",
    "resource_weight",
    "pv_excess_kwh",
    "interval_minutes",
}
_REQUIRED = (
    "thermal_resistance_c_per_kw",
    "thermal_capacitance_kwh_per_c",
    "cop",
    "setpoint_c",
    "ambient_c",
    "comfort_weight",
    "effort_weight",
    "pv_excess_kwh",
)


def _positive(value: Any, *, agent: str, name: str) -> float:
    v = float(as_array(value, agent=agent, name=name, ndim=0))
    if v <= 0.0:
        raise InvalidMarketError(f"agent '{agent}': {name} must be positive, got {v:g}", agent=agent, field=name)
    return v


def _series(value: Any, *, agent: str, name: str) -> FloatArray:
    """A number or a list of numbers as a 1-D array (a number gives a one-element array)."""
    return np.atleast_1d(as_array(value, agent=agent, name=name, ndim=int(np.ndim(value))))


def _over(values: FloatArray, horizon: int, *, agent: str, name: str) -> FloatArray:
    """One value per interval of the horizon N (one number is held over the N intervals)."""
    if values.size == 1:
        return np.full(horizon, float(values[0]))
    if values.size != horizon:
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be one number or N = {horizon} values (one per interval), got {values.size}",
            agent=agent,
            field=name,
            rule="length",
        )
    return values


def thermal_model(
    *, thermal_resistance: float, thermal_capacitance: float, cop: float, interval_minutes: float = 60.0
) -> tuple[float, float]:
    """(A, B) of the TCL: a = exp(−Δt/(R_th C_th)) and B = −(1 − a) η R_th / Δt (°C per kWh)."""
    dt = interval_minutes / 60.0
    a = float(np.exp(-dt / (thermal_resistance * thermal_capacitance)))
    return a, -(1.0 - a) * cop * thermal_resistance / dt


def building_agent(
    name: str,
    *,
    thermal_resistance: float,
    thermal_capacitance: float,
    cop: float,
    setpoint: float,
    ambient: float | list[float] | FloatArray,
    pv_excess: float | list[float] | FloatArray | None = None,
    comfort_weight: float,
    effort_weight: float,
    resource_weight: float = 1.0,
    initial: float | None = None,
    interval_minutes: float = 60.0,
    horizon: int | None = None,
) -> Agent:
    """An Agent for one building (units: °C/kW, kWh/°C, –, °C, °C, kWh, see the module docstring).

    ``ambient`` is θ_amb(t) (°C), one number held constant or one value per interval;
    ``pv_excess`` is a_i(t) (kWh per interval; one number is held over the ambient's
    intervals); ``initial`` the indoor temperature x(0)
    (default the setpoint); ``comfort_weight`` q, ``effort_weight`` R, ``resource_weight`` H.

    With ``horizon`` N, one number for ``ambient`` or ``pv_excess`` is held over the N
    intervals and a list must have N values; ``pv_excess=None`` gives a_i(t) = 0 (the
    building's dynamics and tracking terms do not depend on it: a service that receives the
    PV forecast separately builds the agent this way).
    """
    r_th = _positive(thermal_resistance, agent=name, name="thermal_resistance_c_per_kw")
    c_th = _positive(thermal_capacitance, agent=name, name="thermal_capacitance_kwh_per_c")
    eta = _positive(cop, agent=name, name="cop")
    minutes = _positive(interval_minutes, agent=name, name="interval_minutes")
    q = _positive(comfort_weight, agent=name, name="comfort_weight")
    r = _positive(effort_weight, agent=name, name="effort_weight")
    h = _positive(resource_weight, agent=name, name="resource_weight")
    sp = float(as_array(setpoint, agent=name, name="setpoint_c", ndim=0))
    theta = _series(ambient, agent=name, name="ambient_c")
    pv = np.zeros(1) if pv_excess is None else _series(pv_excess, agent=name, name="pv_excess_kwh")
    if horizon is not None:
        theta = _over(theta, horizon, agent=name, name="ambient_c")
        pv = _over(pv, horizon, agent=name, name="pv_excess_kwh")
    if np.any(pv < 0.0):
        raise InvalidMarketError(
            f"agent '{name}': pv_excess_kwh must be ≥ 0 (energy left after the base load)",
            agent=name,
            field="pv_excess_kwh",
            rule="range",
        )
    x0 = sp if initial is None else float(as_array(initial, agent=name, name="initial_c", ndim=0))
    a, b = thermal_model(thermal_resistance=r_th, thermal_capacitance=c_th, cop=eta, interval_minutes=minutes)
    offset = (1.0 - a) * theta
    return Agent(
        name=name,
        A=np.array([[a]]),
        B=np.array([[b]]),
        H=np.array([[h]]),
        R=np.array([[r]]),
        Q=q,  # type: ignore[arg-type]
        x0=np.array([x0]),
        supply=np.full(theta.size, pv[0]) if pv.size == 1 and theta.size > 1 else pv,
        x_ref=np.array([sp]),
        offset=offset[:, None] if (np.ndim(ambient) or horizon is not None) else offset,
    )


def building_from_dict(name: str, data: Any, *, horizon: int | None = None) -> Agent:
    """An Agent from a building description ``{...}`` (keys in :data:`BUILDING_KEYS`), as in a
    scenario's ``"building"`` object; with ``horizon`` N, as :func:`building_agent` (one number
    held over N intervals; ``pv_excess_kwh`` optional, a_i(t) = 0 without it)."""
    if not isinstance(data, dict):
        raise InvalidMarketError(
            f"agent '{name}': building must be an object", agent=name, field="building", rule="type"
        )
    unknown = sorted(set(data) - BUILDING_KEYS)
    if unknown:
        raise InvalidMarketError(
            f"agent '{name}': unknown building field(s) {', '.join(unknown)}",
            agent=name,
            field=unknown[0],
            rule="unknown_field",
        )
    for key in _REQUIRED:
        if key not in data and not (key == "pv_excess_kwh" and horizon is not None):
            raise InvalidMarketError(
                f"agent '{name}': building is missing {key}", agent=name, field=key, rule="required"
            )
    return building_agent(
        name,
        thermal_resistance=data["thermal_resistance_c_per_kw"],
        thermal_capacitance=data["thermal_capacitance_kwh_per_c"],
        cop=data["cop"],
        setpoint=data["setpoint_c"],
        ambient=data["ambient_c"],
        pv_excess=data.get("pv_excess_kwh"),
        comfort_weight=data["comfort_weight"],
        effort_weight=data["effort_weight"],
        resource_weight=data.get("resource_weight", 1.0),
        initial=data.get("initial_c"),
        interval_minutes=data.get("interval_minutes", 60.0),
        horizon=horizon,
    )
