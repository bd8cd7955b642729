"""A community operated for days by real processes over HTTP: `microclear serve` and a second
`microclear worker` on one database (SQLite and PostgreSQL), their clock a file the test
advances (MICROCLEAR_CLOCK=file:…) — schedules fire without anyone waiting for the real day.
Driven through the Python client (``microclear_client``), as an operator's script would."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from microclear_client import Client, MicroclearError
from microclear_client.models import RunRead

from .server import ROOT, THREAD_SOLVES, Clock, Process, Server, enroll_paper_agents, service_env, until

ADMIN = "operation-admin-token"
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))
Q = timedelta(minutes=15)


@pytest.fixture
def clock(tmp_path: Path) -> Clock:
    return Clock(tmp_path / "clock", datetime(2026, 10, 23, 7, 0, tzinfo=UTC))


@pytest.fixture
def operated(tmp_path: Path, database: Path | str, clock: Clock) -> Iterator[Server]:
    env = {"MICROCLEAR_CLOCK": f"file:{clock.path}", "MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.05", **THREAD_SOLVES}
    server = Server(database, admin_token=ADMIN, cwd=tmp_path, extra_args=("--migrate",), **env)
    worker: Process | None = None
    try:
        server.wait_ready()
        worker = Process(
            ["worker", "--threads", "1"],
            env=service_env(database, ADMIN, **env),
            cwd=tmp_path,
            log=tmp_path / "worker.log",
        )
        yield server
    finally:
        if worker is not None:
            worker.stop()
        server.stop()


def _community(c: Client, start: datetime, n: int) -> tuple[int, dict[str, tuple[int, str]]]:
    community = c.create_community(
        {
            "name": "berlin",
            "horizon": 8,
            "price_threshold": 20.0,
            "resolution": "PT15M",
            "start": start.isoformat(),
            "timezone": "Europe/Berlin",
            "currency": "EUR",
            "terminal": "stage",  # the paper's agents, the paper's finite horizon
        }
    )
    cid = community.id
    agents = enroll_paper_agents(c, cid, community.enrollment_key)
    for a in PAPER["agents"]:
        aid, token = agents[a["name"]]
        supply = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), n)]
        own = c.with_token(token)
        if a["name"] == "b1":  # one building's EMS speaks CSV in Wh
            rows = ["start,Wh"] + [f"{(start + k * Q).isoformat()},{v * 1000}" for k, v in enumerate(supply)]
            own.put_forecast(cid, aid, "\n".join(rows))
        else:
            own.put_forecast(cid, aid, {"start": start.isoformat(), "values": supply, "unit": "kWh"})
    return cid, agents


def _run_for(c: Client, cid: int, start: datetime) -> Callable[[], RunRead | None]:
    def check() -> RunRead | None:
        for run in c.list_runs(cid, start=start, end=start + Q, schedules=True):
            if run.window is not None and run.window.start == start and run.status == "succeeded":
                return run
            assert run.status != "failed", run
        return None

    return check


def test_operation_server_day_ahead_over_the_october_change_fires_once_per_day(operated: Server, clock: Clock) -> None:
    start = datetime(2026, 10, 23, 22, 0, tzinfo=UTC)  # Saturday 24 October, 00:00 in Berlin
    with operated.api(ADMIN) as c:
        cid, _ = _community(c, start, 96 + 100 + 96)
        sid = c.create_schedule(cid, {"kind": "day_ahead", "gate_closure": "12:00"}).id
        days = [
            (datetime(2026, 10, 23, 10, 0, tzinfo=UTC), start, 96),  # gate 12:00 +02:00 → Saturday
            (datetime(2026, 10, 24, 10, 0, tzinfo=UTC), start + 96 * Q, 100),  # → Sunday, the 25-hour day
            (datetime(2026, 10, 25, 11, 0, tzinfo=UTC), start + 196 * Q, 96),  # gate 12:00 +01:00 → Monday
        ]
        done = []
        for gate, first, n in days:
            clock.set(gate + timedelta(seconds=20))
            run = until(f"the run of {first}", _run_for(c, cid, first))
            assert run.window.interval_count == n
            assert [i.start for i in run.intervals] == [first + k * Q for k in range(n)]
            done.append(run)
        slots = c.list_schedule_slots(cid, sid)
        assert [(s.action, s.run_id) for s in slots] == [("fire", r.id) for r in done]  # once, two workers
        assert len(c.list_runs(cid)) == 3
        curve = c.price_curve(cid, start, start + 292 * Q)
        assert [p.price for p in curve.intervals] == [p for r in done for p in r.prices]


def test_operation_server_rolling_with_measurements_commits_each_interval_once(operated: Server, clock: Clock) -> None:
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    clock.set(origin - timedelta(hours=1))
    measured = {3: [20.0, 30.0, 60.0], 7: [22.0, 31.0, 65.0]}
    with operated.api(ADMIN) as c:
        cid, agents = _community(c, origin, 40)
        c.create_schedule(cid, {"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT2H"})
        aid, token = agents["b1"]
        runs = []
        for k in range(12):
            slot = origin + k * Q
            if k in measured:
                c.with_token(token).put_state(cid, aid, {"at": slot.isoformat(), "x": measured[k]})
            clock.set(slot - timedelta(minutes=5))
            runs.append(until(f"the run of slot {k}", _run_for(c, cid, slot)))
        for k, run in enumerate(runs):
            b1 = run.agents[0]
            want = "registration" if k == 0 else ("measurement" if k in measured else "previous_run")
            assert b1.x0_source == want, (k, b1)
            if want == "previous_run":
                assert b1.states[0] == runs[k - 1].agents[0].states[1]
        curve = c.price_curve(cid, origin, origin + 12 * Q)
        assert [(p.price, p.run_id) for p in curve.intervals] == [(r.prices[0], r.id) for r in runs]


def test_operation_server_overlapping_uploads_as_of_and_bad_series(operated: Server, clock: Clock) -> None:
    start = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    with operated.api(ADMIN) as c:
        cid, agents = _community(c, start, 16)
        first = c.clear(cid, start=start, intervals=8, schedules=True)
        assert first.status == "succeeded", first
        as_of = c.snapshot(first.id).inputs["as_of"]
        clock.set(datetime(2026, 10, 23, 8, 0, tzinfo=UTC))  # an hour later: a new upload overlaps b1's
        aid, token = agents["b1"]
        b1 = c.with_token(token)
        rows = ["start,kWh"] + [f"{(start + (4 + k) * Q).isoformat()},3.0" for k in range(6)]
        b1.put_forecast(cid, aid, "\n".join(rows))
        second = c.clear(cid, start=start, intervals=8, schedules=True)
        assert first.agents is not None and second.agents is not None
        assert second.agents[0].supply_kwh[4:8] == [3.0] * 4 != first.agents[0].supply_kwh[4:8]
        rebuilt = c.clear(cid, start=start, intervals=8, as_of=as_of)
        assert rebuilt.prices == first.prices != second.prices
        for body, status, kind in (
            ({"start": "2026-11-02T00:00:00", "values": [1.0]}, 422, "validation"),  # naive
            ({"start": "2026-11-02T00:05:00Z", "values": [1.0]}, 422, "off-grid"),
            ({"start": start.isoformat(), "values": [1.0], "unit": "MWh"}, 422, "validation"),
        ):
            with pytest.raises(MicroclearError) as refused:
                b1.put_forecast(cid, aid, body)
            assert refused.value.status == status and refused.value.slug == kind, refused.value
        with pytest.raises(MicroclearError) as late:
            c.clear(cid, start=start + 12 * Q, intervals=8)
        assert late.value.status == 422 and late.value.slug == "missing-forecast", late.value
        assert {a["first_missing"] for a in late.value.extensions["agents"]} == {
            (start + 16 * Q).isoformat().replace("+00:00", "Z")
        }
        assert len(b1.list_forecasts(cid, aid)) == 2  # nothing written
