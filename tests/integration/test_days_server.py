"""Issue 30's acceptance run: three days of a grid-connected, feeder-limited Berlin community on its
own day-ahead schedule, against a real ``microclear serve`` (SQLite and PostgreSQL) whose clock is
a file the test advances, driven through the Python client as an operator's and the buildings'
scripts would.

Each day is solved with 12 h of lookahead and ends in the buildings' cost-to-go; each morning's
measured temperature is carried to the next window's start; the feeder's rent goes back to the
members; the cap δ_max exempts only what no cap reaches.  Checked: no firm price is above λ†
where the classification says λ† was reachable; each interval that is above λ† has an alert with
its cause; every alert reaches a webhook, signed; a final day's statement does not move when a
building is deleted."""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from decimal import Decimal
from pathlib import Path

import pytest

import solver
from microclear_client import Client
from microclear_client.models import RunRead
from service import bridge
from solver.affordability import over_threshold
from solver.lq import build
from solver.shaping import FLOOR_FRACTION

from ..service.test_webhooks import SECRET, Receiver
from .server import THREAD_SOLVES, Clock, Server, running_server, until

ADMIN = "days-admin-token"
Q = timedelta(minutes=15)
D1 = datetime(2027, 6, 13, 22, 0, tzinfo=UTC)  # Monday 14 June 2027, 00:00 in Berlin (+02:00)
DAY = timedelta(days=1)
N = 96 * 3 + 48  # three days and the last one's lookahead
LAMBDA = 0.35


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.stop()


@pytest.fixture
def clock(tmp_path: Path) -> Clock:
    return Clock(tmp_path / "clock", D1 - DAY - timedelta(hours=2))  # Sunday 06:00 UTC


@pytest.fixture
def server(tmp_path: Path, database: Path | str, clock: Clock) -> Iterator[Server]:
    env = {"MICROCLEAR_CLOCK": f"file:{clock.path}", "MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.05", **THREAD_SOLVES}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as s:
        yield s


def _tariff(k: int) -> float:
    hour = (k % 96) / 4  # local hours (+02:00 all three days)
    return 0.39 if 17 <= hour < 21 else 0.31 if 7 <= hour < 17 else 0.27


def _pv(k: int, peak: float) -> float:
    hour = (k % 96) / 4
    return round(peak * max(0.0, 1.0 - ((hour - 13.0) / 6.0) ** 2), 6)


BUILDINGS = [  # four buildings: their comfort weights far above any cap, so each is solved at δ_max
    {"thermal_resistance_c_per_kw": 3.0, "thermal_capacitance_kwh_per_c": 12.0, "cop": 3.5, "setpoint_c": 24.0},
    {"thermal_resistance_c_per_kw": 2.5, "thermal_capacitance_kwh_per_c": 10.0, "cop": 3.2, "setpoint_c": 23.5},
    {"thermal_resistance_c_per_kw": 3.5, "thermal_capacitance_kwh_per_c": 15.0, "cop": 3.8, "setpoint_c": 24.5},
    {"thermal_resistance_c_per_kw": 2.8, "thermal_capacitance_kwh_per_c": 11.0, "cop": 3.0, "setpoint_c": 24.0},
]


def _setup(c: Client, receiver: Receiver) -> tuple[int, dict[str, tuple[int, str]]]:
    community = c.create_community(
        {
            "name": "Lindenhof",
            "horizon": 96,
            "price_threshold": LAMBDA,
            "resolution": "PT15M",
            "start": D1.isoformat(),
            "timezone": "Europe/Berlin",
            "currency": "EUR",
            "lookahead": "PT12H",
            "terminal": "cost_to_go",
            "surplus": "return_by_consumption",
            "settle_after": "PT6H",
            "grid": {"import_price": None, "export_price": 0.08, "import_limit_kwh": 0.6},
        }
    )
    cid = community.id
    c.put_tariff(
        cid, "import_price", {"start": D1.isoformat(), "values": [_tariff(k) for k in range(N)], "unit": "EUR/kWh"}
    )
    c.create_webhook(cid, {"url": receiver.url, "secret": SECRET})
    enrolled = c.with_token(community.enrollment_key)
    agents = {}
    for i, physics in enumerate(BUILDINGS):
        spec = {**physics, "ambient_c": 29.0, "comfort_weight": 5.0, "effort_weight": 0.05}
        agent = enrolled.register_agent(cid, {"name": f"h{i + 1}", "building": spec})
        agents[agent.name] = (agent.id, agent.token)
        pv = {"start": D1.isoformat(), "values": [_pv(k, 0.12 + 0.02 * i) for k in range(N)], "unit": "kWh"}
        c.with_token(agent.token).put_forecast(cid, agent.id, pv)
    return cid, agents


def _day_run(c: Client, cid: int, start: datetime) -> Callable[[], RunRead | None]:
    def check() -> RunRead | None:
        for run in c.list_runs(cid, start=start, end=start + Q, schedules=True):
            if run.window is not None and run.window.start == start:
                assert run.status != "failed", run
                if run.status == "succeeded":
                    return run
        return None

    return check


def test_three_days_on_schedule_keep_their_promise_and_say_why_when_they_cannot(
    server: Server, clock: Clock, receiver: Receiver
) -> None:
    with server.api(ADMIN) as c:
        cid, agents = _setup(c, receiver)
        # the cap: λ† on every interval where some cap reaches it, the others exempt with their cause
        cap = c.delta_max(cid, body={"start": D1.isoformat(), "end": (D1 + DAY).isoformat(), "unreachable": "exempt"})
        assert cap.applied and cap.delta_max is not None and cap.delta_max < 5.0
        c.create_schedule(cid, {"kind": "day_ahead", "gate_closure": "12:00"})
        runs: list[RunRead] = []

        def day_ahead(day: int) -> None:  # 12:00 local the day before: the schedule's gate
            start = D1 + day * DAY
            clock.set(start - timedelta(hours=12) + timedelta(seconds=20))
            runs.append(until(f"the run of day {day + 1}", _day_run(c, cid, start), timeout=120))

        day_ahead(0)
        for day in range(3):
            start, run = D1 + day * DAY, runs[day]
            assert run.agents is not None
            # at 06:00 each building measures its temperature: what its firm schedule predicted, warmer
            clock.set(start + timedelta(hours=6))
            for a in run.agents:
                aid, token = agents[a.name]
                measured = {"at": (start + timedelta(hours=6)).isoformat(), "indoor_c": a.states[24][0] + 0.2}
                c.with_token(token).put_state(cid, aid, measured)
            if day < 2:
                day_ahead(day + 1)
            # after midnight its meters: the trade, a little more drawn
            clock.set(start + DAY + timedelta(minutes=30))
            for a in run.agents:
                aid, token = agents[a.name]
                meters = {"start": start.isoformat(), "values": [e - 0.01 for e in a.trades[:96]], "unit": "kWh"}
                c.with_token(token).put_metered(cid, aid, meters)

        # the windows: each day delivered, its lookahead advisory, its end the buildings' cost-to-go
        for day, run in enumerate(runs):
            assert run.window is not None and run.terminal is not None and run.intervals is not None
            assert (run.window.delivery_intervals, run.window.interval_count) == (96, 144)
            assert [i.advisory for i in run.intervals] == [False] * 96 + [True] * 48
            assert run.terminal.kind == "cost_to_go"
            assert run.terminal.from_run == (None if day == 0 else runs[day - 1].id)
            assert run.shaping_cap is not None and run.shaping_cap.delta_max is not None
            if day > 0:  # the morning's measurement, carried to midnight along the firm schedule
                assert run.agents is not None
                assert {a.x0_source for a in run.agents} == {"measurement_predicted"}
                assert {a.x0_carried_by for a in run.agents} == {str(runs[day - 1].id)}
        # the promise: above λ† only where no cap reaches it — where the run's own market, cleared by
        # the solver here at q → 0, is above λ† too; and each such interval is an alert with its cause
        alerts = c.list_alerts(cid, kinds=["price_above_threshold"])
        for run in runs:
            assert run.prices is not None and run.over_threshold is not None
            above = {t for t, p in enumerate(run.prices[:96]) if p > LAMBDA * (1 + 1e-4) + 1e-9}
            assert above == {o.t for o in run.over_threshold if o.t < 96}
            market = bridge.Snapshot.model_validate(c.snapshot(run.id).model_dump()).to_market()
            floor = solver.clear(market.with_uniform_q(FLOOR_FRACTION))
            unreachable = {o.t for o in over_threshold(build(market), floor.prices, LAMBDA)}
            assert above <= unreachable, (run.id, sorted(above - unreachable))
            said = {(i["t"], a.data["cause"]) for a in alerts if a.run_id == run.id for i in a.data["intervals"]}
            assert said == {(o.t, o.cause) for o in run.over_threshold if o.t < 96}
        assert any(a.data["cause"] == "tariff" for a in alerts)  # the evening tariff 0.39 > λ†
        # every alert reached the webhook, signed with the shared secret
        every = c.list_alerts(cid)
        bodies = until("every alert delivered", lambda: receiver.seen if len(receiver.seen) >= len(every) else None)
        for headers, body in bodies:
            expected = "sha256=" + hmac.new(SECRET.encode(), body, hashlib.sha256).hexdigest()
            assert hmac.compare_digest(headers["x-microclear-signature"], expected)
        assert {json.loads(body)["id"] for _, body in bodies} == {a.id for a in every}

        # the money: three days at the firm prices, the feeder's rent returned, final six hours after each
        clock.set(D1 + 3 * DAY + timedelta(hours=6))
        settled = c.statement(cid, D1, D1 + 3 * DAY)
        assert settled.final_intervals == 3 * 96 and settled.unsettled_intervals == 0 and settled.unmetered == 0
        assert settled.community is not None and Decimal(settled.community.balance) == 0
        assert (
            Decimal(settled.community.payments)
            + Decimal(settled.community.imbalance)
            + Decimal(settled.community.returned)
            + Decimal(settled.community.grid_cost)
            == 0
        )
        # a final day does not move when a building leaves
        first_day = c.statement(cid, D1, D1 + DAY)
        c.delete_agent(cid, agents["h2"][0])
        assert c.statement(cid, D1, D1 + DAY) == first_day
