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
currency/kWh²).  ``pv_excess`` is a_i(t), the rooftop PV energy left after the building's own
base load (kWh per interval); prices are then in currency/kWh.

The resource use is the paper's quadratic h(u) = H u², compared with a_i(t) in kWh, so it must
be energy per interval (kWh): the air conditioner's electricity u.  A quadratic equals u at one
point only, so by default H is calibrated on the building's operating schedule — the energy
ū(t) = (θ_amb(t) − x̄)Δt/(η R_th) that holds the setpoint over the ambient given —

    H = Σ_t |ū(t)| / Σ_t ū(t)²   (1/kWh),   i.e.  Σ_t h(ū(t)) = Σ_t |ū(t)|,

so that holding the setpoint, the resource use adds up to the electricity drawn (kWh), whatever
the interval length; each interval's h(ū(t)) = |ū(t)| · |ū(t)|/ū* is exact where ū(t) = ū* =
Σ ū²/Σ |ū| (the energy-weighted operating point; a constant ambient: h(ū) = ū exactly).  Away from
it the quadratic counts a change of cooling twice at the margin: the paper's model, not the
meter's.  ``resource_weight`` overrides H (1/kWh); a building whose ambient never differs from its
setpoint has no operating point and needs it (docs/infinite-horizon.md, "Units").

:func:`synthetic_days` generates D days of PV excess and ambient temperature (seeded) for a
receding-horizon run (:func:`solver.simulate_rolling`): the PV bell and the heatwave's diurnal
cycle of ``examples/make_microgrid.py`` (:func:`pv_bell`, :func:`diurnal_ambient`), scaled by a
day's clearness and shifted by a drifting daily mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidMarketError, refuse_unknown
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
    "supply_kwh",
    "pv_excess_kwh",  # the old name of supply_kwh, still read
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
    "supply_kwh",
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


def operating_energy(
    *, thermal_resistance: float, cop: float, setpoint: float, ambient: FloatArray, interval_minutes: float
) -> FloatArray:
    """ū(t) = (θ_amb(t) − x̄) Δt / (η R_th): the energy per interval (kWh) that holds the setpoint x̄
    (> 0 cools, < 0 heats), one value per ambient value."""
    dt = interval_minutes / 60.0
    return np.asarray((np.asarray(ambient, dtype=float) - setpoint) * dt / (cop * thermal_resistance))


def calibrated_resource_weight(name: str, operating_kwh: FloatArray) -> float:
    """H = Σ|ū| / Σū² (1/kWh): h(u) = H u² then sums to the electricity Σ|ū(t)| (kWh) over the
    operating schedule ū(t), and equals it at ū(t) = Σū²/Σ|ū|."""
    square = float(np.sum(np.square(operating_kwh)))
    if square < 1e-18:
        raise InvalidMarketError(
            f"agent '{name}': the ambient equals the setpoint, so the building draws no energy at its operating "
            "point and h(u) = H u² cannot be calibrated to kWh; give resource_weight (1/kWh)",
            agent=name,
            field="resource_weight",
            rule="operating_point",
        )
    return float(np.sum(np.abs(operating_kwh))) / square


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
    resource_weight: float | None = None,
    initial: float | None = None,
    interval_minutes: float = 60.0,
    horizon: int | None = None,
) -> Agent:
    """An Agent for one building (units: °C/kW, kWh/°C, –, °C, °C, kWh, see the module docstring).

    ``ambient`` is θ_amb(t) (°C), one number held constant or one value per interval;
    ``pv_excess`` is a_i(t) (kWh per interval; one number is held over the ambient's
    intervals); ``initial`` the indoor temperature x(0)
    (default the setpoint); ``comfort_weight`` q, ``effort_weight`` R, ``resource_weight`` H
    (1/kWh; default calibrated on the operating schedule, :func:`calibrated_resource_weight`).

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
    sp = float(as_array(setpoint, agent=name, name="setpoint_c", ndim=0))
    theta = _series(ambient, agent=name, name="ambient_c")
    if resource_weight is None:
        u0 = operating_energy(thermal_resistance=r_th, cop=eta, setpoint=sp, ambient=theta, interval_minutes=minutes)
        h = calibrated_resource_weight(name, u0)
    else:
        h = _positive(resource_weight, agent=name, name="resource_weight")
    pv = np.zeros(1) if pv_excess is None else _series(pv_excess, agent=name, name="supply_kwh")
    if horizon is not None:
        theta = _over(theta, horizon, agent=name, name="ambient_c")
        pv = _over(pv, horizon, agent=name, name="supply_kwh")
    if np.any(pv < 0.0):
        raise InvalidMarketError(
            f"agent '{name}': supply_kwh must be ≥ 0 (PV energy left after the base load)",
            agent=name,
            field="supply_kwh",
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


def renamed_supply(data: dict[str, Any], *, agent: str) -> dict[str, Any]:
    """A building description with its PV forecast under ``supply_kwh``: the old name
    ``pv_excess_kwh`` (files and requests written before the two were one) is moved there;
    giving both is refused."""
    if "pv_excess_kwh" not in data:
        return data
    if "supply_kwh" in data:
        raise InvalidMarketError(
            f"agent '{agent}': give supply_kwh only (pv_excess_kwh is its old name, still read from older files)",
            agent=agent,
            field="pv_excess_kwh",
            rule="unknown_field",
        )
    out = dict(data)
    out["supply_kwh"] = out.pop("pv_excess_kwh")
    return out


def building_from_dict(name: str, data: Any, *, horizon: int | None = None) -> Agent:
    """An Agent from a building description ``{...}`` (keys in :data:`BUILDING_KEYS`), as in a
    scenario's ``"building"`` object; with ``horizon`` N, as :func:`building_agent` (one number
    held over N intervals; ``supply_kwh`` optional, a_i(t) = 0 without it).  ``supply_kwh`` is
    the PV forecast a_i(t), the name the API and an agent's ``supply_kwh`` use; its old name
    ``pv_excess_kwh`` is still read (:func:`renamed_supply`)."""
    if not isinstance(data, dict):
        raise InvalidMarketError(
            f"agent '{name}': building must be an object", agent=name, field="building", rule="type"
        )
    refuse_unknown(data, BUILDING_KEYS, what="building field", agent=name)
    data = renamed_supply(data, agent=name)
    for key in _REQUIRED:
        if key not in data and not (key == "supply_kwh" and horizon is not None):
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
        pv_excess=data.get("supply_kwh"),
        comfort_weight=data["comfort_weight"],
        effort_weight=data["effort_weight"],
        resource_weight=data.get("resource_weight"),
        initial=data.get("initial_c"),
        interval_minutes=data.get("interval_minutes", 60.0),
        horizon=horizon,
    )


def pv_bell(hours: FloatArray, *, interval_hours: float = 1.0) -> FloatArray:
    """Clear-sky PV shape s ∈ [0, 1] of intervals starting at clock hours ``hours`` (0–24).

    s = max(0, sin(π (h + Δt/2 − 6) / 13)), evaluated at the interval's midpoint: production
    from 06:00 to 19:00, peak at 12:30 (the shape of ``examples/make_microgrid.py``).
    """
    return np.asarray(np.clip(np.sin(np.pi * (hours + 0.5 * interval_hours - 6.0) / 13.0), 0.0, None))


def diurnal_ambient(hours: FloatArray, *, mean_c: float | FloatArray = 30.0, swing_c: float = 6.0) -> FloatArray:
    """Ambient θ(h) = mean + swing · cos(2π (h − 15) / 24) (°C): coolest at 03:00, hottest at 15:00.

    The defaults are the heatwave of ``examples/make_microgrid.py`` (24 °C to 36 °C);
    ``mean_c`` may be one value per hour given (a drifting mean).
    """
    return np.asarray(mean_c + swing_c * np.cos(2.0 * np.pi * (hours - 15.0) / 24.0))


@dataclass(frozen=True)
class SyntheticDays:
    """D days of synthetic weather at Δt = ``interval_minutes``, K = 1440/Δt intervals a day.

    ``clearness`` κ_d (D,) the share of clear-sky PV on day d; ``day_factor`` (D·K,) κ_d at
    every interval (interval t lies in day t // K); ``ambient_c`` (D·K,) θ(t) in °C;
    ``pv_excess_kwh`` (n_b, D·K) a_i(t) = ā_i κ_d s(t) in kWh per interval, ā_i the
    building's clear-day peak.
    """

    interval_minutes: float
    clearness: FloatArray
    day_factor: FloatArray
    ambient_c: FloatArray
    pv_excess_kwh: FloatArray

    @property
    def intervals_per_day(self) -> int:
        return round(1440.0 / self.interval_minutes)


def synthetic_days(
    days: int,
    *,
    pv_peak_kwh: Any,
    interval_minutes: float = 60.0,
    start_hour: float = 0.0,
    mean_c: float = 30.0,
    swing_c: float = 6.0,
    drift_c: float = 1.0,
    min_clearness: float = 0.4,
    seed: int = 2024,
) -> SyntheticDays:
    """D = ``days`` days of PV excess and ambient temperature, deterministic for a ``seed``.

    Interval t (t = 0..D·K−1) starts at clock hour h(t) = (``start_hour`` + t Δt) mod 24.

    * PV: a_i(t) = ā_i κ_d s(h(t)) with ā_i = ``pv_peak_kwh[i]`` (kWh per interval on a clear
      day), s the bell of :func:`pv_bell` and the day's clearness κ_d ~ U(``min_clearness``, 1)
      (day-to-day cloud variation), d = t // K.
    * Ambient: θ(t) = :func:`diurnal_ambient` with swing ``swing_c`` around a daily mean that
      drifts as a random walk, m_0 = ``mean_c``, m_{d+1} = m_d + N(0, ``drift_c``²), interpolated
      linearly between the middles of the days (no jump at midnight).

    With ``drift_c = 0`` and every κ_d = 1 (``min_clearness = 1``) each day repeats day 0,
    which for ``start_hour = 0`` is the day of ``examples/make_microgrid.py`` (before its base load).
    """
    if isinstance(days, bool) or not isinstance(days, (int, np.integer)) or days < 1:
        raise InvalidMarketError(f"days must be a positive integer, got {days!r}", field="days", rule="range")
    minutes = float(as_array(interval_minutes, agent=None, name="interval_minutes", ndim=0))
    per_day = 1440.0 / minutes if minutes > 0.0 else 0.0
    if per_day < 1.0 or abs(per_day - round(per_day)) > 1e-9:
        raise InvalidMarketError(
            f"interval_minutes must divide a day (1440 minutes), got {minutes:g}",
            field="interval_minutes",
            rule="range",
        )
    peaks = np.atleast_1d(as_array(pv_peak_kwh, agent=None, name="pv_peak_kwh", ndim=int(np.ndim(pv_peak_kwh))))
    if peaks.ndim != 1 or np.any(peaks < 0.0):
        raise InvalidMarketError("pv_peak_kwh must be one number ≥ 0 per building", field="pv_peak_kwh", rule="range")
    if not 0.0 < min_clearness <= 1.0:
        raise InvalidMarketError(
            f"min_clearness must lie in (0, 1], got {min_clearness!r}", field="min_clearness", rule="range"
        )
    D, K, dt = int(days), round(per_day), minutes / 60.0
    rng = np.random.default_rng(seed)
    clearness = rng.uniform(min_clearness, 1.0, D)
    means = mean_c + np.concatenate([[0.0], np.cumsum(rng.normal(0.0, drift_c, D - 1))])
    elapsed = np.arange(D * K) * dt  # hours since the start
    hours = np.mod(start_hour + elapsed, 24.0)
    mean_t = np.interp(elapsed, 24.0 * (np.arange(D) + 0.5), means)
    day_factor = np.repeat(clearness, K)
    return SyntheticDays(
        interval_minutes=minutes,
        clearness=clearness,
        day_factor=day_factor,
        ambient_c=diurnal_ambient(hours, mean_c=mean_t, swing_c=swing_c),
        pv_excess_kwh=peaks[:, None] * (day_factor * pv_bell(hours, interval_hours=dt))[None, :],
    )
