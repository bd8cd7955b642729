"""The closed loop of issue 30: a plant outside the service against the service's own day-ahead schedule.

    .venv/bin/python bench/closed_loop.py                     # both communities, 7 days, seed 0
    .venv/bin/python bench/closed_loop.py --quick             # 2 days, fewer buildings: a smoke run
    .venv/bin/python bench/closed_loop.py --community a --lookahead PT12H,PT24H --days 7 --seed 0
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
only when it is not PT0S.  A benchmark: it reports every target met or not and never stops at one.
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
    measurement_noise: FloatArray  # (days + 2, n)
    import_price: FloatArray | None  # (T,) or None without a grid
    feeder_limit: float | None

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


def make_scenario(community: str, n: int, days: int, seed: int, *, disturbed: bool) -> Scenario:
    """The buildings and data of community ``a`` or ``b`` (the same buildings and forecasts for a
    seed whether disturbed or not; disturbed, the truth differs from the forecasts)."""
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
        import_price=tariff(times) if grid else None,
        feeder_limit=FEEDER_LIMIT_PER_20 * n / 20.0 if grid else None,
    )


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


def true_market(s: Scenario, x0: FloatArray, lo: int, hi: int, *, forecast: bool = False) -> solver.Market:
    """The market of the true data (the forecasts with ``forecast``) over the intervals lo … hi − 1
    from the states x0, with the plants' own matrices (stage terminal)."""
    T = hi - lo
    agents = []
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


def clear_true(s: Scenario, x0: FloatArray, lo: int, hi: int, *, forecast: bool = False) -> Trajectory:
    """One clearing of :func:`true_market`."""
    market = true_market(s, x0, lo, hi, forecast=forecast)
    t0 = time.perf_counter()
    result = solver.clear(market)
    seconds = time.perf_counter() - t0
    u = np.array([o.inputs[:, 0] for o in result.agents])
    x = np.array([o.states[:, 0] for o in result.agents])
    compared = max(0, min(s.compared, hi) - lo)
    surplus = 0.0 if result.grid is None else float(np.sum(result.grid.merchandising_surplus[:compared]))
    return Trajectory(u=u, x=x, prices=np.asarray(result.prices), surplus=surplus, seconds=seconds)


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

    @property
    def label(self) -> str:
        if self.terminal == "stage" and self.lookahead == "PT0S":
            return "before"
        return "after " + ("cost_to_go" if self.lookahead == "PT0S" else self.lookahead)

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
    runs: list[RunInfo]
    notes: list[str]
    wall_seconds: float
    statement: dict[str, Any] | None = None
    alerts: dict[str, int] = field(default_factory=dict)


def _schedule_of(run: dict[str, Any], ids: list[int], n_day: int) -> FloatArray:
    """The run's firm inputs u over the delivery day, per building (in ``ids`` order)."""
    by_id = {a["agent_id"]: a for a in run["agents"]}
    return np.array([[u[0] for u in by_id[aid]["inputs"][:n_day]] for aid in ids])


def closed_loop(s: Scenario, case: Case, workdir: Path, source: Path | None = None) -> Loop:
    """Operate the community for ``s.days`` days on a real server, the plant answering its schedules."""
    t_wall = time.perf_counter()
    ahead = lookahead_intervals(case.lookahead)
    notes: list[str] = []
    runs: list[RunInfo] = []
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
        sid = int(
            api.call("POST", f"/communities/{cid}/schedules", json={"kind": "day_ahead", "gate_closure": "12:00"})["id"]
        )
        T = s.ambient_true.size
        a = np.array([p.a for p in s.plants])
        bb = np.array([p.b for p in s.plants])
        H = np.array([p.H for p in s.plants])
        u = np.full((s.n, T), np.nan)
        x = np.full((s.n, T + 1), np.nan)
        x[:, 0] = [b.initial for b in s.buildings]
        for d in range(s.days + 2):
            local_day = FIRST_DAY + timedelta(days=d - 1)
            if d >= 2:  # the meters of day d − 1, after its midnight
                clock.set(_local(local_day, 0.5))
                sl = s.day_slice(d - 1)
                for i in range(s.n):
                    metered = s.pv_true[i, sl] - H[i] * u[i, sl] ** 2
                    body = {"start": _iso(s.starts[d - 2]), "values": metered.tolist(), "unit": "kWh"}
                    api.call("PUT", f"/communities/{cid}/agents/{ids[i]}/metered", token=tokens[i], json=body)
            if d == s.days + 1:
                break
            if d >= 1:  # the indoor temperature measured at 06:00
                at = _local(local_day, 6.0)
                clock.set(at + timedelta(seconds=5))
                measured = x[:, s.index(at)] + s.measurement_noise[d]
                for i in range(s.n):
                    body = {"at": _iso(at), "indoor_c": float(measured[i])}
                    api.call("PUT", f"/communities/{cid}/agents/{ids[i]}/state", token=tokens[i], json=body)
            clock.set(_local(local_day, 9.0))  # the forecasts of the next day and its lookahead
            k0 = s.index(s.starts[d])
            k1 = s.index(s.starts[d + 1]) + ahead
            for i in range(s.n):
                pv = {"start": _iso(s.starts[d]), "values": s.pv_forecast[i, k0:k1].tolist(), "unit": "kWh"}
                api.call("PUT", f"/communities/{cid}/agents/{ids[i]}/forecast", token=tokens[i], json=pv)
                amb = {"start": _iso(s.starts[d]), "values": s.ambient_forecast[k0:k1].tolist()}
                api.call("PUT", f"/communities/{cid}/agents/{ids[i]}/ambient", token=tokens[i], json=amb)
            clock.set(_local(local_day, 12.0) + timedelta(seconds=5))  # the gate closes: the schedule fires
            info = _await_day(api, cid, sid, s, d + 1, ids)
            runs.append(info)
            sl = s.day_slice(d + 1)
            n_day = sl.stop - sl.start
            if info.status == "succeeded" and info.run_id is not None:
                run = api.call("GET", f"/clearings/{info.run_id}?include=schedules")
                u[:, sl] = _schedule_of(run, ids, n_day)
                by_id = {r["agent_id"]: r for r in run["agents"]}
                info.predicted = np.array([[v[0] for v in by_id[aid]["states"][: n_day + 1]] for aid in ids])
                if info.interval_count != n_day + ahead:
                    notes.append(
                        f"day {d + 1}: run {info.run_id} solved {info.interval_count} intervals, not {n_day + ahead}"
                    )
            else:
                notes.append(f"day {d + 1}: no firm schedule ({info.status}); the buildings held their setpoints")
                u[:, sl] = np.array([p.steady(s.ambient_forecast[sl]) for p in s.plants])
            for k in range(sl.start, sl.stop):
                x[:, k + 1] = a * x[:, k] + bb * u[:, k] + (1.0 - a) * s.ambient_true[k]
        span = {"from": _iso(s.starts[0]), "to": _iso(s.starts[s.days])}
        curve = api.call("GET", f"/communities/{cid}/prices", params=span)
        prices = np.array([np.nan if p["price"] is None else float(p["price"]) for p in curve["intervals"]])
        if np.isnan(prices).any():
            notes.append(f"{int(np.isnan(prices).sum())} intervals without a firm price")
        statement = api.call("GET", f"/communities/{cid}/statements", params=span)
        balance = float(statement["community"]["balance"])
        _check_firm(api, cid, s, runs, curve, notes)
        alerts: dict[str, int] = {}
        for alert in api.call("GET", f"/communities/{cid}/alerts", params={"limit": 1000}):
            alerts[alert["kind"]] = alerts.get(alert["kind"], 0) + 1
        trajectory = Trajectory(u=u, x=x, prices=prices, surplus=balance)
        wall = time.perf_counter() - t_wall
        return Loop(case, trajectory, runs, notes, wall, statement["community"], alerts)
    finally:
        api.close()
        stop_servers(procs)


def _await_day(api: Api, cid: int, sid: int, s: Scenario, day: int, ids: list[int]) -> RunInfo:
    """Wait for the schedule's slot of delivery day ``day`` and for its run to finish."""
    start = s.starts[day - 1]

    def slot() -> dict[str, Any] | None:
        for row in api.call("GET", f"/communities/{cid}/schedules/{sid}/slots"):
            if _parse(row["window_start"]) == start:
                return dict(row)
        return None

    decided = _until(f"the slot of day {day}", slot)
    if decided is None:
        return RunInfo(day, None, "no slot")
    if decided["run_id"] is None:
        problem = decided.get("problem") or {}
        return RunInfo(day, None, f"slot {decided['action']}: {problem.get('detail', '')[:200]}")
    run_id = int(decided["run_id"])

    def finished() -> dict[str, Any] | None:
        run = api.call("GET", f"/clearings/{run_id}?include=schedules")
        return dict(run) if run["status"] in ("succeeded", "failed") else None

    run = _until(f"run {run_id}", finished)
    if run is None:
        return RunInfo(day, run_id, "unfinished")
    if run["status"] != "succeeded":
        detail = (run.get("failure") or {}).get("detail", "")
        return RunInfo(day, run_id, f"failed: {str(detail)[:200]}")
    by_id = {a["agent_id"]: a for a in run["agents"]}
    return RunInfo(
        day=day,
        run_id=run_id,
        status="succeeded",
        x0=np.array([by_id[aid]["states"][0][0] for aid in ids]),
        x0_sources=[str(by_id[aid]["x0_source"]) for aid in ids],
        terminal_price=(run.get("terminal") or {}).get("price"),
        interval_count=int(run["window"]["interval_count"]),
        solver_seconds=(run.get("solver") or {}).get("seconds"),
    )


def _check_firm(api: Api, cid: int, s: Scenario, runs: list[RunInfo], curve: dict[str, Any], notes: list[str]) -> None:
    """The price curve of each day is its run's delivery prices (none of a lookahead's)."""
    points = curve["intervals"]
    for info in runs:
        if info.day > s.days or info.run_id is None or info.status != "succeeded":
            continue
        sl = s.day_slice(info.day)
        run = api.call("GET", f"/clearings/{info.run_id}?include=schedules")
        day_points = points[sl]
        if any(p["run_id"] != info.run_id for p in day_points):
            notes.append(f"day {info.day}: the price curve is not all run {info.run_id}'s")
        elif not np.allclose([p["price"] for p in day_points], run["prices"][: sl.stop - sl.start], rtol=0, atol=1e-12):
            notes.append(f"day {info.day}: the price curve differs from run {info.run_id}'s delivery prices")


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


def costs(s: Scenario, u: FloatArray, x: FloatArray, lo: int = 0, hi: int | None = None) -> FloatArray:
    """(Σ_i Σ_t q_i (x − x̄)², Σ_i Σ_t R_i (u − ū_true)², Σ_t π_t g_t − ρ_t y_t) over the intervals
    lo … hi − 1 (default: the days compared) of a trajectory that starts at lo, g_t and y_t the import
    and export of the realised net energy Σ_i (a_i,true(t) − H_i u_i(t)²)."""
    hi = s.compared if hi is None else hi
    k = hi - lo
    comfort = effort = grid = 0.0
    for i, p in enumerate(s.plants):
        ubar = p.steady(s.ambient_true[lo:hi])
        comfort += float(np.sum(p.q * (x[i, :k] - p.setpoint) ** 2))
        effort += float(np.sum(p.R * (u[i, :k] - ubar) ** 2))
    if s.import_price is not None:
        H = np.array([p.H for p in s.plants])[:, None]
        net = np.sum(s.pv_true[:, lo:hi] - H * u[:, :k] ** 2, axis=0)
        grid = float(np.sum(s.import_price[lo:hi] * np.maximum(-net, 0.0) - EXPORT_PRICE * np.maximum(net, 0.0)))
    return np.array([comfort, effort, grid])


def welfare(s: Scenario, u: FloatArray, x: FloatArray, lo: int = 0, hi: int | None = None) -> float:
    """W = −(comfort + effort + grid cost) of :func:`costs`."""
    return -float(np.sum(costs(s, u, x, lo, hi)))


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
    w_cl, w_opt = welfare(s, cl.u, cl.x), welfare(s, opt.u, opt.x)
    tail = clear_true(s, cl.x[:, T], T, end)
    w_cl_valued = w_cl + welfare(s, tail.u, tail.x, T, end)
    w_opt_valued = welfare(s, opt.u, opt.x, 0, end)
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
    first, errors, ideals = [0.0], [], []
    sources: dict[str, int] = {}
    for info in loop.runs:
        if info.day > s.days or info.x0 is None:
            continue
        for src in info.x0_sources:
            sources[src] = sources.get(src, 0) + 1
        k_start = s.index(s.starts[info.day - 1])
        err = info.x0 - cl.x[:, k_start]
        if info.day == 1:  # from the registration: the true x(0)
            first.append(float(np.max(np.abs(err))))
        else:
            m = s.index(_local(FIRST_DAY + timedelta(days=info.day - 2), 6.0))
            ideal = np.array(
                [
                    p.a ** (k_start - m) * s.measurement_noise[info.day - 1, i]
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
    k = 18 * 4  # 06:00 to midnight
    sigma3 = 3.0 * max(prediction_sigma(p, k) for p in s.plants) if s.disturbed else 0.0
    done = [r for r in loop.runs if r.day <= s.days]
    prices = [r.terminal_price for r in done if r.terminal_price is not None]
    drift = [0.0]
    for r in done:
        if r.predicted is not None:
            sl = s.day_slice(r.day)
            drift.append(float(np.max(np.abs(r.predicted - cl.x[:, sl.start : sl.stop + 1]))))
    return Metrics(
        welfare_gap=(w_opt_valued - w_cl_valued) / abs(w_opt),
        welfare_gap_days=(w_opt - w_cl) / abs(w_opt),
        cost_difference=costs(s, cl.u, cl.x) - costs(s, opt.u, opt.x),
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
    ("", "  Δ cost: comfort / effort / grid (EUR)", lambda m: " / ".join(f"{v:+.0f}" for v in m.cost_difference)),
    ("max", "max price: closed loop − optimum", lambda m: f"{100 * m.max_gap:+.1f} %"),
    ("", "  max price closed loop / optimum", lambda m: f"{m.max_closed:.3f} / {m.max_optimum:.3f}"),
    ("", "  on the loop's max day: optimum's max", lambda m: f"d{m.max_day}: {m.max_day_optimum:.3f}"),
    ("rms", "rms price difference / optimum rms", lambda m: f"{m.rms_relative:.3f}"),
    ("last", "last-hour demand vs optimum, worst day", lambda m: f"{100 * m.last_hour:+.1f} % (d{m.last_hour_day})"),
    ("x0", "x(0) error, rms / max (°C)", lambda m: f"{m.x0_rms:.3f} / {m.x0_max:.3f}"),
    ("", "  an ideal prediction's error, rms / max", lambda m: f"{m.ideal_rms:.3f} / {m.ideal_max:.3f}"),
    ("", "  x(0) error − ideal prediction's, max", lambda m: f"{m.x0_vs_ideal:.1e} °C"),
    ("", "  3σ of an ideal prediction (06:00 → 24:00)", lambda m: f"{m.x0_3sigma:.3f} °C"),
    ("", "  the run's x vs the true x over its day, max", lambda m: f"{m.predicted_vs_true:.3f} °C"),
    ("", "x at the last day's end − optimum's, mean", lambda m: f"{m.end_state:+.3f} °C"),
    ("", "kept surplus: statements / optimum", lambda m: f"{m.surplus_closed:.2f} / {m.surplus_optimum:.2f}"),
    ("", "runs succeeded", lambda m: f"{m.runs_ok}/{m.runs}"),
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
    p.add_argument("--community", choices=("a", "b", "both"), default="both")
    p.add_argument(
        "--lookahead",
        default="PT12H,PT24H",
        help="the after cases' lookaheads, comma-separated (PT0S: the cost-to-go terminal alone); default PT12H,PT24H",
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
    communities = ["a", "b"] if args.community == "both" else [args.community]
    started = datetime.now(UTC)
    print(
        f"closed loop (issue 30), {started:%Y-%m-%d %H:%M} UTC, {machine()}; {days} days from {FIRST_DAY}, "
        f"seed {args.seed}" + ("" if args.source is None else f"; server from {args.source}")
    )
    report: list[str] = []
    verdicts: list[tuple[str, bool]] = []
    t_all = time.perf_counter()
    for com in communities:
        n = sizes[com]
        variants = [False, True] if com == "a" else [False]
        for disturbed in variants:
            s = make_scenario(com, n, days, args.seed, disturbed=disturbed)
            opt = optimum(s)
            what = "with disturbances" if disturbed else "without disturbances"
            print(
                f"[{com}] {n} buildings, {what}: optimum over {days + EXTRA_DAYS} days in {opt.seconds:.1f} s",
                flush=True,
            )
            cases = [Case(com, "stage", "PT0S", disturbed)] + [
                Case(com, "cost_to_go", t, disturbed) for t in lookaheads
            ]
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
            title = f"community ({com}): {n} buildings, {grid}, {what}"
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
                        verdicts.append((f"(b) {case.label}: rms price difference 3× smaller", False))
                        continue
                    ratio = before.rms_relative / m.rms_relative
                    report.append(
                        f"  (b) rms price difference, before / {case.label}: {before.rms_relative:.3f} / "
                        f"{m.rms_relative:.3f} = {ratio:.2f}× (target ≥ 3×) {'✓' if ratio >= 3 else '✗'}"
                    )
                    verdicts.append((f"(b) {case.label}: rms price difference {ratio:.2f}× smaller, ≥ 3×", ratio >= 3))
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
