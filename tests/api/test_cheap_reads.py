"""Issue 14, finding 6: ``GET /communities/{cid}`` and the dashboard's data answer the cap's
``stale`` from a stored count of input writes, without freezing the community: ``stale`` flips on
exactly the writes that can change δ_max's inputs, agrees with the true fingerprint, and a read
issues the same few statements whatever the number of agents."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import event
from sqlalchemy.engine import Engine

import service.clock as clock
from service.bridge import JobInputs
from service.domain.inputs import Window, freeze_inputs
from service.problems import ProblemError
from service.store import db
from service.store.models import Community

from . import clocked
from .clocked import T0, H
from .support import AppClient, paper_agent, paper_community, paper_supply, register, sqlite_url

now, client = clocked.now, clocked.client  # the shared clocked fixtures


def _truly_stale(path: Path, cid: int) -> bool:
    """The old, expensive answer: freeze the default window and compare fingerprints."""
    engine = db.make_engine(sqlite_url(path))
    try:
        with db.make_session_factory(engine)() as s:
            c = s.get(Community, cid)
            assert c is not None
            try:
                return c.cap_fingerprint != freeze_inputs(s, c).fingerprint()
            except ProblemError:
                return True
    finally:
        engine.dispose()


def test_cheap_reads_stale_flips_exactly_on_writes_that_change_delta_max_inputs(
    client: AppClient, db_path: Path, now: clock.ManualClock
) -> None:
    c = paper_community(client, start=T0.isoformat())
    b1, tok = c.agents["b1"], c.tokens["b1"]
    base = f"/communities/{c.id}"

    def stale() -> bool:
        shown = client.get(base).json()["shaping_cap"]["stale"]
        assert client.get(f"{base}/dashboard/data").json()["community"]["shaping_cap"]["stale"] is shown
        assert shown is _truly_stale(db_path, c.id)  # the count agrees with the fingerprint
        return bool(shown)

    def fresh_cap() -> None:
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3", "apply": True})
        assert r.status_code == 200, r.text
        assert stale() is False

    def ok(r: Any) -> None:
        assert r.status_code in (200, 201, 204), r.text

    fresh_cap()
    writes: list[tuple[str, Any]] = [
        (
            "PV forecast",
            lambda: client.put(
                f"{base}/agents/{b1}/forecast", json={"supply_kwh": [v + 0.5 for v in paper_supply("b1")]}, token=tok
            ),
        ),
        ("agent's x0", lambda: client.patch(f"{base}/agents/{b1}", json={"x0": [26.0, 35.0, 75.0]}, token=tok)),
        (
            "measured state",  # after x0: a measurement supersedes the registration's x0
            lambda: client.put(
                f"{base}/agents/{b1}/state", json={"at": T0.isoformat(), "x": [20.0, 30.0, 70.0]}, token=tok
            ),
        ),
        (
            "agent's A",
            lambda: client.patch(
                f"{base}/agents/{b1}", json={"A": [[0.3, -0.1, 0.2], [0.2, 0.3, 0.1], [0.3, -0.1, -0.2]]}, token=tok
            ),
        ),
        ("λ†", lambda: client.patch(base, json={"price_threshold": 25.0})),
        ("horizon", lambda: client.patch(base, json={"horizon": 5})),
        ("grid", lambda: client.patch(base, json={"grid": {"import_price": 15.0, "export_price": 2.0}})),
        (
            "tariff",
            lambda: client.put(
                f"{base}/grid/series/import_price",
                json={"start": T0.isoformat(), "values": [14.0, 13.0], "unit": "EUR/kWh"},
            ),
        ),
        (
            "agent added",
            lambda: register(client, c, {**paper_agent("b3"), "name": "b4"}, forecast=paper_supply("b3")[:5]),
        ),
        ("agent deleted", lambda: client.delete(f"{base}/agents/{c.agents['b4']}")),
    ]
    for what, write in writes:
        result = write()
        if not isinstance(result, int):
            ok(result)
        assert stale() is True, what
        fresh_cap()
    # conservative, never wrong the other way: x0 under a newer measurement changes nothing δ_max
    # reads, yet counts as a write (stale says true; the worker compares the true fingerprints)
    assert client.patch(f"{base}/agents/{b1}", json={"x0": [27.0, 35.0, 75.0]}, token=tok).status_code == 200
    assert client.get(base).json()["shaping_cap"]["stale"] is True and not _truly_stale(db_path, c.id)
    fresh_cap()
    # writes δ_max does not read leave the cap fresh
    unread: list[tuple[str, Callable[[], httpx.Response]]] = [
        ("q", lambda: client.patch(f"{base}/agents/{b1}", json={"q": 0.0001}, token=tok)),
        ("name", lambda: client.patch(f"{base}/agents/{b1}", json={"name": "renamed"}, token=tok)),
        (
            "metered",
            lambda: client.put(
                f"{base}/agents/{b1}/metered", json={"start": (T0 - 3 * H).isoformat(), "values": [0.1]}, token=tok
            ),
        ),
    ]
    for what, write in unread:
        result = write()
        assert result.status_code == 200, (what, result.text)
        assert stale() is False, what
    # the default window moves with the clock (past the grid's origin T0): stale, without any write
    now.advance(H)
    assert stale() is False  # still before T0: the default window is still [T0, T0 + N)
    now.advance(2 * H)
    assert stale() is True


def _statements(client: AppClient, url: str) -> int:
    """The SQL statements the read of ``url`` executes: the embedded worker's threads (named
    microclear-…, polling the queue and beating its heartbeat) are left out of the count."""
    seen: list[str] = []

    def count(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        if not threading.current_thread().name.startswith("microclear-"):
            seen.append(statement)

    event.listen(Engine, "before_cursor_execute", count)
    try:
        r = client.get(url)
        assert r.status_code == 200, r.text
    finally:
        event.remove(Engine, "before_cursor_execute", count)
    return len(seen)


def test_cheap_reads_a_read_does_not_freeze_the_community(client: AppClient, db_path: Path) -> None:
    """A read's statements do not grow with the agents (freezing reads each one's series, states
    and runs): the same count at 3 and at 33 agents, and a fresh cap with a PV upload in between."""
    c = paper_community(client, start=T0.isoformat())
    assert (
        client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3", "apply": True}).status_code
        == 200
    )
    few = _statements(client, f"/communities/{c.id}"), _statements(client, f"/communities/{c.id}/dashboard/data")
    for i in range(30):
        register(client, c, {**paper_agent("b1"), "name": f"x{i}", "q": 1e-5}, forecast=paper_supply("b1"))
    assert (
        client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3", "apply": True}).status_code
        == 200
    )
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is False
    many = _statements(client, f"/communities/{c.id}"), _statements(client, f"/communities/{c.id}/dashboard/data")
    assert many == few
    # the check has teeth: a cap from before 0009 (no count) is checked by freezing, which reads the
    # agents' series, their latest states (one query for all) and the runs that carry states forward
    engine = db.make_engine(sqlite_url(db_path))
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("UPDATE community SET cap_window_start = NULL")
    finally:
        engine.dispose()
    assert _statements(client, f"/communities/{c.id}") > few[0]


def _freeze_statements(path: Path, cid: int, window: Window) -> tuple[int, JobInputs]:
    """The SQL statements freezing ``window`` of the community executes, and what it froze."""
    engine = db.make_engine(sqlite_url(path))
    seen: list[str] = []

    def count(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        seen.append(statement)

    try:
        with db.make_session_factory(engine)() as s:
            c = s.get(Community, cid)
            assert c is not None
            event.listen(engine, "before_cursor_execute", count)
            try:
                frozen = freeze_inputs(s, c, window)
            finally:
                event.remove(engine, "before_cursor_execute", count)
    finally:
        engine.dispose()
    return len(seen), frozen


def test_freezing_a_window_reads_as_much_for_33_agents_as_for_3(client: AppClient, db_path: Path) -> None:
    """Nothing per clearing grows with the agents in statements (issue 32): freezing a window that
    follows a run, each agent with a measurement carried along that run's schedule, reads the same
    at 3 and at 33 agents (their series, latest states and the covering runs, one query each)."""
    c = paper_community(client, start=T0.isoformat())
    window = Window(start=T0 + 2 * H, intervals=4, step=H)

    def measured_and_cleared() -> None:
        run = clocked.cleared(client, c.id, start=T0.isoformat())
        for a in run["agents"]:
            x = [v + 0.5 for v in a["states"][1]]
            body = {"at": (T0 + H).isoformat(), "x": x}
            r = client.put(f"/communities/{c.id}/agents/{a['agent_id']}/state", json=body)
            assert r.status_code == 200, r.text

    measured_and_cleared()
    few, frozen = _freeze_statements(db_path, c.id, window)
    assert {a.x0_source for a in frozen.agents} == {"measurement_predicted"}
    for i in range(30):
        register(client, c, {**paper_agent("b1"), "name": f"x{i}"}, forecast=paper_supply("b1"))
    measured_and_cleared()
    many, frozen = _freeze_statements(db_path, c.id, window)
    assert len(frozen.agents) == 33 and {a.x0_source for a in frozen.agents} == {"measurement_predicted"}
    assert many == few
