"""``microclear_client`` against a real ``microclear serve`` over loopback: it follows 202 + Location
to the finished run, retries refusals after Retry-After with one Idempotency-Key (one run, not
two), turns problem documents into ``MicroclearError`` with their members, and the async client
does the same.  Sleeps are injected: the client waits only as long as the test lets it."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from microclear_client import AsyncClient, Client, MicroclearError, RetryPolicy
from microclear_client.models import RunRead
from service.problems import PROBLEM_BASE

from .server import (
    PAPER_AGENTS,
    THREAD_SOLVES,
    Process,
    Server,
    enroll_paper_agents,
    free_port,
    microclear,
    running_server,
    service_env,
)

ADMIN = "client-admin-token"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for the module's black-box tests, each with communities of its own."""
    tmp = tmp_path_factory.mktemp("client")
    with running_server(tmp / "client.sqlite3", admin_token=ADMIN, cwd=tmp, **THREAD_SOLVES) as s:
        yield s


def _paper(api: Client, name: str = "paper") -> tuple[int, dict[str, tuple[int, str]]]:
    """The paper's community (N = 6, λ† = 20, q = 0.024) with its forecasts, named ``name`` and a
    suffix of its own (the module's tests share one server): id, name → (id, token)."""
    community = api.create_community(
        {
            "name": f"{name} {uuid.uuid4().hex[:8]}",
            "horizon": 6,
            "price_threshold": 20.0,
            "start": "2027-06-01T00:00:00Z",
            "terminal": "stage",
        }
    )
    agents = enroll_paper_agents(api, community.id, community.enrollment_key)
    for a in PAPER_AGENTS:
        aid, token = agents[a["name"]]
        api.with_token(token).put_forecast(community.id, aid, {"supply_kwh": a["supply"]})
    return community.id, agents


class Faults(httpx.BaseTransport):
    """The real loopback transport with a fault in front: the first ``count`` requests matching
    ``method path`` are answered ``status`` (+ ``Retry-After``) — after the server handled them
    (``lose_answer``: a proxy that lost the answer) or instead of it (a refusal). Records every
    request's (method, path, Idempotency-Key)."""

    def __init__(
        self,
        method: str,
        path: str,
        *,
        status: int,
        count: int = 1,
        retry_after: str | None = None,
        lose_answer: bool = False,
        problem: str = "overloaded",
    ) -> None:
        self.inner = httpx.HTTPTransport()
        self.match = (method, path)
        self.status, self.count, self.retry_after = status, count, retry_after
        self.lose_answer, self.problem = lose_answer, problem
        self.seen: list[tuple[str, str, str | None]] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.seen.append((request.method, request.url.path, request.headers.get("idempotency-key")))
        if (request.method, request.url.path) != self.match or self.count == 0:
            return self.inner.handle_request(request)
        self.count -= 1
        if self.lose_answer:
            answer = self.inner.handle_request(request)
            answer.read()
            answer.close()
        headers = {"Retry-After": self.retry_after} if self.retry_after is not None else {}
        body = {"type": PROBLEM_BASE + self.problem, "title": "injected", "status": self.status, "detail": "fault"}
        return httpx.Response(self.status, headers=headers, json=body)

    def close(self) -> None:
        self.inner.close()


def test_client_clear_follows_202_and_location_until_the_run_finished(tmp_path: Path) -> None:
    """An API process without a worker answers 202 + Location (its wait ends after 0.05 s); the
    client polls that Location — the worker starts during its first sleep — and returns the
    finished run.  ``wait=False`` returns the pending run at once."""
    db = tmp_path / "queued.sqlite3"
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=tmp_path).returncode == 0
    api_server = Server(
        db, admin_token=ADMIN, cwd=tmp_path, extra_args=("--no-worker",), MICROCLEAR_WAIT_TIMEOUT_SECONDS="0.05"
    )
    worker: list[Process] = []
    sleeps: list[float] = []

    def sleep(seconds: float) -> None:  # the first wait starts the worker; then a short real pause
        sleeps.append(seconds)
        if not worker:
            worker.append(Process(["worker"], env=service_env(db, ADMIN), cwd=tmp_path, log=tmp_path / "w.log"))
        time.sleep(0.05)

    try:
        api_server.wait_ready()
        with api_server.api(ADMIN, sleep=sleep, poll_seconds=0.25) as api:
            cid, _ = _paper(api)
            pending = api.clear(cid, wait=False)
            assert pending.status == "queued" and pending.prices is None and not sleeps  # the pending run, at once
            run = api.clear(cid, start=_start(api, cid, 1), intervals=5)  # another window: not coalesced
            assert run.status == "succeeded" and run.id == pending.id + 1 and run.window is not None
            assert run.window.start == _start(api, cid, 1) and run.window.interval_count == 5
            assert sleeps and set(sleeps) == {0.25}  # polled at poll_seconds: the 202 carried no Retry-After
            # the worker clears the queued one too, on its other thread (worker_threads = 2), so it
            # may end after the later, shorter window: the paper's max ≈ 20 at t = 3
            first = api.wait_for_run(pending.id, timeout=120)
            assert first.status == "succeeded" and first.argmax_t == 3
            assert first.max_price == pytest.approx(20.0, abs=0.05)
    finally:
        api_server.stop()
        for w in worker:
            w.stop()


def test_client_clear_wait_ends_at_its_timeout_on_the_injected_clock_and_the_run_goes_on(tmp_path: Path) -> None:
    """No worker at all: the run stays queued.  With a clock that only the injected sleep advances,
    ``clear(timeout=2)`` polls at 0.5, 1.0, 1.5 and 2.0 s and then raises ``timeout`` naming the
    run, which is still queued in the service — and no real time was waited for."""
    db = tmp_path / "stuck.sqlite3"
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=tmp_path).returncode == 0
    stuck = Server(
        db, admin_token=ADMIN, cwd=tmp_path, extra_args=("--no-worker",), MICROCLEAR_WAIT_TIMEOUT_SECONDS="0.05"
    )
    now = [0.0]
    sleeps: list[float] = []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        now[0] += seconds

    try:
        stuck.wait_ready()
        with stuck.api(ADMIN, sleep=sleep, clock=lambda: now[0]) as api:
            cid, _ = _paper(api)
            with pytest.raises(MicroclearError) as caught:
                api.clear(cid, timeout=2.0)
            assert caught.value.slug == "timeout" and caught.value.status is None
            assert sleeps == [0.5, 0.5, 0.5, 0.5] and now[0] == 2.0
            run_id = caught.value.extensions["run_id"]
            assert api.get_run(run_id).status == "queued"
    finally:
        stuck.stop()


def _start(api: Client, cid: int, hours: int) -> Any:
    from datetime import timedelta

    return api.get_community(cid).start + timedelta(hours=hours)


def test_client_retries_a_lost_clear_answer_with_the_same_idempotency_key_one_run_not_two(server: Server) -> None:
    """A proxy loses the answer of the first POST /clear (503, Retry-After: 2) after the server
    queued and ran the run.  The client sleeps 2 s (injected) and sends the same request with the
    same Idempotency-Key: the service answers with the run it already made — one run.  Without
    keys the repeat makes a second run."""
    with server.api(ADMIN) as setup:
        cid, _ = _paper(setup)
    faults = Faults("POST", "/clear", status=503, retry_after="2", lose_answer=True)
    sleeps: list[float] = []
    with Client(server.base_url, ADMIN, transport=faults, sleep=sleeps.append) as api:
        run = api.clear(cid)
        assert run.status == "succeeded" and run.max_price == pytest.approx(20.0, abs=0.05)
        posts = [s for s in faults.seen if s[:2] == ("POST", "/clear")]
        assert len(posts) == 2 and posts[0][2] is not None and posts[0][2] == posts[1][2]
        assert sleeps == [2.0]
        assert [r.id for r in api.list_runs(cid)] == [run.id]  # one run
        again = api.clear(cid)  # another logical call: a fresh key, a new run
        assert again.id != run.id
        keys = [s[2] for s in faults.seen if s[:2] == ("POST", "/clear")]
        assert len(keys) == 3 and keys[2] != keys[0]
    unkeyed = Faults("POST", "/clear", status=503, retry_after="2", lose_answer=True)
    with Client(server.base_url, ADMIN, transport=unkeyed, sleep=sleeps.append, idempotency_keys=False) as api:
        api.clear(cid)
        assert all(key is None for _, _, key in unkeyed.seen)
        assert len(api.list_runs(cid)) == 4  # the lost answer's run and the repeat's: two more


def test_client_retries_429_and_503_boundedly_after_retry_after_or_backoff(server: Server) -> None:
    """A read refused twice with 429 (Retry-After: 1) is answered on the third send, after two
    1-second sleeps; a read refused every time is sent ``attempts`` times with doubling backoff
    and then raises the last refusal; a write without a key is not retried after a 503 the route
    may have answered (only after 429 and 503 overloaded, refusals before the route ran)."""
    with server.api(ADMIN) as setup:
        cid = setup.create_community({"name": "retry", "horizon": 6, "price_threshold": 20.0}).id
    path = f"/communities/{cid}"
    refused = Faults("GET", path, status=429, count=2, retry_after="1", problem="rate-limited")
    sleeps: list[float] = []
    with Client(server.base_url, ADMIN, transport=refused, sleep=sleeps.append) as api:
        assert api.get_community(cid).name == "retry"
        assert sleeps == [1.0, 1.0] and len(refused.seen) == 3
    down = Faults("GET", path, status=503, count=100)
    sleeps.clear()
    policy = RetryPolicy(attempts=4, base=0.5, cap=30.0)
    with Client(server.base_url, ADMIN, transport=down, sleep=sleeps.append, retry=policy) as api:
        with pytest.raises(MicroclearError) as caught:
            api.get_community(cid)
        assert caught.value.status == 503 and caught.value.slug == "overloaded"
        assert len(down.seen) == 4 and sleeps == [0.5, 1.0, 2.0]
    busy = Faults("PATCH", path, status=503, count=1, problem="unavailable")
    sleeps.clear()
    with Client(server.base_url, ADMIN, transport=busy, sleep=sleeps.append) as api:
        with pytest.raises(MicroclearError) as caught:
            api.update_community(cid, {"price_threshold": 25.0})
        assert caught.value.slug == "unavailable" and len(busy.seen) == 1 and sleeps == []
    shed = Faults("PATCH", path, status=429, count=1, retry_after="3", problem="rate-limited")
    with Client(server.base_url, ADMIN, transport=shed, sleep=sleeps.append) as api:
        assert api.update_community(cid, {"price_threshold": 25.0}).price_threshold == 25.0
        assert sleeps == [3.0] and len(shed.seen) == 2


def test_client_problem_documents_raise_microclear_error_with_their_fields(server: Server) -> None:
    """422 shaping-cap-exceeded carries type, title, status, detail and the extensions value and
    delta_max; 404, 403 and a validation error name what the service named; no answer at all is a
    MicroclearError too."""
    with server.api(ADMIN) as api:
        cid, agents = _paper(api)
        cap = api.delta_max(cid, "bisection")
        assert cap.delta_max == pytest.approx(0.024, abs=5e-4) and cap.applied
        b1, b1_token = agents["b1"]
        with pytest.raises(MicroclearError) as caught:
            api.with_token(b1_token).update_agent(cid, b1, {"q": 0.03})
        err = caught.value
        assert err.type == "https://microclear.dev/problems/shaping-cap-exceeded"
        assert err.slug == "shaping-cap-exceeded" and err.status == 422
        assert err.title == "Preference exceeds the shaping cap δ_max"
        assert "exceeds the shaping cap" in err.detail and err.instance is None
        assert err.extensions["value"] == 0.03 and err.extensions["delta_max"] == cap.delta_max
        assert "422" in str(err)
        with pytest.raises(MicroclearError) as caught:
            api.get_community(cid + 10**6)
        assert caught.value.status == 404 and caught.value.slug == "not-found"
        with pytest.raises(MicroclearError) as caught:
            api.with_token(b1_token).list_agents(cid)
        assert caught.value.status == 403 and caught.value.slug == "forbidden"
        with pytest.raises(MicroclearError) as caught:
            api.create_community({"name": "bad", "horizon": 0, "price_threshold": 20.0})
        assert caught.value.status == 422 and caught.value.slug == "validation"
        assert any("horizon" in e["loc"] for e in caught.value.extensions["errors"])
        # a route by its method and path (the generic call a new route gets first), read as asked
        first = api.clear(cid)
        assert api.call("GET", "/clearings/{run_id}", path={"run_id": first.id}, returns=RunRead) == first
        assert api.call("GET", "/healthz")["status"] == "ok"
        assert api.call("GET", "/communities/{community_id}/dashboard", path={"community_id": cid}).startswith("<!")
        with pytest.raises(KeyError, match="not a route"):
            api.call("GET", "/nowhere")
        # the OpenADR 3 subset: the community as a program, the run's firm prices as one PRICE event
        assert str(cid) in [p.id for p in api.openadr_programs()] and api.openadr_program(cid).id == str(cid)
        (event,) = api.openadr_events(cid)
        assert event.id == str(first.id) and api.openadr_event(first.id) == event
        assert [iv.payloads[0].values[0] for iv in event.intervals] == first.prices
        with pytest.raises(MicroclearError) as caught:
            api.openadr_event(first.id + 10**6)
        assert caught.value.status == 404
    sleeps: list[float] = []  # no service at all: a read is retried once, then no answer (status None)
    with Client(f"http://127.0.0.1:{free_port()}", ADMIN, retry=RetryPolicy(attempts=2), sleep=sleeps.append) as api:
        with pytest.raises(MicroclearError) as caught:
            api.health()
        assert caught.value.status is None and "ConnectError" in caught.value.detail and sleeps == [0.5]


def test_client_async_clears_waits_and_streams_a_delta_max_job(server: Server) -> None:
    """The async client: the paper's flow, a run queued with wait=False and waited for, a δ_max
    job followed over its event stream to ``end``, a problem as MicroclearError, plots as bytes."""
    with server.api(ADMIN) as setup:
        cid, agents = _paper(setup)
        low, _ = _paper(setup, "paper-at-10")  # no cap: its prices go above λ† = 10
        setup.update_community(low, {"price_threshold": 10.0})

    async def flow() -> None:
        sleeps: list[float] = []

        async def sleep(seconds: float) -> None:
            sleeps.append(seconds)
            await asyncio.sleep(0.02)

        async with AsyncClient(server.base_url, ADMIN, sleep=sleep) as api:
            assert (await api.get_community(cid)).agent_count == 3
            pending = await api.clear(cid, wait=False)
            run = await api.wait_for_run(pending.id)
            assert run.status == "succeeded" and run.argmax_t == 3
            assert run.max_price == pytest.approx(20.0, abs=0.05)
            job = await api.submit_delta_max(cid, "bisection")
            events = [e async for e in api.job_events(job.id)]
            assert events[-1].event == "end" and events[-1].job.status == "succeeded"
            assert all(e.job.id == job.id for e in events)
            latest = await api.latest_delta_max(cid)
            assert latest.id == events[-1].job.result["shaping_result_id"]  # type: ignore[index]
            assert latest.delta_max == pytest.approx(0.024, abs=5e-4)
            svg = await api.prices_plot(run.id)
            assert svg.lstrip().startswith(b"<?xml") and b"<svg" in svg
            b1, b1_token = agents["b1"]
            with pytest.raises(MicroclearError) as caught:
                await api.with_token(b1_token).update_agent(cid, b1, {"q": 1.0})
            assert caught.value.slug == "shaping-cap-exceeded" and caught.value.extensions["value"] == 1.0
            # λ† below the paper's prices and no cap: the run is above it, and says why (alerts)
            above = await api.clear(low)
            assert above.over_threshold and {o.cause for o in above.over_threshold} == {"supply"}
            said = await api.list_alerts(low, kinds=["price_above_threshold", "run_failed"])
            assert [(a.kind, a.run_id, a.data["cause"]) for a in said] == [
                ("price_above_threshold", above.id, "supply")
            ]
            done = await api.acknowledge_alert(low, said[0].id)
            assert done.acknowledged_at is not None
            assert await api.list_alerts(low, acknowledged=False) == []

    asyncio.run(flow())


def test_client_rotates_an_agents_token_and_the_enrollment_key_the_old_ones_stop_working(server: Server) -> None:
    with server.api(ADMIN) as api:
        cid, agents = _paper(api, "rotation")
        aid, old = agents[PAPER_AGENTS[0]["name"]]
        api.with_token(old).get_agent(cid, aid)  # the first token works
        issued = api.rotate_agent_token(cid, aid)
        assert issued.token and issued.token != old
        with pytest.raises(MicroclearError) as refused:
            api.with_token(old).get_agent(cid, aid)
        assert refused.value.status == 401
        assert api.with_token(issued.token).get_agent(cid, aid).id == aid
        with pytest.raises(MicroclearError) as forbidden:  # an agent cannot rotate anything
            api.with_token(issued.token).rotate_enrollment_key(cid)
        assert forbidden.value.status == 403
        other = api.create_community({"name": "rotation keys", "horizon": 6, "price_threshold": 20.0})
        key = api.rotate_enrollment_key(other.id)
        assert key.enrollment_key and key.enrollment_key != other.enrollment_key
        with pytest.raises(MicroclearError) as stale:
            api.with_token(other.enrollment_key).list_agents(other.id)
        assert stale.value.status == 401
