"""Money through the real server over HTTP, on SQLite and PostgreSQL: docs/operating.md's community's
two-day statement checked independently, budget balance on seeded random markets with and
without grid connections and limits, and the grid-capped case where δ_max is not needed. Driven
through the Python client (``microclear_client``); the statement check reads the JSON a user gets."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pytest

import solver
from microclear_client import Client
from service import bridge
from tests.solver.markets import GRID_KINDS, random_grid, random_market

from .server import THREAD_SOLVES, Server, enroll_paper_agents, running_server
from .test_readme_tour import _two_days_settle_exactly

ADMIN = "money-admin-token"
T0 = datetime(2027, 5, 3, 0, 0, tzinfo=UTC)  # the random markets' hourly grid (in the future: firm prices)
H = timedelta(hours=1)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, module_database: Path | str) -> Iterator[Server]:
    """One server per database for the module's tests, each with communities of its own."""
    # many communities a second from one token: above the default rate limit, which is not under test
    limits = {"MICROCLEAR_RATE_LIMIT_PER_SECOND": "1000", "MICROCLEAR_RATE_LIMIT_BURST": "1000", **THREAD_SOLVES}
    tmp = tmp_path_factory.mktemp("money")
    with running_server(module_database, admin_token=ADMIN, cwd=tmp, **limits) as s:
        yield s


def test_money_banksia_lanes_two_day_statement_sums_exactly_to_its_totals(server: Server) -> None:
    """Banksia Lane as docs/operating.md builds it: quarter-hours in Sydney, AUD, a grid
    connection with a time-of-use import tariff uploaded as a series, two buildings, two days cleared
    day-ahead with 12 h of lookahead, the feeder's rent returned; its statement equals λ·e of the
    runs' deliveries, computed here, row by row and in total."""
    tz = ZoneInfo("Australia/Sydney")
    day1 = datetime.combine((datetime.now(tz) + timedelta(days=1)).date(), datetime.min.time(), tz)
    days = [day1 + timedelta(days=k) for k in range(3)]
    hours = [(k % 96) / 4 for k in range(240)]  # two days and the second one's lookahead
    tariff = [0.45 if 16 <= h < 21 else 0.28 if 7 <= h < 16 else 0.22 for h in hours]
    pv = [0.02 + 0.05 * (1 - ((h - 12) / 6) ** 2) if 6 < h < 18 else 0.01 for h in hours]
    with server.api(ADMIN) as c:
        body = {
            "name": "Banksia Lane",
            "horizon": 96,
            "price_threshold": 0.3,
            "resolution": "PT15M",
            "start": day1.isoformat(),
            "timezone": "Australia/Sydney",
            "currency": "AUD",
            "lookahead": "PT12H",
            "terminal": "cost_to_go",
            "surplus": "return_by_consumption",
            "grid": {"import_price": None, "export_price": 0.05, "import_limit_kwh": 0.35},
        }
        community = c.create_community(body)
        cid = community.id
        series = {"start": day1.isoformat(), "resolution": "PT15M", "unit": "AUD/kWh", "values": tariff}
        c.put_tariff(cid, "import_price", series)
        building = {
            "thermal_resistance_c_per_kw": 3.0,
            "thermal_capacitance_kwh_per_c": 12.0,
            "cop": 3.5,
            "setpoint_c": 24.0,
            "ambient_c": 31.0,
            "comfort_weight": 0.1,
            "effort_weight": 0.05,
        }
        enrolled = c.with_token(community.enrollment_key)
        for name in ("b1", "b2"):
            agent = enrolled.register_agent(cid, {"name": name, "building": building})
            forecast = {"start": day1.isoformat(), "resolution": "PT15M", "unit": "kWh", "values": pv}
            c.with_token(agent.token).put_forecast(cid, agent.id, forecast)
        for start, end in itertools.pairwise(days):
            run = c.clear(cid, start=start, end=end)
            assert run.status == "succeeded" and run.window is not None
            assert (run.window.interval_count, run.window.delivery_intervals) == (144, 96)
        statement = c.statement(cid, days[0], days[2])
        day_runs = [c.get_run(r, schedules=True) for r in sorted({row.run_id for row in statement.rows})]
    # the check reads the documents as a user's JSON (what json.loads of the answer gives)
    _two_days_settle_exactly(statement.model_dump(mode="json"), [r.model_dump(mode="json") for r in day_runs])


def _community_of(c: Client, name: str, market: solver.Market, grid: solver.GridConnection | None) -> int:
    """``market`` (matrix agents) as a community on the hourly grid from T0, with ``grid`` as the
    grid connection's series (limits: a constant where unlimited or zero everywhere, one-interval
    uploads where finite); its id."""
    body: dict[str, Any] = {"name": name, "horizon": market.horizon, "start": T0.isoformat()}
    body["price_threshold"] = market.price_threshold
    if grid is not None:
        constant: dict[str, float | None] = {"import_price": None, "export_price": None}
        for name, limit in (("import_limit_kwh", grid.import_capacity), ("export_limit_kwh", grid.export_capacity)):
            constant[name] = 0.0 if np.all(limit == 0) else None
        body["grid"] = constant
    cid = c.create_community(body).id
    for a in market.agents:
        agent = {"name": a.name, "A": a.A.tolist(), "B": a.B.tolist(), "H": a.H.tolist(), "R": a.R.tolist()}
        agent |= {"x0": a.x0.tolist(), "q": float(a.q)}  # type: ignore[arg-type]
        created = c.register_agent(cid, agent)
        c.put_forecast(cid, created.id, {"supply_kwh": a.supply.tolist()})
    if grid is not None:
        for quantity, values in (("import_price", grid.import_price), ("export_price", grid.export_price)):
            series = {"start": T0.isoformat(), "values": values.tolist(), "unit": "EUR/kWh"}
            c.put_tariff(cid, quantity, series)  # type: ignore[arg-type]
        for quantity, limit in (
            ("import_limit_kwh", grid.import_capacity),
            ("export_limit_kwh", grid.export_capacity),
        ):
            if np.all(limit == 0):
                continue
            for t in np.flatnonzero(np.isfinite(limit)):
                one = {"start": (T0 + int(t) * H).isoformat(), "values": [float(limit[t])], "unit": "kWh"}
                c.put_tariff(cid, quantity, one)  # type: ignore[arg-type]
    return cid


def test_money_budget_balances_on_random_markets_through_the_service(server: Server) -> None:
    """Per run: Σ_i λ_t e_i(t) (paid to the members) + (π_t g_t − ρ_t y_t) (paid to the grid) +
    the merchandising surplus (kept by the community) = 0, to 1e-9 of the money the run moves,
    on seeded random markets without a grid and with every kind of grid connection; and in the
    run's decimal amounts, members + grid cost + community balance = 0 exactly."""
    cases: list[tuple[solver.Market, solver.GridConnection | None]] = []
    for seed in range(3):
        cases.append((random_market(300 + seed, N=8), None))
    for k, kind in enumerate(GRID_KINDS):
        for seed in range(2):
            market = random_market(400 + 10 * k + seed, N=8)
            scale = float(np.max(solver.clear(market).prices)) or 1.0
            cases.append((market, random_grid(400 + 10 * k + seed, 8, scale, kind)))
    surpluses = []
    with server.api(ADMIN) as c:
        for k, (market, grid) in enumerate(cases):
            cid = _community_of(c, f"random {k}", market, grid)
            run = c.clear(cid, schedules=True)
            assert run.status == "succeeded", run
            assert run.intervals is not None and run.agents is not None and run.settlement is not None
            total, gross = 0.0, 0.0
            for iv in run.intervals:
                payments = [iv.price * a.trades[iv.t] for a in run.agents]
                total += sum(payments)
                gross += sum(abs(x) for x in payments)
                if grid is not None:
                    assert iv.import_price is not None and iv.import_kwh is not None
                    assert iv.export_price is not None and iv.export_kwh is not None
                    assert iv.merchandising_surplus is not None
                    bought, sold = iv.import_price * iv.import_kwh, iv.export_price * iv.export_kwh
                    total += bought - sold + iv.merchandising_surplus
                    gross += abs(bought) + abs(sold)
            assert abs(total) <= 1e-9 * max(gross, 1e-12), (grid, total, gross)
            s = run.settlement
            assert s.members_total is not None and s.community_balance is not None
            if grid is None:
                cost = Decimal(0)
            else:
                assert s.grid is not None and s.grid.cost is not None
                cost = Decimal(s.grid.cost)
            assert Decimal(s.members_total) + cost + Decimal(s.community_balance) == 0
            if grid is not None:  # the tariff the run cleared at is the one uploaded
                assert s.grid is not None and s.grid.merchandising_surplus is not None
                surpluses.append(s.grid.merchandising_surplus)
                assert [iv.import_price for iv in run.intervals] == grid.import_price.tolist()
                assert all(
                    iv.import_kwh <= g * (1 + 1e-9) + 1e-12
                    for iv, g in zip(run.intervals, grid.import_capacity, strict=True)
                )
    assert max(surpluses) > 0  # some limit binds: the community keeps a merchandising surplus


def test_money_with_cheap_unlimited_import_delta_max_is_not_needed_and_no_price_exceeds_it(server: Server) -> None:
    """The grid-capped case: π_t < λ† at every interval and no import limit. δ_max is reported as
    not needed (null, needed false, a reason), the community's cap says so, a preference of any
    size is accepted, and no price exceeds π_t."""
    tariff = [12.0, 18.0, 9.0, 19.5, 15.0, 6.0]  # the paper's λ† = 20 is above every one
    with server.api(ADMIN) as c:
        body = {"name": "paper with a grid", "horizon": 6, "price_threshold": 20.0, "start": T0.isoformat()}
        body["grid"] = {"import_price": None, "export_price": 1.0}
        community = c.create_community(body)
        cid = community.id
        c.put_tariff(cid, "import_price", {"start": T0.isoformat(), "values": tariff, "unit": "EUR/kWh"})
        agents = enroll_paper_agents(c, cid, community.enrollment_key)
        for a in solver.load_market(Path(__file__).resolve().parents[2] / "examples" / "paper_finite.json").agents:
            aid, token = agents[a.name]
            c.with_token(token).put_forecast(cid, aid, {"supply_kwh": a.supply.tolist()})
        shaped = c.delta_max(cid, "bisection")
        assert shaped.delta_max is None and shaped.needed is False and "no cap is needed" in (shaped.reason or "")
        cap = c.get_community(cid).shaping_cap
        assert cap is not None and cap.needed is False and cap.delta_max is None and cap.stale is False
        aid, token = agents["b1"]
        c.with_token(token).update_agent(cid, aid, {"q": 1000.0})
        run = c.clear(cid)
        assert run.shaping_cap is not None and run.prices is not None and run.max_price is not None
        assert run.shaping_cap.needed is False and run.shaping_cap.capped_agents == []
        assert all(p <= pi * (1 + 1e-9) for p, pi in zip(run.prices, tariff, strict=True))
        assert run.max_price < 20.0 and run.within_threshold is True


def test_money_a_street_with_a_home_battery_clears_within_its_limits_and_settles_exactly(server: Server) -> None:
    """docs/service.md, "A home battery": matrix agents with their PV and a battery registered from its
    description, on a grid connection; the interior engine's run is certified, the battery's schedule
    stays within its limits (checked here), and members + grid cost + community balance = 0 exactly."""
    market = random_market(500, N=8)
    grid = random_grid(500, 8, float(np.max(solver.clear(market).prices)) or 1.0, GRID_KINDS[-1])
    battery = {"capacity_kwh": 4.0, "max_charge_kw": 1.0, "max_discharge_kw": 1.0, "initial_soc_kwh": 2.0}
    with server.api(ADMIN) as c:
        cid = _community_of(c, "street with a battery", market, grid)
        created = c.register_agent(cid, {"name": "home-battery", "battery": battery})
        assert created.battery is not None and created.battery.soc_max_kwh is None
        run = c.clear(cid, schedules=True)
        assert run.status == "succeeded", run
        assert run.solver is not None and run.solver["engine"] == "interior"
        assert run.certificate is not None and run.certificate["certified"]
        assert run.agents is not None and run.settlement is not None
        home = next(a for a in run.agents if a.name == "home-battery")
        u, x = np.array(home.inputs), np.array(home.states)[:, 0]
        assert np.all(u >= -1e-7) and np.all(u <= 1.0 + 1e-7)  # hourly: 1 kW moves 1 kWh
        assert np.all(x >= -1e-7) and np.all(x <= 4.0 + 1e-7)
        np.testing.assert_allclose(np.diff(x), 0.95 * u[:, 0] - u[:, 1] / 0.95, atol=1e-9)
        s = run.settlement
        assert s.members_total is not None and s.community_balance is not None
        assert s.grid is not None and s.grid.cost is not None
        assert Decimal(s.members_total) + Decimal(s.grid.cost) + Decimal(s.community_balance) == 0


def test_money_a_street_with_a_heat_pump_a_battery_and_a_base_load_clears_and_settles_exactly(
    server: Server,
) -> None:
    """Issue 34 over the real server, through the Python client: matrix agents with PV (one with an
    hourly base load), a heat-pump house with its ambient and a battery, on a grid connection. The
    run is certified; the heat pump's heat and temperature, and the battery's, stay within the
    limits computed here from their specs; the snapshot solved PV − base load; members + grid cost +
    community balance = 0 exactly."""
    market = random_market(501, N=8)
    grid = random_grid(501, 8, float(np.max(solver.clear(market).prices)) or 1.0, GRID_KINDS[-1])
    heat_pump = {
        "thermal_resistance_c_per_kw": 4.0,
        "thermal_capacitance_kwh_per_c": 12.0,
        "cop": 3.0,
        "cop_per_c": 0.1,
        "rated_kw": 1.5,
        "setpoint_c": 21.0,
        "initial_c": 20.0,
        "comfort_weight": 0.05,
        "comfort_band_c": [19.0, 23.0],
    }
    battery = {"capacity_kwh": 4.0, "max_charge_kw": 1.0, "max_discharge_kw": 1.0, "initial_soc_kwh": 2.0}
    ambient = [2.0, 1.0, 0.0, -1.0, 0.0, 2.0, 4.0, 5.0]
    with server.api(ADMIN) as c:
        cid = _community_of(c, "street with a heat pump", market, grid)
        first = market.agents[0].name
        members = {a.name: a.id for a in c.list_agents(cid)}
        loaded = c.put_base_load(
            cid, members[first], {"start": T0.isoformat(), "resolution": "PT2H", "values": [0.2] * 4}
        )
        assert loaded.converted_from is not None and loaded.converted_from.rule == "split"
        hp = c.register_agent(cid, {"name": "heat-pump", "heat_pump": heat_pump})
        assert hp.heat_pump is not None and hp.heat_pump.rated_kw == 1.5
        c.put_ambient(cid, hp.id, {"start": T0.isoformat(), "values": ambient})
        c.register_agent(cid, {"name": "home-battery", "battery": battery, "household": "no. 7"})
        ev = c.register_agent(cid, {"name": "ev", "ev": {"capacity_kwh": 30.0, "max_charge_kw": 3.0}})
        assert ev.ev is not None and ev.ev.charge_efficiency == 0.9
        assert c.update_agent(cid, hp.id, {"household": "no. 7"}).household == "no. 7"
        session = {
            "arrival": (T0 - H).isoformat(),
            "departure": (T0 + 5 * H).isoformat(),
            "soc_at_arrival_kwh": 10.0,
            "target_soc_kwh": 11.0,
        }
        assert len(c.put_sessions(cid, ev.id, {"sessions": [session]}).sessions) == 1
        run = c.clear(cid, schedules=True)
        assert run.status == "succeeded", run
        assert run.solver is not None and run.solver["engine"] in ("interior", "cvxpy")  # cvxpy: a fallback
        assert run.certificate is not None and run.certificate["certified"]
        assert run.agents is not None and run.settlement is not None
        pump = next(a for a in run.agents if a.name == "heat-pump")
        u, x = np.array(pump.inputs)[:, 0], np.array(pump.states)[:, 0]
        cop = np.maximum(1.0, 3.0 + 0.1 * (np.array(ambient) - 7.0))
        assert np.all(u >= -1e-7) and np.all(u <= cop * 1.5 + 1e-7)
        assert np.all(x[1:] >= 19.0 - 1e-7) and np.all(x[1:] <= 23.0 + 1e-7)
        a = np.exp(-1.0 / 48.0)
        np.testing.assert_allclose(x[1:], a * x[:-1] + (1 - a) * (np.array(ambient) + 4.0 * u), atol=1e-7)
        home = next(a for a in run.agents if a.name == "home-battery")
        soc = np.array(home.states)[:, 0]
        assert np.all(soc >= -1e-7) and np.all(soc <= 4.0 + 1e-7)
        car = next(a for a in run.agents if a.name == "ev")
        charge, charged = np.array(car.inputs)[:, 0], np.array(car.states)[:, 0]
        assert np.all(np.abs(charge[5:]) <= 1e-7) and np.all(charge <= 3.0 + 1e-7)  # plugged in until T0 + 5 h
        assert charged[5] >= 11.0 - 1e-6 and charged[0] == 10.0
        solved = bridge.Snapshot.model_validate(c.snapshot(run.id).model_dump())  # the service's own model
        mine = next(s for s in solved.inputs.agents if s.name == first)
        assert mine.forecast is not None and mine.forecast.base_load_kwh == pytest.approx([0.1] * 8)
        np.testing.assert_allclose(mine.forecast.supply_kwh, market.agents[0].supply - 0.1, atol=1e-12)
        # the statement says how much of each of its trades was base load, and what that cost
        rows = [r for r in c.statement(cid, T0, T0 + 8 * H).rows if r.name == first]
        assert [r.base_load_kwh for r in rows] == pytest.approx([0.1] * 8)
        for r in rows:
            assert r.base_load_payment is not None and r.base_load_kwh is not None
            assert Decimal(r.base_load_payment) == (Decimal(r.price) * Decimal(-r.base_load_kwh)).quantize(
                Decimal("0.01"), ROUND_HALF_EVEN
            )
        statement = c.statement(cid, T0, T0 + 8 * H)
        drawn = [r.trade_kwh for r in statement.rows if r.name == "ev"]
        np.testing.assert_allclose(drawn, -charge, atol=1e-6)  # its trade: the charger's kWh, drawn
        # the heat-pump house and its battery are one member: its total is exactly theirs summed
        (house,) = statement.households
        parts = [t for t in statement.totals if t.household == "no. 7"]
        assert house.household == "no. 7" and {t.name for t in parts} == {"heat-pump", "home-battery"}
        assert sorted(house.agent_ids) == sorted(t.agent_id for t in parts)
        assert Decimal(house.total) == sum((Decimal(t.total) for t in parts), Decimal(0))
        s = run.settlement
        assert s.members_total is not None and s.community_balance is not None
        assert s.grid is not None and s.grid.cost is not None
        assert Decimal(s.members_total) + Decimal(s.grid.cost) + Decimal(s.community_balance) == 0
