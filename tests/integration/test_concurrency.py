"""Limits under concurrency (issue 14, finding 13): counts hold when many requests race, on
SQLite and on PostgreSQL (whose transactions run concurrently), against a real server."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta
from pathlib import Path

import httpx
import pytest

from .server import PAPER_AGENTS, THREAD_SOLVES, Server, running_server

ADMIN = "concurrency-admin-token"
BOTH = pytest.mark.parametrize("database", ["sqlite", "postgresql"], indirect=True)


@pytest.fixture
def server(database: Path | str, tmp_path: Path) -> Iterator[Server]:
    limits = {"MICROCLEAR_MAX_AGENTS_PER_COMMUNITY": "5", "MICROCLEAR_MAX_QUEUED_JOBS": "3", **THREAD_SOLVES}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, MICROCLEAR_EMBEDDED_WORKER="false", **limits) as s:
        yield s


def _one_agent_community(server: Server, name: str) -> tuple[int, datetime, str]:
    """A community (N = 6) with the paper's b1 and its forecast: (id, grid origin, enrollment key)."""
    a = PAPER_AGENTS[0]
    with server.client(ADMIN) as c:
        r = c.post("/communities", json={"name": name, "horizon": 6, "price_threshold": 20.0})
        cid, key, origin = r.json()["id"], r.json()["enrollment_key"], datetime.fromisoformat(r.json()["start"])
        body = {"name": "b1", **{k: a[k] for k in ("A", "B", "H", "R", "x0", "q")}}
        r = c.post(f"/communities/{cid}/agents", json=body, headers={"Authorization": f"Bearer {key}"})
        c.put(f"/communities/{cid}/agents/{r.json()['id']}/forecast", json={"supply_kwh": a["supply"]})
    return cid, origin, key


def _race(n: int, call: object) -> list[httpx.Response]:
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(call, range(n)))  # type: ignore[arg-type]


@BOTH
def test_twenty_parallel_registrations_store_at_most_the_limit(server: Server) -> None:
    with server.client(ADMIN) as c:
        r = c.post("/communities", json={"name": "race", "horizon": 6, "price_threshold": 20.0})
        cid, key = r.json()["id"], r.json()["enrollment_key"]
    body = {k: PAPER_AGENTS[0][k] for k in ("A", "B", "H", "R", "x0", "q")}

    def register(i: int) -> httpx.Response:
        with httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
            return c.post(f"/communities/{cid}/agents", json={**body, "name": f"b{i}"})

    replies = _race(20, register)
    codes = sorted(r.status_code for r in replies)
    assert codes.count(201) == 5, codes
    assert all(r.json()["limit"] == "max_agents_per_community" for r in replies if r.status_code != 201)
    with server.client(ADMIN) as c:
        assert len(c.get(f"/communities/{cid}/agents").json()) == 5


@BOTH
def test_twenty_parallel_clears_queue_at_most_the_limit(server: Server) -> None:
    cid, origin, _ = _one_agent_community(server, "queue")

    windows = [(k, n) for k in range(6) for n in range(1, 7 - k)][:20]  # 20 different clearings

    def clear(i: int) -> httpx.Response:
        k, n = windows[i]
        start = (origin + timedelta(hours=k)).isoformat()
        with httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {ADMIN}"}, timeout=60) as c:
            return c.post("/clear", json={"community_id": cid, "wait": False, "start": start, "intervals": n})

    replies = _race(20, clear)
    codes = sorted(r.status_code for r in replies)
    assert codes.count(202) == 3, codes  # no worker runs: the queue only fills
    assert all(r.json()["type"].endswith("/overloaded") for r in replies if r.status_code != 202)


@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_event_streams_are_counted_per_caller_and_freed_when_they_end(server: Server) -> None:
    """Event streams (issue 14, finding 8): at most max_event_streams_per_caller open per token."""
    cid, _, key = _one_agent_community(server, "streams")
    with server.client(ADMIN) as c:
        job = c.post(f"/admin/communities/{cid}/delta-max", json={"wait": False}).json()  # no worker: stays queued
    events = f"/jobs/{job['id']}/events"
    with contextlib.ExitStack() as open_streams, httpx.Client(base_url=server.base_url, timeout=30) as c:
        auth = {"Authorization": f"Bearer {ADMIN}"}
        streams = [open_streams.enter_context(c.stream("GET", events, headers=auth)) for _ in range(4)]
        assert all(s.status_code == 200 for s in streams)
        refused = c.get(events, headers=auth)
        assert refused.status_code == 429 and refused.json()["limit"] == "max_event_streams_per_caller"
        assert c.get(events, headers={"Authorization": f"Bearer {key}"}).status_code == 403  # another caller: its own
        streams[0].close()
        for _ in range(100):  # the server notices the closed stream at its next poll (0.5 s)
            with c.stream("GET", events, headers=auth) as again:
                if again.status_code == 200:
                    break
            time.sleep(0.1)
        assert again.status_code == 200


@pytest.mark.serial
@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_slow_bodies_hold_no_slot_and_time_out_with_408(database: Path | str, tmp_path: Path) -> None:
    """Slow bodies (issue 14, finding 1): 16 sockets trickling a body a byte at a time, against
    16 request slots, leave a bystander's requests answered (all 200, p99 under a generous 2 s)
    and are refused with 408 once the body timeout passes — even with a valid token (without one
    they are refused at once: the next test)."""
    env = {"MICROCLEAR_MAX_CONCURRENT_REQUESTS": "16", "MICROCLEAR_BODY_TIMEOUT_SECONDS": "3", **THREAD_SOLVES}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server:
        host, port = "127.0.0.1", server.port
        head = (
            f"POST /communities HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
            f"Authorization: Bearer {ADMIN}\r\nContent-Length: 200\r\n\r\n"
        ).encode()
        socks = []
        for _ in range(16):
            s = socket.create_connection((host, port), timeout=10)
            s.sendall(head)
            socks.append(s)
        latencies, codes = [], []
        try:
            with server.client(ADMIN) as c:
                for _ in range(30):
                    for s in socks:  # one more byte each, as the attack does
                        with contextlib.suppress(OSError):
                            s.sendall(b" ")
                    t0 = time.perf_counter()
                    codes.append(c.get("/communities").status_code)
                    latencies.append(time.perf_counter() - t0)
                    time.sleep(0.05)
            assert codes == [200] * 30, codes
            assert sorted(latencies)[int(0.99 * len(latencies))] < 2.0, latencies
            answers = []
            for s in socks:  # the body timeout passes: each trickler gets a 408
                s.settimeout(10)
                answers.append(s.recv(4096).split(b"\r\n", 1)[0])
            assert all(a.startswith(b"HTTP/1.1 408") for a in answers), answers
        finally:
            for s in socks:
                s.close()


@pytest.mark.serial
@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_a_body_without_a_valid_token_is_refused_before_it_is_read(database: Path | str, tmp_path: Path) -> None:
    """Authentication from the headers (issue 14, finding 1): 16 sockets that send a POST's
    headers with no token (or a wrong one) and never their body are answered 401 at
    once, not after the body timeout (30 s here); a bystander with a token gets every answer."""
    env = {"MICROCLEAR_MAX_CONCURRENT_REQUESTS": "16", "MICROCLEAR_BODY_TIMEOUT_SECONDS": "30", **THREAD_SOLVES}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server:
        host, port = "127.0.0.1", server.port

        def head(auth: str) -> bytes:
            return (
                f"POST /communities HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n{auth}"
                "Content-Length: 200\r\n\r\n"
            ).encode()

        started = time.monotonic()
        socks = []
        for i in range(16):
            s = socket.create_connection((host, port), timeout=10)
            s.sendall(head("" if i % 2 else "Authorization: Bearer not-a-token\r\n"))
            socks.append(s)
        try:
            answers = [s.recv(4096) for s in socks]  # no body was sent: the answers come from the headers
            waited = time.monotonic() - started
            statuses = [a.split(b"\r\n", 1)[0] for a in answers]
            # no token and an unknown token alike: 401 with the challenge
            assert statuses.count(b"HTTP/1.1 401 Unauthorized") == 16, statuses
            assert all(b"www-authenticate: bearer" in a.lower() for a in answers)
            assert all(b"connection: close" in a.lower() for a in answers)
            assert waited < 10.0, waited  # far from the 30 s body timeout
            latencies, codes = [], []
            with server.client(ADMIN) as c:
                for _ in range(30):
                    t0 = time.perf_counter()
                    codes.append(c.get("/communities").status_code)
                    latencies.append(time.perf_counter() - t0)
            assert codes == [200] * 30, codes
            assert sorted(latencies)[int(0.99 * len(latencies))] < 2.0, latencies
        finally:
            for s in socks:
                s.close()


def _seed_community(db_path: Path, name: str, agents: int) -> tuple[int, int]:
    """A community of ``agents`` copies of the paper's b1 (N = 6) with forecasts, written
    straight into the database (registering 400 agents over HTTP would dominate the test):
    (community id, one agent's id)."""
    from microclear_client.models import AgentCreate, CommunityCreate, ForecastPut
    from service.domain import communities, uploads
    from service.domain.agents import register_agent
    from service.domain.auth import Principal
    from service.store import db

    url = f"sqlite:///{db_path}"
    db.upgrade(url)
    engine = db.make_engine(url)
    try:
        factory, admin, a = db.make_session_factory(engine), Principal("admin"), PAPER_AGENTS[0]
        with db.unit_of_work(factory) as s:
            c = communities.create_community(s, admin, CommunityCreate(name=name, horizon=6, price_threshold=20.0))
            first = 0
            for i in range(agents):
                body = AgentCreate(name=f"b{i}", **{k: a[k] for k in ("A", "B", "H", "R", "x0", "q")})
                created = register_agent(s, admin, c.id, body)
                uploads.put_forecast(s, admin, c.id, created.id, ForecastPut(supply_kwh=a["supply"]))
                first = first or created.id
            return c.id, first
    finally:
        engine.dispose()


@pytest.mark.serial
@pytest.mark.slow
@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_freezing_a_large_community_does_not_hold_the_write_lock(database: Path, tmp_path: Path) -> None:
    """Validation outside the write lock (issue 14, finding 4): while POST /clear freezes and
    validates a community of 400 agents (seconds), another community's writes (forecast
    uploads) still answer at once — on SQLite every write takes one global lock, and the
    clearing holds it only to queue its run."""
    big, _ = _seed_community(database, "big", 400)
    small, agent = _seed_community(database, "small", 1)
    with running_server(
        database, admin_token=ADMIN, cwd=tmp_path, MICROCLEAR_EMBEDDED_WORKER="false", **THREAD_SOLVES
    ) as server:
        latencies: list[float] = []
        codes: list[int] = []
        with server.client(ADMIN) as c:
            done = threading.Event()

            def clear_big() -> httpx.Response:
                try:
                    return c.post("/clear", json={"community_id": big, "wait": False})
                finally:
                    done.set()

            with ThreadPoolExecutor(1) as pool:
                started = time.perf_counter()
                future = pool.submit(clear_big)
                with server.client(ADMIN) as other:
                    body = {"supply_kwh": PAPER_AGENTS[0]["supply"]}
                    while not done.is_set() or not latencies:
                        t0 = time.perf_counter()
                        codes.append(other.put(f"/communities/{small}/agents/{agent}/forecast", json=body).status_code)
                        latencies.append(time.perf_counter() - t0)
                        # paced under the rate limit (20/s, burst 40): a slow machine's long submission
                        # must not turn the bystander's writes into 429s
                        done.wait(0.1)
                r = future.result()
                submitted = time.perf_counter() - started
        assert r.status_code == 202, r.text
        assert set(codes) == {200}, codes
        worst = max(latencies)
        # the other community's write never waited the whole submission (before: it waited all of it;
        # measured here: submission 2.2 s, worst other write 0.29 s)
        assert worst < max(1.0, 0.5 * submitted), (worst, submitted, len(latencies))
