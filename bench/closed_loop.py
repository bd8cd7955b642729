"""The closed loop of issue 30: a plant outside the service against the service's own day-ahead schedule.

    .venv/bin/python bench/closed_loop.py                     # both communities, 7 days, seed 0
    .venv/bin/python bench/closed_loop.py --quick             # 2 days, fewer buildings: a smoke run
    .venv/bin/python bench/closed_loop.py --community a --lookahead PT12H,PT24H --days 7 --seed 0
    .venv/bin/python bench/closed_loop.py --intraday none     # the day-ahead cases only
    .venv/bin/python bench/closed_loop.py --source /tmp/head  # the server from another tree

For each case a real ``microclear serve`` (SQLite, its embedded worker) runs on a clock read from a
file (``MICROCLEAR_CLOCK=file:…``) that this script advances.  The community's day-ahead schedule
(gate closure 12:00 local) clears each next local day by itself; the plant simulator here holds the
buildings' true dynamics and sends, through the HTTP API with each building's own token, what a
building's energy-management system would: every morning at 09:00 the PV and ambient forecasts of
the next day and of the lookahead beyond it, the indoor temperature measured at 06:00, and at 00:30
the meters of the day before.  After each gate closure it waits for the schedule's slot and its
run, and applies the run's firm inputs u (the delivery day's) to the true dynamics.  With
disturbances the true ambient differs from its forecast by an AR(1) error of σ = 0.5 °C per interval
(lag-one correlation 0.97), the true PV by an AR(1) factor of σ = 10 % (0.9), one weather for the
whole community, and each measurement carries σ = 0.1 °C noise.

The comparison is the perfect-foresight optimum: one clearing (``solver.clear``) of the true data
over the days plus two more (its own end then does not colour the days compared), from the true
x(0), with the matrices the service derives from each registration.  Over the days:

* the welfare gap, (W_opt − W_loop)/|W_opt|, W = −Σ_i Σ_t [q_i (x − x̄)² + R_i (u − ū_true(t))²]
  minus the grid's cost of the realised exchange (Σ_i a_i,true − H_i u_i² imported at π_t, exported
  at ρ_t); the closed loop's state at the last day's end is valued by the optimal continuation of
  the true data over the two more days (one more clearing from that state), so that a loop cannot
  gain by ending its week colder; the gap over the days alone is printed beside it;
* the maximum price (the stitched firm price curve against the optimum's), the rms price
  difference relative to the optimum's rms price;
* the demand Σ_i H_i u_i² in the last hour of each window against the same hour of the optimum
  (the worst day);
* the x(0) error: each run's x(0) against the true state at its window's start, in rms against the
  error of an ideal prediction from the same 06:00 measurement along the same forecasts (what the
  disturbances alone leave unknown; exactly 0 without them) — the target is the former within
  0.01 °C of the latter;
* the community's kept surplus (the statements' community balance) against the optimum's
  merchandising surplus.

Communities: (a) Berlin, 20 buildings, PT15M, a grid connection with a time-of-use import tariff
(0.27 EUR/kWh 22:00–06:00, 0.31 06:00–17:00, 0.39 17:00–22:00 local), export 0.08 EUR/kWh, a feeder
import limit of 5 kWh per quarter-hour, λ† = 0.35 EUR/kWh, without and with disturbances; (b) 6
buildings without a grid, supply-short (their PV and a shared 0.12 kWh per quarter-hour and building
from storage), without disturbances.  Cases: ``before`` (terminal stage, no lookahead) and ``after``
(terminal cost_to_go and each ``--lookahead``; PT0S: the cost-to-go alone).  The lookahead is sent
only when it is not PT0S.  One more case, ``after … + intraday PT1H`` (``--intraday``): beside
the day-ahead schedule a rolling one clears [h, h + 24 h) and the lookahead 5 minutes before each
hour h; the plant reports the indoor temperature at each quarter-hour boundary before a slot fires
(σ = 0.1 °C noise, drawn afresh) and applies each hour the latest run's inputs, and the 09:00
forecasts reach two days and the lookahead past the next midnight.  A benchmark: it reports every
target met or not and never stops at one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import numpy as np
from load import start_server, stop_servers
from numpy.typing import NDArray

import solver

FloatArray = NDArray[np.float64]

TOKEN = "bench-closed-loop-admin-token"
ZONE = ZoneInfo("Europe/Berlin")
LATITUDE, LONGITUDE = 52.52, 13.40  # Berlin
STEP = timedelta(minutes=15)
STEP_H = STEP.total_seconds() / 3600.0
PER_DAY = 96
#: the first delivery day (a Monday, away from the changes of daylight-saving time)
FIRST_DAY = date(2027, 4, 12)
#: the optimum covers the days and this many more
EXTRA_DAYS = 2
LAMBDA_DAGGER = 0.35
EXPORT_PRICE = 0.08
FEEDER_LIMIT_PER_20 = 5.0
TARIFF = ((0, 6, 0.27), (6, 17, 0.31), (17, 22, 0.39), (22, 24, 0.27))  # local hours → EUR/kWh
SIGMA_AMBIENT, RHO_AMBIENT = 0.5, 0.97  # °C, per interval
SIGMA_PV, RHO_PV = 0.10, 0.90  # relative, per interval
SIGMA_MEASURED = 0.1  # °C
B_SHARED_SUPPLY = 0.12  # kWh per quarter-hour and building, community (b)
#: the devices' weights, as the service's builders default them (solver.devices)
DEVICE_EFFORT, DEVICE_SOC_WEIGHT = 1e-3, 1e-4
BATTERY_EFFICIENCY, EV_EFFICIENCY = 0.95, 0.9


# --- the scenario: buildings, weather, tariff ---------------------------------------------------


@dataclass(frozen=True)
class Building:
    """One building's physical description (``BuildingSpec``) and its rooftop PV."""

    name: str
    r_th: float
    c_th: float
    cop: float
    setpoint: float
    initial: float
    comfort: float
    effort: float
    kwp: float
    base_kwh: float


@dataclass(frozen=True)
class Plant:
    """A building's true dynamics x(t+1) = a x + b u + (1 − a) θ(t) and its resource use H u²."""

    a: float
    b: float
    H: float
    R: float
    q: float
    setpoint: float

    def steady(self, ambient: FloatArray) -> FloatArray:
        """ū(t), the input holding the setpoint over the ambient θ(t)."""
        return np.asarray((1.0 - self.a) * (self.setpoint - ambient) / self.b)


@dataclass(frozen=True)
class BatteryUnit:
    """A home battery (``"battery"`` registration): capacity, charge and discharge power, initial state."""

    name: str
    capacity: float  # kWh
    power_kw: float
    initial: float  # kWh, also the state-of-charge weight's target

    def body(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "battery": {
                "capacity_kwh": self.capacity,
                "max_charge_kw": self.power_kw,
                "max_discharge_kw": self.power_kw,
                "initial_soc_kwh": self.initial,
            },
        }


@dataclass(frozen=True)
class EvUnit:
    """An EV (``"ev"`` registration) and its charging sessions, (arrival, departure, state of charge at
    arrival, target) with interval indices from the first delivery day's start."""

    name: str
    capacity: float  # kWh
    power_kw: float
    sessions: tuple[tuple[int, int, float, float], ...]

    def body(self) -> dict[str, Any]:
        return {"name": self.name, "ev": {"capacity_kwh": self.capacity, "max_charge_kw": self.power_kw}}


@dataclass
class Scenario:
    """A community's buildings and its true and forecast data from the first delivery day's start."""

    community: str
    days: int
    disturbed: bool
    buildings: list[Building]
    plants: list[Plant]
    starts: list[datetime]  # UTC start of each local day 1 … days + 4 (index 0: day 1)
    ambient_forecast: FloatArray  # (T,)
    ambient_true: FloatArray  # (T,)
    pv_forecast: FloatArray  # (n, T) a_i(t) as forecast
    pv_true: FloatArray  # (n, T)
    measurement_noise: FloatArray  # (days + 2, n): the 06:00 readings
    hourly_noise: FloatArray  # (T, n): the readings at each interval's end, with an intraday schedule
    import_price: FloatArray | None  # (T,) or None without a grid
    feeder_limit: float | None
    batteries: list[BatteryUnit] = field(default_factory=list)
    evs: list[EvUnit] = field(default_factory=list)

    @property
    def label(self) -> str:
        return self.community + ("+devices" if self.batteries or self.evs else "")

    @property
    def n(self) -> int:
        return len(self.buildings)

    def index(self, at: datetime) -> int:
        """The interval index of ``at`` from the first delivery day's start."""
        return int((at - self.starts[0]) / STEP)

    def day_slice(self, day: int) -> slice:
        """The intervals of delivery day ``day`` (1-based)."""
        return slice(self.index(self.starts[day - 1]), self.index(self.starts[day]))

    @property
    def compared(self) -> int:
        """The number of intervals of the days compared."""
        return self.index(self.starts[self.days])


def _local(day: date, hour: float = 0.0) -> datetime:
    """Local ``hour`` of ``day`` in Berlin, as UTC."""
    h, m = int(hour), round((hour - int(hour)) * 60)
    return datetime(day.year, day.month, day.day, h, m, tzinfo=ZONE).astimezone(UTC)


def _ar1(rng: np.random.Generator, size: int, sigma: float, rho: float) -> FloatArray:
    """A stationary AR(1) series of standard deviation sigma and lag-one correlation rho."""
    e = np.empty(size)
    e[0] = rng.normal(0.0, sigma)
    innovation = rng.normal(0.0, sigma * math.sqrt(1.0 - rho * rho), size)
    for k in range(1, size):
        e[k] = rho * e[k - 1] + innovation[k]
    return e


def clear_sky(times: Sequence[datetime]) -> FloatArray:
    """Global horizontal irradiance under a clear sky (W/m², Meinel's air-mass model) in Berlin."""
    out = np.zeros(len(times))
    phi = math.radians(LATITUDE)
    for k, t in enumerate(times):
        mid = t + STEP / 2
        doy = mid.timetuple().tm_yday
        decl = math.radians(23.44) * math.sin(2 * math.pi * (284 + doy) / 365.0)
        solar_hour = mid.hour + mid.minute / 60 + LONGITUDE / 15.0
        hour_angle = math.radians(15.0 * (solar_hour - 12.0))
        sin_elev = math.sin(phi) * math.sin(decl) + math.cos(phi) * math.cos(decl) * math.cos(hour_angle)
        if sin_elev > 0.01:
            out[k] = 1361.0 * sin_elev * 0.7 ** ((1.0 / sin_elev) ** 0.678)
    return out


def tariff(times: Sequence[datetime]) -> FloatArray:
    """π_t: the time-of-use import tariff by local hour."""
    out = np.empty(len(times))
    for k, t in enumerate(times):
        hour = t.astimezone(ZONE).hour
        out[k] = next(p for lo, hi, p in TARIFF if lo <= hour < hi)
    return out


def make_scenario(community: str, n: int, days: int, seed: int, *, disturbed: bool, devices: bool = False) -> Scenario:
    """The buildings and data of community ``a`` or ``b`` (the same buildings and forecasts for a
    seed whether disturbed or not; disturbed, the truth differs from the forecasts); with
    ``devices``, two batteries and two EVs beside the same buildings (:func:`make_devices`)."""
    rng = np.random.default_rng([seed, ord(community)])
    total_days = days + EXTRA_DAYS + 2  # the lookahead of the last window and a margin
    starts = [_local(FIRST_DAY + timedelta(days=k)) for k in range(total_days + 1)]
    T = int((starts[-1] - starts[0]) / STEP)
    times = [starts[0] + k * STEP for k in range(T)]
    local_hours = np.array(
        [(t.astimezone(ZONE) - _local(t.astimezone(ZONE).date())).total_seconds() / 3600 for t in times]
    )
    day_of = np.array([int((t - starts[0]) / timedelta(days=1)) for t in times])
    means = 9.0 + np.cumsum(rng.normal(0.0, 1.2, total_days + 1))
    swings = rng.uniform(4.0, 6.5, total_days + 1)
    frac = local_hours / 24.0
    mean = means[day_of] * (1 - frac) + means[day_of + 1] * frac
    swing = swings[day_of] * (1 - frac) + swings[day_of + 1] * frac
    ambient = mean + swing * np.cos(2 * np.pi * (local_hours - 15.0) / 24.0)
    clearness = rng.uniform(0.35, 1.0, total_days + 1)
    sky = clear_sky(times) * clearness[day_of]
    buildings = []
    for i in range(n):
        r_th = float(rng.uniform(3.4, 4.8))
        c_th = float(rng.uniform(9.0, 16.0))
        setpoint = float(np.round(rng.uniform(20.0, 21.5), 1))
        buildings.append(
            Building(
                name=f"{community}{i + 1:02d}",
                r_th=r_th,
                c_th=c_th,
                cop=float(rng.uniform(3.0, 4.0)),
                setpoint=setpoint,
                initial=float(np.round(setpoint + rng.uniform(-0.5, 0.5), 2)),
                comfort=float(rng.uniform(0.02, 0.05)),
                effort=float(rng.uniform(0.4, 0.8)),
                kwp=float(rng.uniform(4.0, 8.0)),
                base_kwh=float(rng.uniform(0.05, 0.10)),
            )
        )
    pv = np.array([np.maximum(b.kwp * sky / 1000.0 * 0.8 * STEP_H - b.base_kwh, 0.0) for b in buildings])
    if community == "b":
        pv = pv + B_SHARED_SUPPLY
    amb_error = _ar1(rng, T, SIGMA_AMBIENT, RHO_AMBIENT)
    pv_factor = 1.0 + _ar1(rng, T, SIGMA_PV, RHO_PV)
    noise = rng.normal(0.0, SIGMA_MEASURED, (days + 2, n))
    hourly = np.random.default_rng([seed, ord(community), 1]).normal(0.0, SIGMA_MEASURED, (T, n))
    if community == "b":
        pv_true = np.maximum((pv - B_SHARED_SUPPLY) * pv_factor, 0.0) + B_SHARED_SUPPLY
    else:
        pv_true = np.maximum(pv * pv_factor, 0.0)
    mean_ambient = float(np.mean(ambient[: days * PER_DAY]))
    plants = [plant_of(b, mean_ambient) for b in buildings]
    grid = community == "a"
    return Scenario(
        community=community,
        days=days,
        disturbed=disturbed,
        buildings=buildings,
        plants=plants,
        starts=starts,
        ambient_forecast=ambient,
        ambient_true=ambient + amb_error if disturbed else ambient.copy(),
        pv_forecast=pv,
        pv_true=pv_true if disturbed else pv.copy(),
        measurement_noise=noise if disturbed else np.zeros_like(noise),
        hourly_noise=hourly if disturbed else np.zeros_like(hourly),
        import_price=tariff(times) if grid else None,
        feeder_limit=FEEDER_LIMIT_PER_20 * n / 20.0 if grid else None,
        **(make_devices(community, seed, starts) if devices else {}),
    )


def make_devices(community: str, seed: int, starts: list[datetime]) -> dict[str, Any]:
    """Two batteries (8–13.5 kWh, 2.5 kW, starting at 3–6 kWh) and two EVs (60 kWh, 3.7 kW): one
    plugged in every evening 18:00 → 07:00 (18–24 kWh at arrival, 10 kWh more at departure), one
    every day 09:00 → 16:00 (25–30 kWh, 7 kWh more), local time, over every day of the scenario."""
    rng = np.random.default_rng([seed, ord(community), 2])
    batteries = [
        BatteryUnit(
            f"{community}-battery{k + 1}",
            capacity=float(np.round(rng.uniform(8.0, 13.5), 1)),
            power_kw=2.5,
            initial=float(np.round(rng.uniform(3.0, 6.0), 1)),
        )
        for k in range(2)
    ]
    first = starts[0]
    evening, daytime = [], []
    for d in range(len(starts) - 2):
        day = FIRST_DAY + timedelta(days=d)
        soc = float(np.round(rng.uniform(18.0, 24.0), 1))
        arrive, leave = _local(day, 18.0), _local(day + timedelta(days=1), 7.0)
        evening.append((int((arrive - first) / STEP), int((leave - first) / STEP), soc, soc + 10.0))
        soc = float(np.round(rng.uniform(25.0, 30.0), 1))
        arrive, leave = _local(day, 9.0), _local(day, 16.0)
        daytime.append((int((arrive - first) / STEP), int((leave - first) / STEP), soc, soc + 7.0))
    evs = [
        EvUnit(f"{community}-ev1", 60.0, 3.7, tuple(evening)),
        EvUnit(f"{community}-ev2", 60.0, 3.7, tuple(daytime)),
    ]
    return {"batteries": batteries, "evs": evs}


def plant_of(b: Building, ambient_c: float) -> Plant:
    """The building's model as the service derives it from its registration (ambient_c one number)."""
    agent = solver.building_agent(
        b.name,
        thermal_resistance=b.r_th,
        thermal_capacitance=b.c_th,
        cop=b.cop,
        setpoint=b.setpoint,
        ambient=ambient_c,
        comfort_weight=b.comfort,
        effort_weight=b.effort,
        initial=b.initial,
        interval_minutes=STEP.total_seconds() / 60,
    )
    return Plant(
        a=float(agent.A[0, 0]),
        b=float(agent.B[0, 0]),
        H=float(agent.H[0, 0]),
        R=float(agent.R[0, 0]),
        q=float(agent.q or 0.0),
        setpoint=b.setpoint,
    )


def registration(b: Building, ambient_c: float) -> dict[str, Any]:
    """The building's POST /communities/{cid}/agents body."""
    return {
        "name": b.name,
        "building": {
            "thermal_resistance_c_per_kw": b.r_th,
            "thermal_capacitance_kwh_per_c": b.c_th,
            "cop": b.cop,
            "setpoint_c": b.setpoint,
            "ambient_c": ambient_c,
            "initial_c": b.initial,
            "comfort_weight": b.comfort,
            "effort_weight": b.effort,
        },
    }


# --- the perfect-foresight optimum ---------------------------------------------------------------


@dataclass
class Trajectory:
    """What happened (or the optimum): per building the inputs and states, the prices per interval."""

    u: FloatArray  # (n, T)
    x: FloatArray  # (n, T + 1)
    prices: FloatArray  # (T,), NaN where no firm price
    surplus: float  # the community's kept surplus over the days compared, EUR
    seconds: float = 0.0
    #: per device: a battery's (charge, discharge) (T, 2), an EV's charge (T,), kWh per interval
    dev_u: dict[str, FloatArray] = field(default_factory=dict)
    #: per battery its state of charge (T + 1,), kWh
    dev_x: dict[str, FloatArray] = field(default_factory=dict)


def true_market(
    s: Scenario, x0: FloatArray, lo: int, hi: int, *, forecast: bool = False, dev_x0: dict[str, float] | None = None
) -> solver.Market:
    """The market of the true data (the forecasts with ``forecast``) over the intervals lo … hi − 1
    from the states x0, with the plants' own matrices (stage terminal); the devices as the service
    builds them (``solver.battery_agent``, ``solver.ev_agent``), each battery from ``dev_x0`` (default
    its initial state; its target the initial state), an EV's session under way at lo from ``dev_x0``."""
    T = hi - lo
    agents = device_agents(s, lo, hi, dev_x0 or {})
    ambient = s.ambient_forecast if forecast else s.ambient_true
    for b, p, pv, start in zip(s.buildings, s.plants, s.pv_forecast if forecast else s.pv_true, x0, strict=True):
        agents.append(
            solver.Agent(
                name=b.name,
                A=np.array([[p.a]]),
                B=np.array([[p.b]]),
                H=np.array([[p.H]]),
                R=np.array([[p.R]]),
                Q=p.q,  # type: ignore[arg-type]
                x0=np.array([start]),
                supply=pv[lo:hi],
                x_ref=np.array([p.setpoint]),
                offset=((1.0 - p.a) * ambient[lo:hi])[:, None],
            )
        )
    grid = None
    if s.import_price is not None:
        grid = solver.GridConnection(
            import_price=s.import_price[lo:hi],
            export_price=np.full(T, EXPORT_PRICE),
            import_limit=np.full(T, s.feeder_limit),
        )
    return solver.Market(agents=tuple(agents), horizon=T, price_threshold=LAMBDA_DAGGER, grid=grid)


def device_agents(s: Scenario, lo: int, hi: int, dev_x0: dict[str, float]) -> list[solver.Agent]:
    """The devices of :func:`true_market` over lo … hi − 1."""
    T, minutes = hi - lo, STEP.total_seconds() / 60
    out = [
        solver.battery_agent(
            b.name,
            horizon=T,
            capacity_kwh=b.capacity,
            max_charge_kw=b.power_kw,
            max_discharge_kw=b.power_kw,
            initial_soc_kwh=dev_x0.get(b.name, b.initial),
            target_soc_kwh=b.initial,
            interval_minutes=minutes,
        )
        for b in s.batteries
    ]
    for ev in s.evs:
        sessions = [
            {
                "arrival": a - lo,
                "departure": d - lo,
                "soc_at_arrival_kwh": dev_x0[ev.name] if a < lo and ev.name in dev_x0 else soc,
                "target_soc_kwh": target,
            }
            for a, d, soc, target in ev.sessions
            if d > lo and a < hi
        ]
        out.append(
            solver.ev_agent(
                ev.name,
                horizon=T,
                capacity_kwh=ev.capacity,
                max_charge_kw=ev.power_kw,
                sessions=sessions,
                interval_minutes=minutes,
            )
        )
    return out


def clear_true(
    s: Scenario, x0: FloatArray, lo: int, hi: int, *, forecast: bool = False, dev_x0: dict[str, float] | None = None
) -> Trajectory:
    """One clearing of :func:`true_market` (the devices' arrays over lo … hi − 1 only)."""
    market = true_market(s, x0, lo, hi, forecast=forecast, dev_x0=dev_x0)
    t0 = time.perf_counter()
    result = solver.clear(market)
    seconds = time.perf_counter() - t0
    by_name = {o.name: o for o in result.agents}
    u = np.array([by_name[b.name].inputs[:, 0] for b in s.buildings])
    x = np.array([by_name[b.name].states[:, 0] for b in s.buildings])
    dev_u: dict[str, FloatArray] = {b.name: np.asarray(by_name[b.name].inputs) for b in s.batteries}
    dev_u.update({ev.name: np.asarray(by_name[ev.name].resource_use) for ev in s.evs})
    dev_x = {b.name: np.asarray(by_name[b.name].states[:, 0]) for b in s.batteries}
    compared = max(0, min(s.compared, hi) - lo)
    surplus = 0.0 if result.grid is None else float(np.sum(result.grid.merchandising_surplus[:compared]))
    prices = np.asarray(result.prices)
    return Trajectory(u=u, x=x, prices=prices, surplus=surplus, seconds=seconds, dev_u=dev_u, dev_x=dev_x)


def optimum(s: Scenario) -> Trajectory:
    """The perfect-foresight optimum: the true data over the days and EXTRA_DAYS more, from the true x(0)."""
    return clear_true(s, np.array([b.initial for b in s.buildings]), 0, s.index(s.starts[s.days + EXTRA_DAYS]))


# --- the closed loop through the service ---------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One closed-loop run: a community, its terminal cost and lookahead, with or without disturbances."""

    community: str
    terminal: str
    lookahead: str
    disturbed: bool
    intraday: str = ""  # a rolling schedule's `every` beside the day-ahead one ("": none)

    @property
    def label(self) -> str:
        if self.terminal == "stage" and self.lookahead == "PT0S" and not self.intraday:
            return "before"
        label = "after " + ("cost_to_go" if self.lookahead == "PT0S" else self.lookahead)
        return label + (f" + intraday {self.intraday}" if self.intraday else "")

    @property
    def after(self) -> bool:
        return self.label != "before"


def lookahead_intervals(text: str) -> int:
    """The number of quarter-hours of an ISO 8601 duration PTnH, PTnM, PTnHmM or PT0S."""
    body = text.upper()
    if not body.startswith("PT"):
        raise ValueError(f"lookahead {text!r}: give PTnH, PTnM or PT0S")
    body, hours, minutes = body[2:], 0, 0
    if "H" in body:
        h, body = body.split("H", 1)
        hours = int(h)
    if body.endswith("M"):
        minutes = int(body[:-1])
    elif body not in ("", "0S"):
        raise ValueError(f"lookahead {text!r}: give PTnH, PTnM or PT0S")
    total = timedelta(hours=hours, minutes=minutes)
    if total % STEP:
        raise ValueError(f"lookahead {text!r} is not a whole number of quarter-hours")
    return int(total / STEP)


class Clock:
    """The server's clock: an instant in a file, replaced atomically."""

    def __init__(self, path: Path, at: datetime) -> None:
        self.path = path
        self.set(at)

    def set(self, at: datetime) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(at.isoformat(), encoding="utf-8")
        tmp.replace(self.path)


class ServiceError(RuntimeError):
    def __init__(self, status: int, text: str) -> None:
        super().__init__(f"HTTP {status}: {text[:400]}")
        self.status = status
        self.text = text


class Api:
    """The HTTP API on loopback: the admin's token by default, a building's own when given."""

    def __init__(self, url: str) -> None:
        self.http = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=300)

    def call(self, method: str, path: str, *, token: str | None = None, **kwargs: Any) -> Any:
        headers = {} if token is None else {"Authorization": f"Bearer {token}"}
        r = self.http.request(method, path, headers=headers, **kwargs)
        if r.status_code >= 400:
            raise ServiceError(r.status_code, r.text)
        return r.json() if r.content else None

    def close(self) -> None:
        self.http.close()


def _until(what: str, check: Callable[[], Any], timeout: float = 600.0, every: float = 0.1) -> Any:
    """Poll ``check`` until it returns something truthy; None after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every)
    print(f"    timed out waiting for {what}", flush=True)
    return None


def _iso(at: datetime) -> str:
    return at.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _parse(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


@dataclass
class RunInfo:
    """What the plant read of one delivery day's run."""

    day: int
    run_id: int | None
    status: str
    start: int = -1  # the index of the window's first interval
    measured: int | None = None  # the index of the measurement its x(0) was predicted from
    noise: FloatArray | None = None  # (n,) that measurement's noise
    x0: FloatArray | None = None  # (n,)
    x0_sources: list[str] = field(default_factory=list)
    terminal_price: float | None = None
    interval_count: int = 0
    solver_seconds: float | None = None
    predicted: FloatArray | None = None  # (n, delivery + 1): the run's states over its delivery


@dataclass
class Loop:
    """The closed loop of one case."""

    case: Case
    trajectory: Trajectory | None
    runs: list[RunInfo]  # the day-ahead runs
    notes: list[str]
    wall_seconds: float
    statement: dict[str, Any] | None = None
    alerts: dict[str, int] = field(default_factory=dict)
    applied: list[RunInfo] = field(default_factory=list)  # the runs whose inputs the plant applied


def _schedule_of(run: dict[str, Any], ids: list[int], n_day: int) -> FloatArray:
    """The run's firm inputs u over the delivery day, per building (in ``ids`` order)."""
    by_id = {a["agent_id"]: a for a in run["agents"]}
    return np.array([[u[0] for u in by_id[aid]["inputs"][:n_day]] for aid in ids])


@dataclass
class _Operated:
    """What the plant holds while it operates one community: the server, the buildings' ids and
    tokens, the true trajectory so far and the firm price of every interval it applied."""

    s: Scenario
    api: Api
    clock: Clock
    cid: int
    sid: int
    ids: list[int]
    tokens: list[str]
    ahead: int
    notes: list[str]
    u: FloatArray  # (n, T)
    x: FloatArray  # (n, T + 1)
    firm_run: NDArray[np.int64]  # (T,), −1 where no run was applied
    firm_price: FloatArray  # (T,)
    runs: list[RunInfo] = field(default_factory=list)
    applied: list[RunInfo] = field(default_factory=list)
    devices: dict[str, int] = field(default_factory=dict)  # a device's agent id by its name
    dev_u: dict[str, FloatArray] = field(default_factory=dict)  # as Trajectory.dev_u
    dev_x: dict[str, FloatArray] = field(default_factory=dict)  # as Trajectory.dev_x

    def agent(self, i: int) -> str:
        return f"/communities/{self.cid}/agents/{self.ids[i]}"

    def put_meters(self, day: int) -> None:
        """The meters of delivery day ``day`` (true PV − H u²), each building with its own token."""
        s, sl = self.s, self.s.day_slice(day)
        for i, p in enumerate(s.plants):
            metered = s.pv_true[i, sl] - p.H * self.u[i, sl] ** 2
            body = {"start": _iso(s.starts[day - 1]), "values": metered.tolist(), "unit": "kWh"}
            self.api.call(
                "PUT", f"/communities/{self.cid}/agents/{self.ids[i]}/metered", token=self.tokens[i], json=body
            )

    def put_state(self, k: int, noise: FloatArray) -> None:
        """The indoor temperature measured at the start of interval ``k`` (the true x plus ``noise``)."""
        at = self.s.starts[0] + k * STEP
        measured = self.x[:, k] + noise
        for i in range(self.s.n):
            body = {"at": _iso(at), "indoor_c": float(measured[i])}
            self.api.call("PUT", f"{self.agent(i)}/state", token=self.tokens[i], json=body)

    def put_forecasts(self, lo: int, hi: int) -> None:
        """The PV and ambient forecasts of the intervals lo … hi − 1."""
        s, start = self.s, _iso(self.s.starts[0] + lo * STEP)
        for i in range(s.n):
            pv = {"start": start, "values": s.pv_forecast[i, lo:hi].tolist(), "unit": "kWh"}
            self.api.call(
                "PUT", f"/communities/{self.cid}/agents/{self.ids[i]}/forecast", token=self.tokens[i], json=pv
            )
            amb = {"start": start, "values": s.ambient_forecast[lo:hi].tolist()}
            self.api.call(
                "PUT", f"/communities/{self.cid}/agents/{self.ids[i]}/ambient", token=self.tokens[i], json=amb
            )

    def apply(self, info: RunInfo, lo: int, hi: int) -> None:
        """Apply the firm inputs of ``info``'s run over lo … hi − 1 (from its window's start) to the
        true dynamics; without a run the buildings hold their setpoints."""
        s, n = self.s, hi - lo
        sl = slice(lo, hi)
        if info.status == "succeeded" and info.run_id is not None:
            run = self.api.call("GET", f"/clearings/{info.run_id}?include=schedules")
            self.u[:, sl] = _schedule_of(run, self.ids, n)
            self.firm_run[sl] = info.run_id
            self.firm_price[sl] = run["prices"][:n]
            by_id = {r["agent_id"]: r for r in run["agents"]}
            info.predicted = np.array([[v[0] for v in by_id[aid]["states"][: n + 1]] for aid in self.ids])
            for bat in s.batteries:
                self.dev_u[bat.name][sl] = np.array(by_id[self.devices[bat.name]]["inputs"][:n])
            for ev in s.evs:
                self.dev_u[ev.name][sl] = by_id[self.devices[ev.name]]["resource_use"][:n]
            self.applied.append(info)
        else:
            self.notes.append(f"{_iso(s.starts[0] + lo * STEP)}: no firm schedule ({info.status}); setpoints held")
            self.u[:, sl] = np.array([p.steady(s.ambient_forecast[sl]) for p in s.plants])
            for arr in self.dev_u.values():  # the devices idle
                arr[sl] = 0.0
        for bat in s.batteries:  # x(t+1) = x(t) + η u_c − u_d / η
            ub, xb = self.dev_u[bat.name], self.dev_x[bat.name]
            for k in range(lo, hi):
                xb[k + 1] = xb[k] + BATTERY_EFFICIENCY * ub[k, 0] - ub[k, 1] / BATTERY_EFFICIENCY
        a = np.array([p.a for p in s.plants])
        b = np.array([p.b for p in s.plants])
        for k in range(lo, hi):
            self.x[:, k + 1] = a * self.x[:, k] + b * self.u[:, k] + (1.0 - a) * s.ambient_true[k]

    def gate(self, day: int) -> RunInfo:
        """The day-ahead gate of delivery day ``day`` (12:00 the day before): its slot's run."""
        self.clock.set(_local(FIRST_DAY + timedelta(days=day - 2), 12.0) + timedelta(seconds=5))
        info = _await_slot(self.api, self.cid, self.sid, self.s, self.s.starts[day - 1], day, self.ids)
        n_day = self.s.day_slice(day).stop - self.s.day_slice(day).start
        if info.status == "succeeded" and info.interval_count != n_day + self.ahead:
            self.notes.append(
                f"day {day}: run {info.run_id} solved {info.interval_count} intervals, not {n_day + self.ahead}"
            )
        self.runs.append(info)
        return info


def closed_loop(s: Scenario, case: Case, workdir: Path, source: Path | None = None) -> Loop:
    """Operate the community for ``s.days`` days on a real server, the plant answering its schedules."""
    t_wall = time.perf_counter()
    ahead = lookahead_intervals(case.lookahead)
    notes: list[str] = []
    clock = Clock(workdir / "clock", _local(FIRST_DAY - timedelta(days=1), 8.0))
    env = {
        "MICROCLEAR_CLOCK": f"file:{clock.path}",
        "MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.1",
        "MICROCLEAR_RATE_LIMIT_PER_SECOND": "100000",
        "MICROCLEAR_RATE_LIMIT_BURST": "100000",
    }
    if source is not None:  # the server's code from another tree (e.g. a `git archive` of a commit)
        env["PYTHONPATH"] = str(source)
    procs, url = start_server(workdir, TOKEN, env)
    api = Api(url)
    try:
        body: dict[str, Any] = {
            "name": f"closed-loop-{s.community}-{case.label}",
            "horizon": PER_DAY,
            "price_threshold": LAMBDA_DAGGER,
            "resolution": "PT15M",
            "start": _iso(s.starts[0]),
            "timezone": "Europe/Berlin",
            "currency": "EUR",
            "terminal": case.terminal,
        }
        if ahead:
            body["lookahead"] = case.lookahead
        if s.feeder_limit is not None:
            body["grid"] = {"import_price": None, "export_price": EXPORT_PRICE, "import_limit_kwh": s.feeder_limit}
        try:
            cid = int(api.call("POST", "/communities", json=body)["id"])
        except ServiceError as exc:
            if ahead and exc.status == 422 and "lookahead" in exc.text:
                notes.append("the service refused `lookahead` (422): not supported by this version; case skipped")
                return Loop(case, None, [], notes, time.perf_counter() - t_wall)
            raise
        if s.import_price is not None:
            series = {"start": _iso(s.starts[0]), "values": s.import_price.tolist(), "unit": "EUR/kWh"}
            api.call("PUT", f"/communities/{cid}/grid/series/import_price", json=series)
        mean_ambient = float(np.mean(s.ambient_forecast[: s.days * PER_DAY]))
        ids: list[int] = []
        tokens: list[str] = []
        for b, p in zip(s.buildings, s.plants, strict=True):
            created = api.call("POST", f"/communities/{cid}/agents", json=registration(b, mean_ambient))
            ids.append(int(created["id"]))
            tokens.append(str(created["token"]))
            served = (created["A"][0][0], created["B"][0][0], created["H"][0][0])
            if not np.allclose(served, (p.a, p.b, p.H), rtol=1e-9, atol=0.0):
                notes.append(f"{b.name}: the service's (A, B, H) = {served} differ from the plant's model")
        devices: dict[str, int] = {}
        units: list[BatteryUnit | EvUnit] = [*s.batteries, *s.evs]
        for unit in units:
            created = api.call("POST", f"/communities/{cid}/agents", json=unit.body())
            devices[unit.name] = int(created["id"])
            if isinstance(unit, EvUnit):  # its sessions, known ahead
                when = [
                    {
                        "arrival": _iso(s.starts[0] + a * STEP),
                        "departure": _iso(s.starts[0] + d * STEP),
                        "soc_at_arrival_kwh": soc,
                        "target_soc_kwh": target,
                    }
                    for a, d, soc, target in unit.sessions
                ]
                path = f"/communities/{cid}/agents/{devices[unit.name]}/sessions"
                api.call("PUT", path, token=str(created["token"]), json={"sessions": when})
        sid = int(
            api.call("POST", f"/communities/{cid}/schedules", json={"kind": "day_ahead", "gate_closure": "12:00"})["id"]
        )
        T = s.ambient_true.size
        op = _Operated(
            s=s,
            api=api,
            clock=clock,
            cid=cid,
            sid=sid,
            ids=ids,
            tokens=tokens,
            ahead=ahead,
            notes=notes,
            u=np.full((s.n, T), np.nan),
            x=np.full((s.n, T + 1), np.nan),
            firm_run=np.full(T, -1, dtype=np.int64),
            firm_price=np.full(T, np.nan),
            devices=devices,
            dev_u={b.name: np.zeros((T, 2)) for b in s.batteries} | {ev.name: np.zeros(T) for ev in s.evs},
            dev_x={b.name: np.full(T + 1, b.initial) for b in s.batteries},
        )
        op.x[:, 0] = [b.initial for b in s.buildings]
        if case.intraday:
            _operate_intraday(op, case.intraday)
        else:
            _operate_day_ahead(op)
        span = {"from": _iso(s.starts[0]), "to": _iso(s.starts[s.days])}
        curve = api.call("GET", f"/communities/{cid}/prices", params=span)
        prices = np.array([np.nan if p["price"] is None else float(p["price"]) for p in curve["intervals"]])
        if np.isnan(prices).any():
            notes.append(f"{int(np.isnan(prices).sum())} intervals without a firm price")
        statement = api.call("GET", f"/communities/{cid}/statements", params=span)
        balance = float(statement["community"]["balance"])
        _check_firm(op, curve)
        alerts: dict[str, int] = {}
        for alert in api.call("GET", f"/communities/{cid}/alerts", params={"limit": 1000}):
            alerts[alert["kind"]] = alerts.get(alert["kind"], 0) + 1
            if str(alert["kind"]).startswith("slot_"):
                notes.append(f"alert {alert['kind']} at {alert['at']}: {alert['detail']}")
        trajectory = Trajectory(u=op.u, x=op.x, prices=prices, surplus=balance, dev_u=op.dev_u, dev_x=op.dev_x)
        wall = time.perf_counter() - t_wall
        return Loop(case, trajectory, op.runs, notes, wall, statement["community"], alerts, applied=op.applied)
    finally:
        api.close()
        stop_servers(procs)


def _operate_day_ahead(op: _Operated) -> None:
    """Each day: 00:30 the meters of the day before, 06:00 the indoor temperature, 09:00 the next
    day's forecasts and its lookahead, 12:00 the gate; the plant applies the run's delivery day."""
    s = op.s
    for d in range(s.days + 2):
        local_day = FIRST_DAY + timedelta(days=d - 1)
        if d >= 2:
            op.clock.set(_local(local_day, 0.5))
            op.put_meters(d - 1)
        if d == s.days + 1:
            break
        if d >= 1:
            at = _local(local_day, 6.0)
            op.clock.set(at + timedelta(seconds=5))
            op.put_state(s.index(at), s.measurement_noise[d])
        op.clock.set(_local(local_day, 9.0))
        op.put_forecasts(s.index(s.starts[d]), s.index(s.starts[d + 1]) + op.ahead)
        info = op.gate(d + 1)
        if d >= 1:
            info.measured, info.noise = s.index(_local(local_day, 6.0)), s.measurement_noise[d]
        sl = s.day_slice(d + 1)
        op.apply(info, sl.start, sl.stop)


def _operate_intraday(op: _Operated, every: str) -> None:
    """The day-ahead schedule and, beside it, a rolling one that clears [h, h + 24 h) plus the
    lookahead at every ``every`` boundary h, ``lead`` 5 minutes before it; the plant measures the
    indoor temperature at each interval boundary before a slot fires and applies each rolling run's
    first ``every`` (the latest run before an interval began is its firm one).  The forecasts
    (09:00) then reach two days and the lookahead past the next midnight, as far as a rolling window
    of the next morning looks; meters and gate as in the day-ahead loop."""
    s, step = op.s, lookahead_intervals(every)
    op.clock.set(_local(FIRST_DAY - timedelta(days=1), 9.0))
    op.put_forecasts(0, s.index(s.starts[2]) + op.ahead)
    op.gate(1)
    op.clock.set(s.starts[0] - timedelta(hours=1))
    spec = {"kind": "rolling", "every": every, "lead": "PT5M", "window": "PT24H"}
    rid = int(op.api.call("POST", f"/communities/{op.cid}/schedules", json=spec)["id"])
    gates = {s.index(_local(FIRST_DAY + timedelta(days=d - 1), 12.0)): d + 1 for d in range(1, s.days + 1)}
    meters = {s.index(s.starts[d]) + 2: d for d in range(1, s.days)}  # 00:30 of the day after
    forecasts = {s.index(_local(FIRST_DAY + timedelta(days=d - 1), 9.0)): d for d in range(1, s.days + 1)}
    for k in range(0, s.compared, step):
        for j in range(max(k - step, 0), k):  # the events since the last slot, in time order
            if j in meters:
                op.clock.set(s.starts[0] + j * STEP)
                op.put_meters(meters[j])
            if j in forecasts:
                op.clock.set(s.starts[0] + j * STEP)
                d = forecasts[j]
                op.put_forecasts(s.index(s.starts[d]), s.index(s.starts[d + 2]) + op.ahead)
            if j in gates:
                op.gate(gates[j])
        if k > 0:
            op.clock.set(s.starts[0] + k * STEP - timedelta(minutes=14))
            op.put_state(k - 1, s.hourly_noise[k - 1])
        start = s.starts[0] + k * STEP
        op.clock.set(start - timedelta(minutes=5) + timedelta(seconds=5))
        day = 1 + next(d for d in range(s.days) if k < s.index(s.starts[d + 1]))
        info = _await_slot(op.api, op.cid, rid, s, start, day, op.ids)
        if k > 0:
            info.measured, info.noise = k - 1, s.hourly_noise[k - 1]
        op.apply(info, k, min(k + step, s.compared))
    op.clock.set(s.starts[s.days] - timedelta(minutes=10))  # the operation ends: no slot is left unfired
    op.api.call("PATCH", f"/communities/{op.cid}/schedules/{rid}", json={"paused": True})
    op.clock.set(s.starts[s.days] + timedelta(minutes=30))
    op.put_meters(s.days)


def _await_slot(api: Api, cid: int, sid: int, s: Scenario, start: datetime, day: int, ids: list[int]) -> RunInfo:
    """Wait for schedule ``sid``'s slot of the window starting at ``start`` (in delivery day
    ``day``) and for its run to finish."""

    def slot() -> dict[str, Any] | None:
        for row in api.call("GET", f"/communities/{cid}/schedules/{sid}/slots"):
            if _parse(row["window_start"]) == start:
                return dict(row)
        return None

    k = s.index(start)
    decided = _until(f"the slot of {_iso(start)}", slot)
    if decided is None:
        return RunInfo(day, None, "no slot", k)
    if decided["run_id"] is None:
        problem = decided.get("problem") or {}
        return RunInfo(day, None, f"slot {decided['action']}: {problem.get('detail', '')[:200]}", k)
    run_id = int(decided["run_id"])

    def finished() -> dict[str, Any] | None:
        run = api.call("GET", f"/clearings/{run_id}?include=schedules")
        return dict(run) if run["status"] in ("succeeded", "failed") else None

    run = _until(f"run {run_id}", finished)
    if run is None:
        return RunInfo(day, run_id, "unfinished", k)
    if run["status"] != "succeeded":
        detail = (run.get("failure") or {}).get("detail", "")
        return RunInfo(day, run_id, f"failed: {str(detail)[:200]}", k)
    by_id = {a["agent_id"]: a for a in run["agents"]}
    return RunInfo(
        day=day,
        run_id=run_id,
        status="succeeded",
        start=k,
        x0=np.array([by_id[aid]["states"][0][0] for aid in ids]),
        x0_sources=[str(by_id[aid]["x0_source"]) for aid in ids],
        terminal_price=(run.get("terminal") or {}).get("price"),
        interval_count=int(run["window"]["interval_count"]),
        solver_seconds=(run.get("solver") or {}).get("seconds"),
    )


def _check_firm(op: _Operated, curve: dict[str, Any]) -> None:
    """The price curve of every interval is the delivery price of the run the plant applied there
    (none of a lookahead's)."""
    points = curve["intervals"]
    wrong_run = [k for k in range(op.s.compared) if op.firm_run[k] >= 0 and points[k]["run_id"] != op.firm_run[k]]
    if wrong_run:
        op.notes.append(
            f"{len(wrong_run)} intervals of the price curve are not the applied run's, first {wrong_run[0]}"
        )
    ok = [k for k in range(op.s.compared) if op.firm_run[k] >= 0 and points[k]["run_id"] == op.firm_run[k]]
    if not np.allclose([points[k]["price"] for k in ok], op.firm_price[ok], rtol=0, atol=1e-12):
        op.notes.append("the price curve differs from the applied runs' delivery prices")


# --- the metrics and the report -------------------------------------------------------------------


def forecast_week_gap(s: Scenario, opt: Trajectory) -> float:
    """The welfare gap (end state valued, as :func:`metrics`) of a schedule that knew the whole
    week's forecasts and nothing else: one clearing of the forecast ambient and PV over the days and
    EXTRA_DAYS more from the true x(0), applied open-loop to the true plant.  What the forecast
    errors cost a schedule that is never corrected within its horizon."""
    end = s.index(s.starts[s.days + EXTRA_DAYS])
    T = s.compared
    plan = clear_true(s, np.array([b.initial for b in s.buildings]), 0, end, forecast=True)
    a = np.array([p.a for p in s.plants])
    b = np.array([p.b for p in s.plants])
    x = np.empty((s.n, T + 1))
    x[:, 0] = [bd.initial for bd in s.buildings]
    for k in range(T):
        x[:, k + 1] = a * x[:, k] + b * plan.u[:, k] + (1.0 - a) * s.ambient_true[k]
    tail = clear_true(s, x[:, T], T, end)
    w = welfare(s, plan.u[:, :T], x) + welfare(s, tail.u, tail.x, T, end)
    w_opt = welfare(s, opt.u, opt.x, 0, end)
    return (w_opt - w) / abs(welfare(s, opt.u, opt.x))


def costs(
    s: Scenario,
    u: FloatArray,
    x: FloatArray,
    lo: int = 0,
    hi: int | None = None,
    dev_u: dict[str, FloatArray] | None = None,
    dev_x: dict[str, FloatArray] | None = None,
) -> FloatArray:
    """(Σ_i Σ_t q_i (x − x̄)², Σ_i Σ_t R_i (u − ū_true)², Σ_t π_t g_t − ρ_t y_t, the devices') over the
    intervals lo … hi − 1 (default: the days compared) of a trajectory whose buildings' arrays start at
    lo, g_t and y_t the import and export of the realised net energy Σ_i a_i,true(t) − H_i u_i(t)² − the
    devices' use; the devices' arrays (:class:`Trajectory`) count from the first interval, their cost
    is :func:`device_cost`."""
    hi = s.compared if hi is None else hi
    k = hi - lo
    comfort = effort = grid = 0.0
    for i, p in enumerate(s.plants):
        ubar = p.steady(s.ambient_true[lo:hi])
        comfort += float(np.sum(p.q * (x[i, :k] - p.setpoint) ** 2))
        effort += float(np.sum(p.R * (u[i, :k] - ubar) ** 2))
    devices, use = 0.0, np.zeros(k)
    if dev_u is not None and dev_x is not None:
        devices, use = device_cost(s, dev_u, dev_x, lo, hi)
    if s.import_price is not None:
        H = np.array([p.H for p in s.plants])[:, None]
        net = np.sum(s.pv_true[:, lo:hi] - H * u[:, :k] ** 2, axis=0) - use
        grid = float(np.sum(s.import_price[lo:hi] * np.maximum(-net, 0.0) - EXPORT_PRICE * np.maximum(net, 0.0)))
    return np.array([comfort, effort, grid, devices])


def ev_soc(ev: EvUnit, charge: FloatArray) -> FloatArray:
    """The EV's state of charge at each interval edge 0 … len(charge) while plugged in (NaN while away):
    each session from its state at arrival, x(t + 1) = x(t) + η_c u(t)."""
    soc = np.full(charge.size + 1, np.nan)
    for a, d, start, _ in ev.sessions:
        if a >= charge.size:
            break
        stop = min(d, charge.size)
        soc[a : stop + 1] = start + EV_EFFICIENCY * np.concatenate([[0.0], np.cumsum(charge[a:stop])])
    return soc


def device_cost(
    s: Scenario, dev_u: dict[str, FloatArray], dev_x: dict[str, FloatArray], lo: int, hi: int
) -> tuple[float, FloatArray]:
    """The devices' cost over lo … hi − 1 and their electricity per interval, the arrays counted from the
    first interval: a battery's w (u_c² + u_d²) + q (x − x₀)², an EV's w u² + q (x − x_ref)² while
    plugged in (x_ref = max(target, state at arrival), as ``solver.devices`` sets it)."""
    total, use = 0.0, np.zeros(hi - lo)
    for b in s.batteries:
        ub, xb = dev_u[b.name][lo:hi], dev_x[b.name][lo:hi]
        total += float(np.sum(DEVICE_EFFORT * ub**2) + np.sum(DEVICE_SOC_WEIGHT * (xb - b.initial) ** 2))
        use += ub[:, 0] - ub[:, 1]
    for ev in s.evs:
        charge = dev_u[ev.name]
        soc = ev_soc(ev, charge[:hi])
        for a, d, start, target in ev.sessions:
            t0, t1 = max(a, lo), min(d, hi)
            if t0 < t1:
                ref = min(ev.capacity, max(target, start))
                total += float(np.sum(DEVICE_EFFORT * charge[t0:t1] ** 2))
                total += float(np.sum(DEVICE_SOC_WEIGHT * (soc[t0:t1] - ref) ** 2))
        use += charge[lo:hi]
    return total, use


def welfare(
    s: Scenario,
    u: FloatArray,
    x: FloatArray,
    lo: int = 0,
    hi: int | None = None,
    dev_u: dict[str, FloatArray] | None = None,
    dev_x: dict[str, FloatArray] | None = None,
) -> float:
    """W = −(comfort + effort + grid cost + the devices' cost) of :func:`costs`."""
    return -float(np.sum(costs(s, u, x, lo, hi, dev_u, dev_x)))


def prediction_sigma(p: Plant, k: int) -> float:
    """The standard deviation of the error of an ideal k-interval prediction of the indoor temperature
    from a measurement (σ = 0.1 °C) along the forecast ambient (its AR(1) error σ = 0.5 °C)."""
    j = np.arange(k)
    w = (1.0 - p.a) * p.a ** (k - 1 - j)
    corr = RHO_AMBIENT ** np.abs(j[:, None] - j[None, :])
    return math.sqrt(SIGMA_MEASURED**2 * p.a ** (2 * k) + SIGMA_AMBIENT**2 * float(w @ corr @ w))


@dataclass
class Metrics:
    welfare_gap: float  # the closed loop's end state valued by the optimal continuation over EXTRA_DAYS
    welfare_gap_days: float  # over the days alone
    cost_difference: FloatArray  # closed loop − optimum over the days: comfort, effort, grid cost (EUR)
    max_closed: float
    max_optimum: float
    max_day: int  # the delivery day of the closed loop's highest price
    max_day_optimum: float  # the optimum's highest price on that day
    rms_relative: float
    last_hour: float  # the worst day's relative deviation of the last hour's demand
    last_hour_day: int
    x0_rms: float  # rms of x(0) − x_true over the buildings and the windows after the first, °C
    x0_max: float  # its largest magnitude (the first window too), °C
    ideal_rms: float  # the same of an ideal prediction from the same measurement and forecasts, °C
    ideal_max: float
    x0_vs_ideal: float  # max |x(0) error − the ideal prediction's error|, °C
    x0_3sigma: float  # 3σ of an ideal prediction's error from 06:00 to midnight (its statistics), °C
    surplus_closed: float
    surplus_optimum: float
    runs_ok: int
    runs: int
    applied: int  # the runs whose inputs the plant applied
    ev_sessions: tuple[int, int]  # the EV sessions that ended within the days at their target, of all that ended
    sources: dict[str, int]
    mean_terminal_price: float | None
    end_state: float  # mean over the buildings of x(T) closed loop − optimum at the last day's end, °C
    predicted_vs_true: float  # max |x the run predicted − x true| over the delivery days, °C
    wall_seconds: float

    @property
    def max_gap(self) -> float:
        return (self.max_closed - self.max_optimum) / self.max_optimum


def metrics(s: Scenario, loop: Loop, opt: Trajectory) -> Metrics:
    cl = loop.trajectory
    assert cl is not None
    T = s.compared
    end = s.index(s.starts[s.days + EXTRA_DAYS])
    w_cl = welfare(s, cl.u, cl.x, dev_u=cl.dev_u, dev_x=cl.dev_x)
    w_opt = welfare(s, opt.u, opt.x, dev_u=opt.dev_u, dev_x=opt.dev_x)
    socs = {ev.name: ev_soc(ev, cl.dev_u[ev.name][:T]) for ev in s.evs}
    at_end = {b.name: float(cl.dev_x[b.name][T]) for b in s.batteries}
    at_end.update({name: float(soc[T]) for name, soc in socs.items() if not np.isnan(soc[T])})
    tail = clear_true(s, cl.x[:, T], T, end, dev_x0=at_end)
    stitched_u = {k: np.concatenate([v[:T], tail.dev_u[k]]) for k, v in cl.dev_u.items()}
    stitched_x = {k: np.concatenate([v[:T], tail.dev_x[k]]) for k, v in cl.dev_x.items()}
    w_cl_valued = w_cl + welfare(s, tail.u, tail.x, T, end, stitched_u, stitched_x)
    w_opt_valued = welfare(s, opt.u, opt.x, 0, end, opt.dev_u, opt.dev_x)
    sessions = [(ev, d, target) for ev in s.evs for _, d, _, target in ev.sessions if d <= T]
    met = sum(bool(socs[ev.name][d] >= target - 1e-6) for ev, d, target in sessions)
    lam_cl, lam_opt = cl.prices[:T], opt.prices[:T]
    ok = ~np.isnan(lam_cl)
    rms = math.sqrt(float(np.mean((lam_cl[ok] - lam_opt[ok]) ** 2))) / math.sqrt(float(np.mean(lam_opt**2)))
    H = np.array([p.H for p in s.plants])[:, None]
    worst, worst_day = 0.0, 0
    for day in range(1, s.days + 1):
        sl = s.day_slice(day)
        last = slice(sl.stop - 4, sl.stop)
        e_cl = float(np.sum(H * cl.u[:, last] ** 2))
        e_opt = float(np.sum(H * opt.u[:, last] ** 2))
        dev = e_cl / e_opt - 1.0
        if abs(dev) >= abs(worst):
            worst, worst_day = dev, day
    k_max = int(np.nanargmax(lam_cl))
    max_day = next(day for day in range(1, s.days + 1) if s.day_slice(day).start <= k_max < s.day_slice(day).stop)
    first, errors, ideals, lengths = [0.0], [], [], [0]
    sources: dict[str, int] = {}
    for info in loop.applied:
        if info.start >= T or info.x0 is None:
            continue
        for src in info.x0_sources:
            sources[src] = sources.get(src, 0) + 1
        k_start = info.start
        err = info.x0 - cl.x[:, k_start]
        if info.measured is None:  # from the registration: the true x(0)
            first.append(float(np.max(np.abs(err))))
            continue
        m, noise = info.measured, info.noise
        assert noise is not None
        lengths.append(k_start - m)
        ideal = np.array(
            [
                p.a ** (k_start - m) * noise[i]
                + sum(
                    p.a ** (k_start - 1 - j) * (1 - p.a) * (s.ambient_forecast[j] - s.ambient_true[j])
                    for j in range(m, k_start)
                )
                for i, p in enumerate(s.plants)
            ]
        )
        errors.append(err)
        ideals.append(ideal)
    e = np.concatenate(errors) if errors else np.zeros(1)
    e_ideal = np.concatenate(ideals) if ideals else np.zeros(1)
    k = max(lengths)  # the longest prediction from a measurement (06:00 → 24:00 day-ahead)
    sigma3 = 3.0 * max(prediction_sigma(p, k) for p in s.plants) if s.disturbed else 0.0
    done = [r for r in loop.runs if r.day <= s.days]
    prices = [r.terminal_price for r in done if r.terminal_price is not None]
    drift = [0.0]
    for r in loop.applied:
        if r.predicted is not None and r.start < T:
            hi = min(r.start + r.predicted.shape[1], T + 1)
            drift.append(float(np.max(np.abs(r.predicted[:, : hi - r.start] - cl.x[:, r.start : hi]))))
    return Metrics(
        welfare_gap=(w_opt_valued - w_cl_valued) / abs(w_opt),
        welfare_gap_days=(w_opt - w_cl) / abs(w_opt),
        cost_difference=costs(s, cl.u, cl.x, dev_u=cl.dev_u, dev_x=cl.dev_x)
        - costs(s, opt.u, opt.x, dev_u=opt.dev_u, dev_x=opt.dev_x),
        ev_sessions=(met, len(sessions)),
        max_closed=float(np.nanmax(lam_cl)),
        max_optimum=float(np.max(lam_opt)),
        max_day=max_day,
        max_day_optimum=float(np.max(lam_opt[s.day_slice(max_day)])),
        rms_relative=rms,
        last_hour=worst,
        last_hour_day=worst_day,
        x0_rms=float(np.sqrt(np.mean(e**2))),
        x0_max=max(float(np.max(np.abs(e))), *first),
        ideal_rms=float(np.sqrt(np.mean(e_ideal**2))),
        ideal_max=float(np.max(np.abs(e_ideal))),
        x0_vs_ideal=float(np.max(np.abs(e - e_ideal))),
        x0_3sigma=sigma3,
        surplus_closed=cl.surplus,
        surplus_optimum=opt.surplus,
        runs_ok=sum(r.status == "succeeded" for r in done),
        runs=s.days,
        applied=len(loop.applied),
        sources=sources,
        mean_terminal_price=float(np.mean(prices)) if prices else None,
        end_state=float(np.mean(cl.x[:, T] - opt.x[:, T])),
        predicted_vs_true=max(drift),
        wall_seconds=loop.wall_seconds,
    )


@dataclass(frozen=True)
class Target:
    """One target of issue 30: a metric, the bound it must meet and where it applies."""

    key: str
    text: str
    check: Callable[[Metrics], bool]


def targets_a(disturbed: bool) -> list[Target]:
    if disturbed:
        return [
            Target("welfare", "|·| ≤ 3 %", lambda m: abs(m.welfare_gap) <= 0.03),
            Target("max", "|·| ≤ 15 %", lambda m: abs(m.max_gap) <= 0.15),
            Target("last", "|·| ≤ 20 %", lambda m: abs(m.last_hour) <= 0.20),
            Target("x0", "rms ≤ ideal + 0.01", lambda m: m.x0_rms <= m.ideal_rms + 0.01),
        ]
    return [
        Target("welfare", "|·| ≤ 1 %", lambda m: abs(m.welfare_gap) <= 0.01),
        Target("max", "|·| ≤ 5 %", lambda m: abs(m.max_gap) <= 0.05),
        Target("rms", "≤ 0.10", lambda m: m.rms_relative <= 0.10),
        Target("last", "|·| ≤ 20 %", lambda m: abs(m.last_hour) <= 0.20),
        Target("x0", "rms ≤ ideal + 0.01", lambda m: m.x0_rms <= m.ideal_rms + 0.01),
    ]


ROWS: list[tuple[str, str, Callable[[Metrics], str]]] = [
    ("welfare", "welfare gap vs optimum (end state valued)", lambda m: f"{100 * m.welfare_gap:+.2f} %"),
    ("", "  welfare gap over the days alone", lambda m: f"{100 * m.welfare_gap_days:+.2f} %"),
    (
        "",
        "  Δ cost: comfort / effort / grid / devices (EUR)",
        lambda m: " / ".join(f"{v:+.0f}" for v in m.cost_difference),
    ),
    ("max", "max price: closed loop − optimum", lambda m: f"{100 * m.max_gap:+.1f} %"),
    ("", "  max price closed loop / optimum", lambda m: f"{m.max_closed:.3f} / {m.max_optimum:.3f}"),
    ("", "  on the loop's max day: optimum's max", lambda m: f"d{m.max_day}: {m.max_day_optimum:.3f}"),
    ("rms", "rms price difference / optimum rms", lambda m: f"{m.rms_relative:.3f}"),
    ("last", "last-hour demand vs optimum, worst day", lambda m: f"{100 * m.last_hour:+.1f} % (d{m.last_hour_day})"),
    ("x0", "x(0) error, rms / max (°C)", lambda m: f"{m.x0_rms:.3f} / {m.x0_max:.3f}"),
    ("", "  an ideal prediction's error, rms / max", lambda m: f"{m.ideal_rms:.3f} / {m.ideal_max:.3f}"),
    ("", "  x(0) error − ideal prediction's, max", lambda m: f"{m.x0_vs_ideal:.1e} °C"),
    ("", "  3σ of an ideal prediction (its longest)", lambda m: f"{m.x0_3sigma:.3f} °C"),
    ("", "  a run's x vs the true x where applied, max", lambda m: f"{m.predicted_vs_true:.3f} °C"),
    ("", "x at the last day's end − optimum's, mean", lambda m: f"{m.end_state:+.3f} °C"),
    ("", "kept surplus: statements / optimum", lambda m: f"{m.surplus_closed:.2f} / {m.surplus_optimum:.2f}"),
    ("", "day-ahead runs succeeded", lambda m: f"{m.runs_ok}/{m.runs}"),
    ("", "runs the plant applied", lambda m: f"{m.applied}"),
    ("", "EV sessions at their target when they left", lambda m: f"{m.ev_sessions[0]}/{m.ev_sessions[1]}"),
    ("", "wall time of the closed loop", lambda m: f"{m.wall_seconds:.0f} s"),
    (
        "",
        "mean λ̄ of the cost-to-go (EUR/kWh)",
        lambda m: "–" if m.mean_terminal_price is None else f"{m.mean_terminal_price:.3f}",
    ),
]


def table(title: str, cases: list[Case], results: dict[Case, Metrics | None], targets: list[Target]) -> list[str]:
    """The metrics of ``cases`` side by side, each target beside its metric (✓ met, ✗ not)."""
    by_key = {t.key: t for t in targets}
    head = ["metric", "target", *[c.label for c in cases]]
    lines = []
    for key, name, show in ROWS:
        row = [name, by_key[key].text if key in by_key else ""]
        for c in cases:
            m = results.get(c)
            if m is None:
                row.append("n/a")
                continue
            mark = ""
            if key in by_key:
                mark = " ✓" if by_key[key].check(m) else " ✗"
            row.append(show(m) + mark)
        lines.append(row)
    widths = [max(len(r[j]) for r in [head, *lines]) for j in range(len(head))]
    out = [title, "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    out.append("  ".join("-" * w for w in widths))
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in lines]
    return out


def server_errors(log: Path, keep: int = 3) -> list[str]:
    """The server log's last distinct errors, one line each (its message and the exception's last line)."""
    if not log.exists():
        return []
    found: list[str] = []
    for line in log.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if not isinstance(record, dict) or record.get("level") not in ("error", "critical"):
            continue
        exc = [x.strip() for x in str(record.get("exc", "")).strip().splitlines() if x.strip()]
        raised = [
            k for k, x in enumerate(exc) if not x.startswith(("File ", "^", "~")) and ("Error" in x or "Exception" in x)
        ]
        what = " ".join(exc[raised[-1] : raised[-1] + 3]) if raised else (exc[-1] if exc else "")
        text = f"{str(record.get('msg', '')).strip()}: {what}"[:300]
        if text not in found:
            found.append(text)
    return found[-keep:]


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), cpu)
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--days", type=int, default=7, help="delivery days operated (default 7)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--community",
        choices=("a", "b", "b+devices", "both", "all"),
        default="all",
        help="a, b, b+devices (b's buildings with two batteries and two EVs), both (a and b) or all (default)",
    )
    p.add_argument(
        "--lookahead",
        default="PT12H,PT24H",
        help="the after cases' lookaheads, comma-separated (PT0S: the cost-to-go terminal alone); default PT12H,PT24H",
    )
    p.add_argument(
        "--intraday",
        default="PT1H",
        help="add a case with the first lookahead other than PT0S and a rolling schedule every this often "
        "beside the day-ahead one (default PT1H; none: no such case)",
    )
    p.add_argument("--quick", action="store_true", help="2 days, 6 and 3 buildings, the first lookahead only")
    p.add_argument(
        "--source",
        type=Path,
        help="run the server from this source tree (e.g. `git archive HEAD | tar -x -C DIR`), default this repository",
    )
    args = p.parse_args()
    lookaheads = [t.strip().upper() for t in args.lookahead.split(",") if t.strip()]
    for t in lookaheads:
        lookahead_intervals(t)
    days, sizes = args.days, {"a": 20, "b": 6}
    if args.quick:
        days, sizes, lookaheads = 2, {"a": 6, "b": 3}, lookaheads[:1]
    lookaheads = ["PT0S" if lookahead_intervals(t) == 0 else t for t in lookaheads]
    intraday = "" if args.intraday.strip().lower() == "none" else args.intraday.strip().upper()
    if intraday and (lookahead_intervals(intraday) == 0 or PER_DAY % lookahead_intervals(intraday)):
        p.error(f"--intraday {args.intraday}: give a whole number of quarter-hours that divides a day, or none")
    communities = {"both": ["a", "b"], "all": ["a", "b", "b+devices"]}.get(args.community, [args.community])
    started = datetime.now(UTC)
    print(
        f"closed loop (issue 30), {started:%Y-%m-%d %H:%M} UTC, {machine()}; {days} days from {FIRST_DAY}, "
        f"seed {args.seed}" + ("" if args.source is None else f"; server from {args.source}")
    )
    report: list[str] = []
    verdicts: list[tuple[str, bool]] = []
    t_all = time.perf_counter()
    for com in communities:
        n = sizes[com[0]]
        variants = [False, True] if com == "a" else [False]
        for disturbed in variants:
            s = make_scenario(com[0], n, days, args.seed, disturbed=disturbed, devices=com == "b+devices")
            opt = optimum(s)
            what = "with disturbances" if disturbed else "without disturbances"
            print(
                f"[{com}] {n} buildings, {what}: optimum over {days + EXTRA_DAYS} days in {opt.seconds:.1f} s",
                flush=True,
            )
            cases = [Case(com, "stage", "PT0S", disturbed)] + [
                Case(com, "cost_to_go", t, disturbed) for t in lookaheads
            ]
            if intraday:  # with the first lookahead that is not PT0S
                ahead = next((t for t in lookaheads if t != "PT0S"), "PT0S")
                cases.append(Case(com, "cost_to_go", ahead, disturbed, intraday))
            results: dict[Case, Metrics | None] = {}
            notes: list[str] = []
            for case in cases:
                with tempfile.TemporaryDirectory(prefix="closed-loop-") as tmp:
                    try:
                        loop = closed_loop(s, case, Path(tmp), args.source)
                    except (ServiceError, httpx.HTTPError, SystemExit) as exc:
                        errors = "".join(f"\n      | {line}" for line in server_errors(Path(tmp) / "serve.log"))
                        loop = Loop(case, None, [], [f"the closed loop stopped: {exc}{errors}"], 0.0)
                results[case] = None if loop.trajectory is None else metrics(s, loop, opt)
                notes += [f"{case.label}: {note}" for note in loop.notes]
                m = results[case]
                sources = "" if m is None else ", x(0): " + ", ".join(f"{k} {v}" for k, v in sorted(m.sources.items()))
                alerts = ", ".join(f"{k} {v}" for k, v in sorted(loop.alerts.items())) or "none"
                print(f"  {case.label}: {loop.wall_seconds:.0f} s{sources}; alerts: {alerts}", flush=True)
            grid = f"grid, feeder {s.feeder_limit:g} kWh/qh" if s.feeder_limit is not None else "no grid"
            units = f", {len(s.batteries)} batteries, {len(s.evs)} EVs" if s.batteries or s.evs else ""
            title = f"community ({com}): {n} buildings{units}, {grid}, {what}"
            targets = targets_a(disturbed) if com == "a" else []
            report += ["", *table(title, cases, results, targets)]
            if disturbed:
                report.append(
                    "  a schedule that knew the week's forecasts, never corrected (one clearing of the forecasts over "
                    f"{days + EXTRA_DAYS} days, open loop): welfare gap {100 * forecast_week_gap(s, opt):+.2f} %"
                )
            report += [f"  note: {note}" for note in notes]
            for case in cases:
                m = results[case]
                if not case.after:
                    continue
                if com == "a":
                    for t in targets:
                        short = "disturbed" if disturbed else "undisturbed"
                        verdicts.append((f"(a) {case.label} {short}: {t.key} {t.text}", m is not None and t.check(m)))
                else:
                    before = results[cases[0]]
                    if m is None or before is None:
                        verdicts.append((f"({com}) {case.label}: rms price difference 3× smaller", False))
                        continue
                    ratio = before.rms_relative / m.rms_relative
                    report.append(
                        f"  ({com}) rms price difference, before / {case.label}: {before.rms_relative:.3f} / "
                        f"{m.rms_relative:.3f} = {ratio:.2f}× (target ≥ 3×) {'✓' if ratio >= 3 else '✗'}"
                    )
                    verdicts.append(
                        (f"({com}) {case.label}: rms price difference {ratio:.2f}× smaller, ≥ 3×", ratio >= 3)
                    )
    print("\n".join(report))
    print()
    print(f"total {time.perf_counter() - t_all:.0f} s")
    met = [v for v, ok in verdicts if ok]
    missed = [v for v, ok in verdicts if not ok]
    print(f"targets met ({len(met)}/{len(verdicts)}): " + ("; ".join(met) or "none"))
    print(f"targets not met ({len(missed)}/{len(verdicts)}): " + ("; ".join(missed) or "none"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
