"""Issue 31, findings 4 and 8, against a real ``microclear serve`` (the downtime on SQLite and
PostgreSQL; the memory budget, which is the worker's and not the database's, on SQLite):

* a long downtime does not make one slow tick: after seven months of a file clock's jump, an
  hourly rolling schedule's ~5000 missed slots are recorded at once with one alert, and the slot
  that is due fires, as another community's day-ahead schedule does;
* the memory budget is the service's, not a job's: two jobs whose estimates together exceed
  ``MICROCLEAR_MAX_RUNNING_JOB_MEMORY_BYTES``, on a worker with two threads, run one after the
  other (the second waits, ``/metrics`` counts it), neither is killed, both give the answer each
  gives alone, and a bystander is served meanwhile."""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest

import solver

from .server import Clock, Server, running_server, until
from .test_isolation import ADMIN, Bystander, _big_agents, _community

ORIGIN = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
BACK = datetime(2027, 6, 2, 23, 55, tzinfo=UTC)  # seven months later, five minutes before a slot


@pytest.fixture
def clock(tmp_path: Path) -> Clock:
    return Clock(tmp_path / "clock", ORIGIN - timedelta(hours=1))


def _berlin(c: httpx.Client, name: str) -> int:
    body = {
        "name": name,
        "horizon": 2,
        "price_threshold": 20.0,
        "resolution": "PT1H",
        "start": ORIGIN.isoformat(),
        "timezone": "Europe/Berlin",
    }
    r = c.post("/communities", json=body)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _slots(c: httpx.Client, cid: int, sid: int) -> list[dict[str, Any]]:
    r = c.get(f"/communities/{cid}/schedules/{sid}/slots")
    assert r.status_code == 200, r.text
    return list(r.json())


def test_a_long_downtime_is_recorded_at_once_and_what_is_due_still_fires(
    tmp_path: Path, database: Path | str, clock: Clock
) -> None:
    env = {"MICROCLEAR_CLOCK": f"file:{clock.path}", "MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.05"}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server, server.client(ADMIN) as c:
        hourly_c, daily_c = _berlin(c, "hourly"), _berlin(c, "daily")
        spec = {"kind": "rolling", "every": "PT1H", "lead": "PT5M", "window": "PT2H"}
        r = c.post(f"/communities/{hourly_c}/schedules", json=spec)
        assert r.status_code == 201, r.text
        hourly = int(r.json()["id"])
        r = c.post(f"/communities/{daily_c}/schedules", json={"kind": "day_ahead", "gate_closure": "01:00"})
        assert r.status_code == 201, r.text
        daily = int(r.json()["id"])
        clock.set(BACK)
        # nothing was uploaded, so each window that fires is recorded failed (missing data): recorded
        slots = until(
            "the rolling schedule's slot after the downtime",
            lambda: (s := _slots(c, hourly_c, hourly)) and s[-1]["action"] != "skip" and s,
        )
        actions = [s["action"] for s in slots]
        assert actions[-1] == "failed" and set(actions[:-1]) == {"skip"} and len(actions) > 5000
        assert datetime.fromisoformat(slots[-1]["window_start"]) == BACK + timedelta(minutes=5)
        r = c.get(f"/communities/{hourly_c}/alerts", params={"kind": "slot_skipped"})
        (summary,) = r.json()
        assert summary["data"]["count"] == len(actions) - 1
        # the other community's day-ahead schedule fired its slot at the same return
        decided = until("the day-ahead slot", lambda: [s for s in _slots(c, daily_c, daily) if s["action"] != "skip"])
        daily_slots = decided
        assert daily_slots[-1]["action"] in {"failed", "fire", "late"}


def _metric(server: Server, name: str) -> float:
    text = httpx.get(server.base_url + "/metrics", timeout=30).text
    match = re.search(rf"^{name}(?:_total)? ([0-9.e+]+)$", text, flags=re.MULTILINE)
    assert match is not None, f"{name} not in /metrics"
    return float(match.group(1))


@pytest.fixture
def big() -> Iterator[tuple[list[dict[str, Any]], int, int]]:
    """Twenty-four random agents (d = m = 3) over 48 intervals, and one clearing's estimated peak memory."""
    horizon = 48
    agents = _big_agents(24, 3, horizon)
    estimate = solver.estimate_cost([(3, 3)] * len(agents), horizon).bytes
    yield agents, horizon, estimate


def test_two_jobs_that_do_not_fit_the_memory_budget_together_run_one_after_the_other(
    tmp_path: Path, big: tuple[list[dict[str, Any]], int, int]
) -> None:
    agents, horizon, estimate = big
    database = tmp_path / "microclear.sqlite3"
    env = {
        "MICROCLEAR_WORKER_THREADS": "2",
        "MICROCLEAR_MAX_RUNNING_JOB_MEMORY_BYTES": str(int(1.5 * estimate)),
    }
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server, server.client(ADMIN) as c:
        one, two = _community(c, "one", agents, horizon), _community(c, "two", agents, horizon)
        small = _community(c, "small", [{**a, "supply": a["supply"][:6]} for a in agents[:2]], 6)
        bystander = Bystander(server, f"/communities/{small}")
        bystander.start()
        jobs = []
        for cid in (one, two):
            r = c.post(f"/admin/communities/{cid}/delta-max", json={"method": "bisection", "wait": False})
            assert r.status_code == 202, r.text
            jobs.append(int(r.json()["id"]))
        finished = until(
            "both δ_max jobs",
            lambda: (js := [c.get(f"/jobs/{j}").json() for j in jobs]) and all(j["finished_at"] for j in js) and js,
            timeout=300,
        )
        codes, _ = bystander.stop()
        assert [j["status"] for j in finished] == ["succeeded", "succeeded"], finished
        caps = [c.get(f"/admin/communities/{cid}/delta-max").json()["delta_max"] for cid in (one, two)]
        assert caps[0] == caps[1] and caps[0] > 0  # the same market: the same cap, neither cut short
        # they never ran together: one waited for the other's memory, and at most one was reserved
        assert _metric(server, "microclear_job_memory_waits") >= 1
        assert _metric(server, "microclear_job_memory_reserved_peak_bytes") <= 1.5 * estimate
        assert _metric(server, "microclear_job_memory_reserved_bytes") == 0
        assert set(codes) == {200}, codes
        assert server.proc.poll() is None
