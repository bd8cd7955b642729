"""Issue 31's findings 1, 3 and 6, reproduced against a real ``microclear serve`` (SQLite and
PostgreSQL) as the adversarial round found them: a building's absurd meters, an absurd imbalance
price, a schedule whose window or lead no clearing can hold, a gate closure that is not HH:MM —
each refused with a 422 naming the value, and every statement, the dashboard and the other
schedules unharmed."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest

from .server import THREAD_SOLVES, Clock, Server, enroll_paper_agents, running_server

ADMIN = "hostile-admin-token"
T0 = datetime(2027, 3, 1, 8, 0, tzinfo=UTC)
H = timedelta(hours=1)


@pytest.fixture
def clock(tmp_path: Path) -> Clock:
    return Clock(tmp_path / "clock", T0 - 2 * H)


@pytest.fixture
def server(tmp_path: Path, database: Path | str, clock: Clock) -> Iterator[Server]:
    env = {"MICROCLEAR_CLOCK": f"file:{clock.path}", **THREAD_SOLVES}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as s:
        yield s


def test_absurd_meters_prices_and_schedules_are_refused_and_break_nothing(server: Server, clock: Clock) -> None:
    with server.api(ADMIN) as c:
        community = c.create_community(
            {
                "name": "hostile",
                "horizon": 6,
                "price_threshold": 20.0,
                "start": T0.isoformat(),
                "terminal": "stage",
                "grid": {"import_price": 0.3, "export_price": 0.05, "import_limit_kwh": 2.0},
            }
        )
        cid = community.id
        agents = enroll_paper_agents(c, cid, community.enrollment_key)
        for aid, token in agents.values():
            c.with_token(token).put_forecast(cid, aid, {"supply_kwh": [1.0, 0.5, 0.3, 0.2, 0.3, 0.6]})
        assert c.clear(cid).status == "succeeded"
    clock.set(T0 + 7 * H)  # the window has ended: its meters may come
    b1, token = agents["b1"]
    span = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    with httpx.Client(base_url=server.base_url, timeout=60) as http:
        admin = {"Authorization": f"Bearer {ADMIN}"}
        own = {"Authorization": f"Bearer {token}"}
        meters = {"start": T0.isoformat(), "values": [1e27] * 6}  # accepted before: every statement then 500
        r = http.put(f"/communities/{cid}/agents/{b1}/metered", json=meters, headers=own)
        assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json"), r.text
        assert (r.json()["field"], r.json()["rule"]) == ("values[0]", "range")
        r = http.patch(f"/communities/{cid}", json={"imbalance_price": {"shortfall": 1e300, "surplus": "price"}},
                       headers=admin)  # fmt: skip
        assert r.status_code == 422, r.text
        ok = {"start": T0.isoformat(), "values": [1e5, -1e5, 0.0, 5e-324, 0.2, 0.1]}  # the accepted extremes
        assert http.put(f"/communities/{cid}/agents/{b1}/metered", json=ok, headers=own).status_code == 200
        for who in (admin, own):
            assert http.get(f"/communities/{cid}/statements", params=span, headers=who).status_code == 200
            got = http.get(f"/communities/{cid}/statements", params={**span, "format": "csv"}, headers=who)
            assert got.status_code == 200
            assert http.get(f"/communities/{cid}/dashboard/data", headers=who).status_code == 200
        # a schedule no clearing can hold is refused, naming the field; a sound one is taken
        url = f"/communities/{cid}/schedules"
        lead = {"kind": "rolling", "every": "PT1H", "lead": "PT999999H999999M", "window": "PT2H"}
        assert http.post(url, json=lead, headers=admin).json()["field"] == "lead"
        window = {"kind": "rolling", "every": "PT1H", "lead": "PT5M", "window": "PT999999H"}
        r = http.post(url, json=window, headers=admin)
        assert r.status_code == 422 and r.json()["type"].endswith("/limit-exceeded") and r.json()["field"] == "window"
        assert http.post(url, json={**window, "window": "PT6H"}, headers=admin).status_code == 201
        # a gate closure is exactly HH:MM (finding 6)
        for gate in ("1200", "T12:00", "12:00:00.5", "23:59:59.999999"):
            r = http.post(url, json={"kind": "day_ahead", "gate_closure": gate}, headers=admin)
            assert r.status_code == 422 and r.json()["field"] == "gate_closure", (gate, r.text)


def test_a_building_cannot_take_over_anothers_registration_by_replaying_it(server: Server) -> None:
    """Finding 5: every building holds the enrollment key, so a building that learns another's
    Idempotency-Key and body could replay the registration and be issued that building's token,
    locking its owner out.  A repeat by the enrollment key is a 409 naming the agent (no token);
    another body under the key is simply another request; the owner's token keeps working."""
    with server.api(ADMIN) as c:
        community = c.create_community({"name": "shared key", "horizon": 6, "price_threshold": 20.0})
    cid, key = community.id, community.enrollment_key
    body = {"name": "b1", "A": [[1.0]], "B": [[1.0]], "H": [[1.0]], "R": [[1.0]], "x0": [0.0], "q": 0.01}
    enroll = {"Authorization": f"Bearer {key}", "Idempotency-Key": "b1-registration"}
    with httpx.Client(base_url=server.base_url, timeout=30) as http:
        first = http.post(f"/communities/{cid}/agents", json=body, headers=enroll)
        assert first.status_code == 201, first.text
        owner = {"Authorization": f"Bearer {first.json()['token']}"}
        replay = http.post(f"/communities/{cid}/agents", json=body, headers=enroll)  # the other building
        assert replay.status_code == 409 and replay.json()["rule"] == "registration-replayed", replay.text
        assert "token" not in replay.json() and first.json()["token"] not in replay.text
        probe = http.post(f"/communities/{cid}/agents", json={**body, "q": 0.02}, headers=enroll)
        assert probe.status_code == 409 and "already has an agent named" in probe.json()["detail"]
        assert http.get(f"/communities/{cid}/agents/{first.json()['id']}", headers=owner).status_code == 200
