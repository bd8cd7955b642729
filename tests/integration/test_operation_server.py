"""A community operated for days by real processes over HTTP: `microclear serve` and a second
`microclear worker` on one database (SQLite and PostgreSQL), their clock a file the test
advances (MICROCLEAR_CLOCK=file:…) — schedules fire without anyone waiting for the real day."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from .server import ROOT, Process, Server, register_paper_agents, service_env

ADMIN = "operation-admin-token"
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))
Q = timedelta(minutes=15)


class Clock:
    """The servers' clock: an instant in a file."""

    def __init__(self, path: Path, start: datetime) -> None:
        self.path = path
        self.set(start)

    def set(self, at: datetime) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(at.isoformat(), encoding="utf-8")
        tmp.replace(self.path)  # atomic: a reader never sees half a time


@pytest.fixture
def clock(tmp_path: Path) -> Clock:
    return Clock(tmp_path / "clock", datetime(2026, 10, 23, 7, 0, tzinfo=UTC))


@pytest.fixture
def operated(tmp_path: Path, database: Path | str, clock: Clock) -> Iterator[Server]:
    env = {"MICROCLEAR_CLOCK": f"file:{clock.path}", "MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.05"}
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


def _until(what: str, check: Callable[[], Any], timeout: float = 60.0) -> Any:
    """Poll ``check`` until it returns something truthy (bounded; the processes work meanwhile)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _community(c: httpx.Client, start: datetime, n: int) -> tuple[int, dict[str, tuple[int, str]]]:
    r = c.post(
        "/communities",
        json={
            "name": "berlin",
            "horizon": 8,
            "price_threshold": 20.0,
            "resolution": "PT15M",
            "start": start.isoformat(),
            "timezone": "Europe/Berlin",
            "currency": "EUR",
        },
    )
    assert r.status_code == 201, r.text
    cid, key = r.json()["id"], r.json()["enrollment_key"]
    agents = register_paper_agents(c, cid, key)
    for a in PAPER["agents"]:
        aid, token = agents[a["name"]]
        supply = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), n)]
        if a["name"] == "b1":  # one building's EMS speaks CSV in Wh
            rows = ["start,Wh"] + [f"{(start + k * Q).isoformat()},{v * 1000}" for k, v in enumerate(supply)]
            r = c.put(
                f"/communities/{cid}/agents/{aid}/forecast",
                content="\n".join(rows).encode(),
                headers={"Authorization": f"Bearer {token}", "Content-Type": "text/csv"},
            )
        else:
            r = c.put(
                f"/communities/{cid}/agents/{aid}/forecast",
                json={"start": start.isoformat(), "values": supply, "unit": "kWh"},
                headers={"Authorization": f"Bearer {token}"},
            )
        assert r.status_code == 200, r.text
    return cid, agents


def _run_for(c: httpx.Client, cid: int, start: datetime) -> Callable[[], dict[str, Any] | None]:
    def check() -> dict[str, Any] | None:
        window = {"from": start.isoformat(), "to": (start + Q).isoformat(), "include": "schedules"}
        runs = c.get(f"/communities/{cid}/clearings", params=window)
        for run in runs.json():
            if run["window"]["start"] == start.isoformat().replace("+00:00", "Z") and run["status"] == "succeeded":
                return dict(run)
            assert run["status"] != "failed", run
        return None

    return check


def test_operation_server_day_ahead_over_the_october_change_fires_once_per_day(operated: Server, clock: Clock) -> None:
    start = datetime(2026, 10, 23, 22, 0, tzinfo=UTC)  # Saturday 24 October, 00:00 in Berlin
    with operated.client(ADMIN) as c:
        cid, _ = _community(c, start, 96 + 100 + 96)
        r = c.post(f"/communities/{cid}/schedules", json={"kind": "day_ahead", "gate_closure": "12:00"})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        days = [
            (datetime(2026, 10, 23, 10, 0, tzinfo=UTC), start, 96),  # gate 12:00 +02:00 → Saturday
            (datetime(2026, 10, 24, 10, 0, tzinfo=UTC), start + 96 * Q, 100),  # → Sunday, the 25-hour day
            (datetime(2026, 10, 25, 11, 0, tzinfo=UTC), start + 196 * Q, 96),  # gate 12:00 +01:00 → Monday
        ]
        done = []
        for gate, first, n in days:
            clock.set(gate + timedelta(seconds=20))
            run = _until(f"the run of {first}", _run_for(c, cid, first))
            assert run["window"]["interval_count"] == n
            assert [i["start"] for i in run["intervals"]] == [
                (first + k * Q).isoformat().replace("+00:00", "Z") for k in range(n)
            ]
            done.append(run)
        slots = c.get(f"/communities/{cid}/schedules/{sid}/slots").json()
        assert [(s["action"], s["run_id"]) for s in slots] == [("fire", r["id"]) for r in done]  # once, two workers
        assert len(c.get(f"/communities/{cid}/clearings").json()) == 3
        curve = c.get(
            f"/communities/{cid}/prices",
            params={"from": start.isoformat(), "to": (start + 292 * Q).isoformat()},
        ).json()
        assert [p["price"] for p in curve["intervals"]] == [p for r in done for p in r["prices"]]


def test_operation_server_rolling_with_measurements_commits_each_interval_once(operated: Server, clock: Clock) -> None:
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    clock.set(origin - timedelta(hours=1))
    measured = {3: [20.0, 30.0, 60.0], 7: [22.0, 31.0, 65.0]}
    with operated.client(ADMIN) as c:
        cid, agents = _community(c, origin, 40)
        r = c.post(
            f"/communities/{cid}/schedules",
            json={"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT2H"},
        )
        assert r.status_code == 201, r.text
        aid, token = agents["b1"]
        runs = []
        for k in range(12):
            slot = origin + k * Q
            if k in measured:
                r = c.put(
                    f"/communities/{cid}/agents/{aid}/state",
                    json={"at": slot.isoformat(), "x": measured[k]},
                    headers={"Authorization": f"Bearer {token}"},
                )
                assert r.status_code == 200, r.text
            clock.set(slot - timedelta(minutes=5))
            runs.append(_until(f"the run of slot {k}", _run_for(c, cid, slot)))
        for k, run in enumerate(runs):
            b1 = run["agents"][0]
            want = "registration" if k == 0 else ("measurement" if k in measured else "previous_run")
            assert b1["x0_source"] == want, (k, b1)
            if want == "previous_run":
                assert b1["states"][0] == runs[k - 1]["agents"][0]["states"][1]
        curve = c.get(
            f"/communities/{cid}/prices", params={"from": origin.isoformat(), "to": (origin + 12 * Q).isoformat()}
        ).json()
        assert [(p["price"], p["run_id"]) for p in curve["intervals"]] == [(r["prices"][0], r["id"]) for r in runs]


def test_operation_server_overlapping_uploads_as_of_and_bad_series(operated: Server, clock: Clock) -> None:
    start = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    with operated.client(ADMIN) as c:
        cid, agents = _community(c, start, 16)
        window = {"community_id": cid, "start": start.isoformat(), "intervals": 8}
        first = c.post("/clear", json=window).json()
        assert first["status"] == "succeeded", first
        as_of = c.get(f"/clearings/{first['id']}/snapshot").json()["inputs"]["as_of"]
        clock.set(datetime(2026, 10, 23, 8, 0, tzinfo=UTC))  # an hour later: a new upload overlaps b1's
        aid, token = agents["b1"]
        auth = {"Authorization": f"Bearer {token}"}
        rows = ["start,kWh"] + [f"{(start + (4 + k) * Q).isoformat()},3.0" for k in range(6)]
        r = c.put(
            f"/communities/{cid}/agents/{aid}/forecast",
            content="\n".join(rows).encode(),
            headers={**auth, "Content-Type": "text/csv"},
        )
        assert r.status_code == 200, r.text
        second = c.post("/clear", json=window).json()
        assert second["agents"][0]["supply_kwh"][4:8] == [3.0] * 4 != first["agents"][0]["supply_kwh"][4:8]
        rebuilt = c.post("/clear", json={**window, "as_of": as_of}).json()
        assert rebuilt["prices"] == first["prices"] != second["prices"]
        url = f"/communities/{cid}/agents/{aid}/forecast"
        for body, status, kind in (
            ({"start": "2026-11-02T00:00:00", "values": [1.0]}, 422, "validation"),  # naive
            ({"start": "2026-11-02T00:05:00Z", "values": [1.0]}, 422, "off-grid"),
            ({"start": start.isoformat(), "values": [1.0], "unit": "MWh"}, 422, "validation"),
        ):
            r = c.put(url, json=body, headers=auth)
            assert r.status_code == status and r.json()["type"].endswith(kind), r.text
        late = c.post("/clear", json={"community_id": cid, "start": (start + 12 * Q).isoformat(), "intervals": 8})
        assert late.status_code == 422 and late.json()["type"].endswith("missing-forecast"), late.text
        assert {a["first_missing"] for a in late.json()["agents"]} == {
            (start + 16 * Q).isoformat().replace("+00:00", "Z")
        }
        assert len(c.get(f"/communities/{cid}/agents/{aid}/forecasts", headers=auth).json()) == 2  # nothing written
