"""The guard in front of the routes and the configured limits: request ids, 413, 429, load
shedding, Idempotency-Key, per-setting limits, a busy or full SQLite database, /readyz, /metrics."""

from __future__ import annotations

import asyncio
import sqlite3
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import event

from service.store import db, queue

from .support import (
    ADMIN_TOKEN,
    AppClient,
    assert_problem,
    create_community,
    paper_agent,
    paper_community,
    register,
    row_counts,
    running_app,
    sqlite_url,
)

TINY = {"name": "tiny", "horizon": 2, "price_threshold": 20.0}
TINY_AGENT = {
    "name": "t1",
    "A": [[0.5]],
    "B": [[1.0]],
    "H": [[1.0]],
    "R": [[0.1]],
    "x0": [1.0],
    "q": 0.01,
}


def _jobs(path: Path) -> int:
    return row_counts(path)["job"]


# --- request ids, body size --------------------------------------------------------------


def test_guard_request_id_is_echoed_or_generated(client: AppClient) -> None:
    r = client.get("/healthz", headers={"X-Request-ID": "abc-123.x_y"})
    assert r.headers["x-request-id"] == "abc-123.x_y"
    generated = client.get("/healthz", headers={"X-Request-ID": "bad id\twith spaces"}).headers["x-request-id"]
    assert generated != "bad id\twith spaces" and len(generated) == 32
    assert client.get("/nowhere").headers["x-request-id"]  # errors carry one too


def test_guard_body_above_the_limit_is_413_naming_it(db_path: Path) -> None:
    with running_app(db_path, max_body_bytes=2048) as client:
        big = {"name": "x" * 5000, "horizon": 6, "price_threshold": 20.0}
        body = assert_problem(client.post("/communities", json=big), 413, "payload-too-large")
        assert body["limit"] == "max_body_bytes" and body["max"] == 2048

        async def chunked() -> Any:
            async def gen() -> Any:
                for _ in range(10):
                    yield b" " * 1000

            return await client._client.post(
                "/communities",
                content=gen(),
                headers={"Authorization": f"Bearer {client.token}", "Content-Type": "application/json"},
            )

        assert_problem(client.portal.call(chunked), 413, "payload-too-large")
        assert row_counts(db_path)["community"] == 0


# --- rate limits and load shedding -------------------------------------------------------


@pytest.mark.parametrize("route", ["clear", "register", "admin", "upload"])
def test_guard_rate_limit_per_token_is_429_with_retry_after(db_path: Path, route: str) -> None:
    with running_app(db_path, rate_limit_per_second=0.01, rate_limit_burst=2, embedded_worker=False) as client:
        c = create_community(client, "limits", horizon=2)
        a = register(client, c, TINY_AGENT, forecast=[1.0, 1.0])  # 2nd token of the admin's bucket? no: the key's
        calls = {
            "clear": lambda tok: client.post("/clear", json={"community_id": c.id, "wait": False}, token=tok),
            "register": lambda tok: client.post(
                f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": f"n{id(tok)}"}, token=c.enrollment_key
            ),
            "admin": lambda tok: client.post(
                f"/admin/communities/{c.id}/delta-max", json={"method": "theorem2", "wait": False}, token=tok
            ),
            "upload": lambda tok: client.put(
                f"/communities/{c.id}/agents/{c.agents['t1']}/forecast", json={"supply_kwh": [1.0, 2.0]}, token=tok
            ),
        }
        token = c.tokens["t1"] if route in ("clear", "upload") else client.token
        statuses = [calls[route](token).status_code for _ in range(4)]
        assert 429 in statuses, statuses
        r = calls[route](token)
        problem = assert_problem(r, 429, "rate-limited")
        assert int(r.headers["retry-after"]) >= 1 and problem["limit"] == "rate_limit_per_second"
        if route == "clear":  # another token has its own bucket
            assert client.post("/clear", json={"community_id": c.id, "wait": False}).status_code == 202
        assert a > 0
        assert client.get(f"/communities/{c.id}").status_code == 200  # reads are not rate-limited


def test_guard_full_queue_sheds_clears_with_503(db_path: Path) -> None:
    with running_app(db_path, max_queued_jobs=2, embedded_worker=False) as client:
        c = create_community(client, "queue", horizon=2)
        register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        for n in (1, 2):  # two clearings (identical ones would join, one job)
            assert client.post("/clear", json={"community_id": c.id, "wait": False, "intervals": n}).status_code == 202
        r = client.post("/clear", json={"community_id": c.id, "wait": False, "intervals": 2, "as_of": None})
        assert r.status_code == 202 and _jobs(db_path) == 2  # the same as the second: it joins, needs no room
        other = create_community(client, "queue2", horizon=2)
        register(client, other, TINY_AGENT, forecast=[1.0, 1.0])
        r = client.post("/clear", json={"community_id": other.id, "wait": False})
        assert_problem(r, 503, "overloaded")
        assert r.headers["retry-after"]
        assert _jobs(db_path) == 2


# --- Idempotency-Key ---------------------------------------------------------------------


def test_idempotency_same_key_same_body_replays_other_body_422(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False) as client:
        c = create_community(client, "idem", horizon=2)
        key = {"Idempotency-Key": "agent-t1-0001"}
        first = client.post(f"/communities/{c.id}/agents", json=TINY_AGENT, token=c.enrollment_key, headers=key)
        assert first.status_code == 201
        # every building holds the enrollment key: a repeat never mints the first one's token again
        # (issue 31, finding 5): 409 naming the agent, and the first token keeps working
        again = client.post(f"/communities/{c.id}/agents", json=TINY_AGENT, token=c.enrollment_key, headers=key)
        got = assert_problem(again, 409, "conflict")
        assert (got["rule"], got["agent_id"]) == ("registration-replayed", first.json()["id"])
        assert "token" not in again.text.replace("/token", "").replace("its token", "").replace("issued", "")
        url = f"/communities/{c.id}/agents/{first.json()['id']}"
        assert client.get(url, token=first.json()["token"]).status_code == 200
        assert row_counts(db_path)["agent"] == 1
        # another body under the same key is another request (no 422 telling it the key exists)
        other = client.post(
            f"/communities/{c.id}/agents", json={**TINY_AGENT, "q": 0.02}, token=c.enrollment_key, headers=key
        )
        assert "already has an agent named" in assert_problem(other, 409, "conflict")["detail"]
        # the admin's repeat of its own registration issues the agent a fresh token, revoking the first
        mine = client.post(f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t2"}, headers=key)
        assert mine.status_code == 201
        again = client.post(f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t2"}, headers=key)
        assert again.status_code == 201 and again.headers["idempotent-replayed"] == "true"
        assert {**again.json(), "token": None} == {**mine.json(), "token": None}
        assert again.json()["token"] != mine.json()["token"]
        assert (
            client.get(f"/communities/{c.id}/agents/{mine.json()['id']}", token=mine.json()["token"]).status_code == 401
        )
        other_admin = client.post(f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t3"}, headers=key)
        assert_problem(other_admin, 422, "idempotency-key-reused")
        aid, tok = again.json()["id"], again.json()["token"]
        put = {"supply_kwh": [1.0, 2.0]}
        f1 = client.put(f"/communities/{c.id}/agents/{aid}/forecast", json=put, token=tok, headers=key)
        f2 = client.put(f"/communities/{c.id}/agents/{aid}/forecast", json=put, token=tok, headers=key)
        assert f1.status_code == f2.status_code == 200 and f1.json() == f2.json() and f1.json()["version"] == 1
        assert row_counts(db_path)["forecast"] == 1
        # an error is replayed too (a 4xx is an answer), a different JSON spelling is the same body
        bad = client.put(
            f"/communities/{c.id}/agents/{aid}/forecast",
            json={"supply_kwh": [1.0]},
            token=tok,
            headers={"Idempotency-Key": "k2"},
        )
        assert bad.status_code == 422
        again_bad = client.put(
            f"/communities/{c.id}/agents/{aid}/forecast",
            content=b'{ "supply_kwh" : [1.0] }',
            token=tok,
            headers={"Idempotency-Key": "k2", "Content-Type": "application/json"},
        )
        assert again_bad.status_code == 422 and again_bad.json() == bad.json()
        assert_problem(
            client.post("/clear", json={"community_id": c.id}, headers={"Idempotency-Key": "bad key"}),
            422,
            "validation",
        )


def test_idempotency_50_parallel_identical_clears_make_one_job(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False, rate_limit_burst=100) as client:
        c = create_community(client, "parallel", horizon=2)
        register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        before = _jobs(db_path)
        headers = {"Authorization": f"Bearer {client.token}", "Idempotency-Key": "clear-once"}

        async def burst() -> list[httpx.Response]:
            return list(
                await asyncio.gather(
                    *(
                        client._client.post("/clear", json={"community_id": c.id, "wait": False}, headers=headers)
                        for _ in range(50)
                    )
                )
            )

        responses = client.portal.call(burst)
        statuses = sorted({r.status_code for r in responses})
        assert set(statuses) <= {202, 409}, statuses
        accepted = [r for r in responses if r.status_code == 202]
        assert accepted and all(r.json() == accepted[0].json() for r in accepted)
        for r in responses:
            if r.status_code == 409:
                assert_problem(r, 409, "idempotency-in-flight")
        assert _jobs(db_path) == before + 1
        late = client.post(
            "/clear", json={"community_id": c.id, "wait": False}, headers={"Idempotency-Key": "clear-once"}
        )
        assert late.status_code == 202 and late.json() == accepted[0].json()
        assert _jobs(db_path) == before + 1


def test_idempotency_a_repeat_while_the_first_clear_waits_gets_its_run(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False, wait_timeout_seconds=5) as client:
        c = create_community(client, "inflight", horizon=2)
        register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        headers = {"Authorization": f"Bearer {client.token}", "Idempotency-Key": "slow"}

        async def both() -> tuple[httpx.Response, httpx.Response]:
            first = asyncio.create_task(client._client.post("/clear", json={"community_id": c.id}, headers=headers))
            # the first has queued its run (and bound its key) and now waits for a worker that is not there
            while row_counts(db_path).get("clearing_run", 0) == 0 and not first.done():
                await asyncio.sleep(0.02)
            assert not first.done()
            second = await client._client.post("/clear", json={"community_id": c.id}, headers=headers)
            return await first, second

        first, second = client.portal.call(both)
        assert first.status_code == 202
        # the first request bound its key to the run it queued: the repeat gets that run (pending)
        assert second.status_code == 202 and second.headers["idempotent-replayed"] == "true"
        assert second.json()["id"] == first.json()["id"] and second.headers["location"] == first.headers["location"]
        assert row_counts(db_path)["clearing_run"] == 1


# --- configured limits -------------------------------------------------------------------


def test_limits_are_named_in_the_problem(db_path: Path) -> None:
    with running_app(db_path, max_agents_per_community=1, max_horizon=4, max_state_dim=2, max_input_dim=1) as client:
        p = assert_problem(client.post("/communities", json={**TINY, "horizon": 5}), 422, "limit-exceeded")
        assert p["limit"] == "max_horizon" and p["max"] == 4 and p["field"] == "horizon"
        assert "MICROCLEAR_MAX_HORIZON" in p["detail"]
        c = create_community(client, "lim", horizon=2)
        p = assert_problem(client.post(f"/communities/{c.id}/agents", json=paper_agent("b1")), 422, "limit-exceeded")
        assert p["limit"] == "max_state_dim" and p["value"] == 3
        two_inputs = {**TINY_AGENT, "B": [[1.0, 1.0]], "H": [[1.0, 0.0], [0.0, 1.0]], "R": [[0.1, 0], [0, 0.1]]}
        p = assert_problem(client.post(f"/communities/{c.id}/agents", json=two_inputs), 422, "limit-exceeded")
        assert p["limit"] == "max_input_dim" and p["value"] == 2
        register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        p = assert_problem(
            client.post(f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t2"}), 422, "limit-exceeded"
        )
        assert p["limit"] == "max_agents_per_community" and p["max"] == 1
        aid = c.agents["t1"]
        p = assert_problem(
            client.patch(f"/communities/{c.id}/agents/{aid}", json={"A": [[0.1, 0, 0]] * 3, "x0": [1.0] * 3}),
            422,
            "limit-exceeded",
        )
        assert p["limit"] == "max_state_dim"
        assert row_counts(db_path)["agent"] == 1


def test_limits_series_storage_per_agent_is_a_quota_named_in_the_problem(db_path: Path) -> None:
    """Issue 14 (smaller): an agent's stored series are bounded in uploads and bytes; the refused
    upload stores nothing, and another agent has its own quota."""
    with running_app(db_path, max_series_versions_per_agent=3, max_series_bytes_per_agent=400) as client:
        c = create_community(client, "quota", horizon=2)
        aid = register(client, c, TINY_AGENT, forecast=[1.0, 1.0])  # upload 1
        other = register(client, c, {**TINY_AGENT, "name": "t2"}, forecast=[1.0, 1.0])
        url = f"/communities/{c.id}/agents/{aid}/forecast"
        tok = c.tokens["t1"]
        for _ in range(2):  # uploads 2 and 3
            assert client.put(url, json={"supply_kwh": [2.0, 2.0]}, token=tok).status_code == 200
        p = assert_problem(client.put(url, json={"supply_kwh": [3.0, 3.0]}, token=tok), 422, "limit-exceeded")
        assert p["limit"] == "max_series_versions_per_agent" and p["value"] == 4 and p["max"] == 3
        assert p["field"] == "values" and "MICROCLEAR_MAX_SERIES_VERSIONS_PER_AGENT" in p["detail"]
        assert len(client.get(url + "s", token=tok).json()) == 3
        # bytes: one long series of the other agent does not fit in 400 bytes of JSON
        long = {"start": "2026-01-01T00:00:00Z", "values": [1.234567] * 100}
        p = assert_problem(
            client.put(f"/communities/{c.id}/agents/{other}/forecast", json=long, token=c.tokens["t2"]),
            422,
            "limit-exceeded",
        )
        assert p["limit"] == "max_series_bytes_per_agent" and p["max"] == 400 and p["value"] > 400
        assert row_counts(db_path)["forecast"] == 4


def test_limits_bisection_steps(db_path: Path) -> None:
    with running_app(db_path, max_bisection_steps=8) as client:
        c = paper_community(client)
        p = assert_problem(
            client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "steps": 9}),
            422,
            "limit-exceeded",
        )
        assert p["limit"] == "max_bisection_steps" and p["field"] == "steps"
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "steps": 8})
        assert r.status_code == 200, r.text
        assert r.json()["result"]["options"]["steps"] == 8


def test_limits_solver_time_limit_fails_the_run_with_its_status(db_path: Path) -> None:
    with running_app(db_path, solver_time_limit_seconds=1e-9) as client:
        c = paper_community(client)
        r = client.post("/clear", json={"community_id": c.id})
        p = assert_problem(r, 503, "solver-failure")
        assert p["solver_status"] == "time_limit" and "time limit" in p["detail"]
        run = client.get(f"/clearings/{p['run_id']}").json()
        assert run["status"] == "failed" and run["prices"] is None and run["max_price"] is None
        assert run["failure"]["solver_status"] == "time_limit"
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"})
        assert assert_problem(r, 503, "solver-failure")["solver_status"] == "time_limit"
        assert client.get(f"/communities/{c.id}").json()["shaping_cap"] is None


# --- a busy or full SQLite database ------------------------------------------------------


def test_sqlite_busy_is_503_with_retry_after_never_500(db_path: Path) -> None:
    with running_app(db_path, sqlite_busy_timeout_ms=100, embedded_worker=False) as client:
        c = create_community(client, "busy", horizon=2)
        empty = create_community(client, "empty", horizon=2)
        register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        holder = sqlite3.connect(db_path, isolation_level=None, timeout=5)
        try:
            holder.execute("BEGIN IMMEDIATE")  # another writer holds the write lock
            for method, path, body in (
                ("POST", "/communities", TINY),
                ("POST", f"/communities/{c.id}/agents", {**TINY_AGENT, "name": "t2"}),
                ("POST", "/clear", {"community_id": c.id}),
            ):
                r = client.request(method, path, json=body)
                assert_problem(r, 503, "unavailable")
                assert r.headers["retry-after"] == "1"
            assert client.get(f"/communities/{c.id}").status_code == 200  # readers are not blocked (WAL)
            # a clearing is frozen and checked in a read: what is wrong with it is said without the lock
            assert_problem(client.post("/clear", json={"community_id": empty.id}), 409, "no-agents")
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        assert client.post("/communities", json=TINY).status_code == 201


def test_sqlite_disk_full_is_a_problem_then_normal_service(db_path: Path) -> None:
    from service.config import Settings
    from service.worker import Worker

    with running_app(db_path, embedded_worker=False, rate_limit_burst=1000) as client:
        c = paper_community(client)
        engine = client.app.state.runtime.engine
        limit: list[int | None] = [None]

        def cap_pages(dbapi_connection: Any, _record: Any, _proxy: Any) -> None:
            cur = dbapi_connection.cursor()
            cur.execute(f"PRAGMA max_page_count = {limit[0] or 2147483646}")
            cur.close()

        event.listen(engine, "checkout", cap_pages)
        try:
            with engine.connect() as conn:
                limit[0] = int(conn.exec_driver_sql("PRAGMA page_count").scalar() or 0)
            # no page may be added any more: queue clearings (of different windows: identical ones
            # join one job) until the database is full
            start = datetime.fromisoformat(client.get(f"/communities/{c.id}").json()["start"])
            for offset, n in [(k, n) for k in range(6) for n in range(1, 7 - k)]:
                window = {"start": (start + timedelta(hours=offset)).isoformat(), "intervals": n}
                resp = client.post("/clear", json={"community_id": c.id, "wait": False, **window})
                if resp.status_code != 202:
                    break
            assert_problem(resp, 507, "storage-full")
            assert resp.headers["retry-after"]
            before = row_counts(db_path)
            assert before["job"] == before["clearing_run"] >= 1  # no job without its run, nor the reverse
            assert_problem(client.post("/clear", json={"community_id": c.id}), 507, "storage-full")
            assert row_counts(db_path) == before
            limit[0] = None  # space is back: the queued runs are solved, new requests work
            worker = Worker(db.make_session_factory(engine), Settings(database_url="sqlite://"))
            while worker.run_once():
                pass
            runs = client.get(f"/communities/{c.id}/clearings").json()
            assert len(runs) == before["clearing_run"]
            assert all(r["status"] == "succeeded" and r["prices"] for r in runs)
            assert client.post("/communities", json=TINY).status_code == 201
        finally:
            event.remove(engine, "checkout", cap_pages)
        check = sqlite3.connect(db_path)
        try:
            assert check.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        finally:
            check.close()


# --- operations --------------------------------------------------------------------------


def test_readyz_checks_database_and_worker(db_path: Path) -> None:
    with running_app(db_path) as client:
        r = client.get("/readyz", token=None)
        assert r.status_code == 200 and r.json()["database"] == "ok", r.text
        assert r.json()["worker"].startswith("embedded")
    with running_app(db_path, embedded_worker=False) as client:
        assert_problem(client.get("/readyz", token=None), 503, "not-ready")
        engine = db.make_engine(sqlite_url(db_path))
        try:
            with db.unit_of_work(db.make_session_factory(engine)) as s:
                queue.beat(s, "elsewhere:1:abc", host="elsewhere", pid=1, threads=1)
        finally:
            engine.dispose()
        r = client.get("/readyz", token=None)
        assert r.status_code == 200 and r.json()["worker"].startswith("external"), r.text


def test_metrics_are_prometheus_text(client: AppClient) -> None:
    c = create_community(client, "m", horizon=2)
    register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
    assert client.post("/clear", json={"community_id": c.id}).status_code == 200
    r = client.get("/metrics", token=None)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    for name in (
        "microclear_http_request_duration_seconds_bucket",
        'microclear_jobs{status="queued"}',
        "microclear_job_duration_seconds_count",
        "microclear_solver_iterations_bucket",
    ):
        assert name in text, name
    assert 'route="/clear"' in text
    assert 'microclear_jobs{status="succeeded"} 1.0' in text


def test_metrics_label_made_up_methods_as_one_and_stay_small(client: AppClient) -> None:
    """/metrics (issue 14, finding 2): 500 requests with made-up methods add one series, not 500."""
    client.get("/metrics", token=None)
    before = len(client.get("/metrics", token=None).content)
    for i in range(500):
        client.request(f"M{i:03d}X", "/healthz", token=None)
    text = client.get("/metrics", token=None).text
    assert 'method="other"' in text and "M000X" not in text and "M499X" not in text
    assert len(text.encode()) < before + 4000  # the "other" series (its buckets), not 500 of them


def test_metrics_need_a_token_unless_public(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False, metrics_public=False) as client:
        c = create_community(client, "m", horizon=2)
        a = register(client, c, TINY_AGENT, forecast=[1.0, 1.0])
        assert_problem(client.get("/metrics", token=None), 401, "unauthorized")
        assert_problem(client.get("/metrics", token=c.tokens["t1"]), 403, "forbidden")
        assert client.get("/metrics").status_code == 200  # the admin
        assert a is not None
    with running_app(db_path, embedded_worker=False, metrics_token="scrape-me-0123456789") as client:
        assert client.get("/metrics", token="scrape-me-0123456789").status_code == 200
        assert_problem(client.get("/metrics", token=None), 401, "unauthorized")


SPELLINGS = ("Bearer {}", "bearer {}", "BEARER   {}", "Bearer {}  ", "  bEaReR\t{}".replace("\t", " "))


def test_guard_every_spelling_of_one_token_shares_its_bucket_and_its_idempotency_keys(db_path: Path) -> None:
    with running_app(db_path, rate_limit_per_second=0.01, rate_limit_burst=3, embedded_worker=False) as client:
        c = create_community(client, "spellings", horizon=2)
        aid = register(client, c, TINY_AGENT)
        # uploaded by the admin: an upload of the agent would take a token of the bucket under test
        assert (
            client.put(f"/communities/{c.id}/agents/{aid}/forecast", json={"supply_kwh": [1.0, 1.0]}).status_code == 200
        )
        token = c.tokens["t1"]

        def clear(spelling: str, **headers: str) -> httpx.Response:
            auth = {"Authorization": spelling.format(token), **headers}
            return client.post("/clear", json={"community_id": c.id, "wait": False}, token=None, headers=auth)

        statuses = [clear(s).status_code for s in SPELLINGS]
        assert statuses[:3] == [202, 202, 202] and statuses[3:] == [429, 429], statuses
    with running_app(db_path, embedded_worker=False) as client:
        replies = [clear(s, **{"Idempotency-Key": "one-clear"}) for s in SPELLINGS[:3]]
        assert [r.status_code for r in replies] == [202, 202, 202]
        assert len({r.json()["id"] for r in replies}) == 1  # one run, replayed for the other spellings
        assert [r.headers.get("idempotent-replayed") for r in replies[1:]] == ["true", "true"]


def test_idempotency_no_usable_token_is_ever_stored(db_path: Path) -> None:
    """A registration with an Idempotency-Key stores its answer for repeats — without the token."""
    with running_app(db_path, embedded_worker=False) as client:
        c = create_community(client, "sealed", horizon=2)
        key = {"Idempotency-Key": "register-once"}
        tokens = []
        for _ in range(3):  # the admin's repeats: each issues the agent a fresh token
            r = client.post(f"/communities/{c.id}/agents", json=TINY_AGENT, headers=key)
            assert r.status_code == 201, r.text
            tokens.append(r.json()["token"])
        assert len(set(tokens)) == 3 and row_counts(db_path)["agent"] == 1
        by_key = client.post(f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t9"}, token=c.enrollment_key,
                             headers=key)  # fmt: skip
        assert (
            by_key.status_code == 201
            and client.post(
                f"/communities/{c.id}/agents", json={**TINY_AGENT, "name": "t9"}, token=c.enrollment_key, headers=key
            ).status_code
            == 409
        )  # the enrollment key's repeat: no token at all
        tokens.append(by_key.json()["token"])
        aid = r.json()["id"]
        statuses = [client.get(f"/communities/{c.id}/agents/{aid}", token=t).status_code for t in tokens]
        assert statuses == [401, 401, 200, 403]  # only the newest works (t9's token is another agent's)
    data = b"".join(p.read_bytes() for p in db_path.parent.glob(db_path.name + "*"))
    for secret in (*tokens, c.enrollment_key, ADMIN_TOKEN):
        assert secret.encode() not in data


@pytest.mark.parametrize(
    ("host", "loopback"),
    [("127.0.0.1", True), ("::1", True), ("localhost", True), ("0.0.0.0", False), ("10.1.2.3", False)],
)
def test_serve_keeps_metrics_public_only_on_a_loopback_bind(host: str, loopback: bool) -> None:
    from service.cli.server import _loopback

    assert _loopback(host) is loopback


def test_guard_identical_pending_clears_join_and_a_community_has_its_own_quota(db_path: Path) -> None:
    """Queue fairness (issue 14, finding 3): the same clearing asked twice while it waits is one
    run; one community's backlog is capped by its quota and does not block another's clear."""
    with running_app(db_path, embedded_worker=False, max_queued_per_community=3, rate_limit_burst=100) as client:
        a = create_community(client, "busy", horizon=6)
        register(client, a, TINY_AGENT, forecast=[1.0] * 6)
        b = create_community(client, "bystander", horizon=2)
        register(client, b, TINY_AGENT, forecast=[1.0] * 2)
        first = client.post("/clear", json={"community_id": a.id, "wait": False})
        again = client.post("/clear", json={"community_id": a.id, "wait": False}, token=a.tokens["t1"])
        assert first.status_code == again.status_code == 202
        assert again.json()["id"] == first.json()["id"] and row_counts(db_path)["clearing_run"] == 1
        # other windows are other clearings: up to the quota of 3 queued jobs
        start = datetime.fromisoformat(first.json()["window"]["start"])
        for k in (1, 2):
            later = (start + timedelta(hours=k)).isoformat()
            r = client.post("/clear", json={"community_id": a.id, "wait": False, "start": later, "intervals": 1})
            assert r.status_code == 202, r.text
        late = (start + timedelta(hours=3)).isoformat()
        full = client.post("/clear", json={"community_id": a.id, "wait": False, "start": late, "intervals": 1})
        assert assert_problem(full, 503, "overloaded")["limit"] == "max_queued_per_community"
        assert client.post("/clear", json={"community_id": b.id, "wait": False}).status_code == 202
