"""The mixed device community of the devices benchmark and its tests (docs/devices.md): heat pumps,
batteries, EV sessions and PV with base load, on a day of quarter-hours with a feeder-limited grid."""

from __future__ import annotations

import numpy as np

from solver.devices import battery_agent, ev_session_agent, heat_pump_agent
from solver.model import Agent, GridConnection, Market


def mixed_market(
    n: int, *, horizon: int = 96, seed: int = 0, shares: tuple[float, float, float] = (2 / 3, 0.2, 2 / 15)
) -> Market:
    """n agents: heat-pump buildings, batteries and EV sessions in ``shares`` (200/60/40 of 300), a winter
    day (ambient 0–6 °C), PV on the heat-pump buildings net of their base load, and a grid connection
    with a three-step tariff, an export price and a feeder limit of 1.5 kW per agent."""
    rng = np.random.default_rng(seed)
    N = horizon
    minutes = 24 * 60 / N
    t = np.arange(N) * minutes / 60.0  # hours
    ambient = 3.0 - 3.0 * np.cos(2 * np.pi * (t - 3.0) / 24.0)
    pv = np.clip(np.sin(np.pi * (t - 7.0) / 10.0), 0.0, None)  # kW per kWp
    base = 0.35 + 0.25 * np.exp(-((t - 19.0) ** 2) / 4.0)  # kW
    dt = minutes / 60.0
    n_hp = round(shares[0] * n)
    n_bat = round(shares[1] * n)
    n_ev = max(0, n - n_hp - n_bat)
    agents: list[Agent] = []
    for i in range(n_hp):
        kwp = rng.uniform(2.0, 6.0)
        agents.append(
            heat_pump_agent(
                f"hp{i}",
                horizon=N,
                thermal_resistance_c_per_kw=rng.uniform(4.0, 8.0),
                thermal_capacitance_kwh_per_c=rng.uniform(3.0, 6.0),
                cop=np.clip(2.5 + 0.08 * ambient, 1.5, None),
                rated_kw=rng.uniform(2.0, 4.0),
                setpoint_c=21.0,
                ambient_c=ambient,
                initial_c=rng.uniform(19.5, 21.5),
                comfort_weight=rng.uniform(0.05, 0.2),
                effort_weight=1e-3,
                comfort_band_c=(18.0, 24.0),
                supply_kwh=np.maximum((kwp * pv - base) * dt, 0.0),
                interval_minutes=minutes,
            )
        )
    for i in range(n_bat):
        cap = rng.uniform(5.0, 13.5)
        agents.append(
            battery_agent(
                f"bat{i}",
                horizon=N,
                capacity_kwh=cap,
                max_charge_kw=0.4 * cap,
                max_discharge_kw=0.4 * cap,
                initial_soc_kwh=rng.uniform(0.2, 0.8) * cap,
                soc_min_kwh=0.1 * cap,
                cycle_cost_per_kwh=0.02,
                interval_minutes=minutes,
            )
        )
    for i in range(n_ev):
        arrive = int(rng.integers(0, N // 3))
        leave = int(rng.integers(N // 2, N + 1))
        cap = rng.uniform(40.0, 75.0)
        soc0 = rng.uniform(0.2, 0.5) * cap
        intervals = leave - arrive
        reach = soc0 + 0.9 * 7.4 * dt * intervals
        agents.append(
            ev_session_agent(
                f"ev{i}",
                horizon=N,
                capacity_kwh=cap,
                max_charge_kw=7.4,
                arrival=arrive,
                departure=leave,
                soc_at_arrival_kwh=soc0,
                target_soc_kwh=min(0.8 * cap, soc0 + 0.5 * (reach - soc0)),
                interval_minutes=minutes,
            )
        )
    tariff = np.where((t >= 17) & (t < 21), 0.39, np.where((t >= 7) & (t < 17), 0.31, 0.27))
    grid = GridConnection(
        import_price=tariff,
        export_price=np.full(N, 0.08),
        import_limit=np.full(N, 1.5 * n * dt),
        export_limit=np.full(N, np.inf),
    )
    return Market(agents=tuple(agents), horizon=N, grid=grid, price_threshold=0.35)
