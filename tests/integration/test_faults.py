"""Faults with real processes: `microclear worker` and `microclear serve` killed with SIGKILL.

Tiny markets (one agent, N = 2: a few ms a solve) and short leases and heartbeats set by
the settings, so that many kills and 100 jobs take seconds.
"""

from __future__ import annotations

import collections
import itertools
import random
import re
import sqlite3
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta
from pathlib import Path
from typing import TypedDict

import httpx
import pytest
from sqlalchemy import Engine, func, select

from microclear_client.models import AgentCreate, ClearRequest, CommunityCreate, ForecastPut
from service.domain import agents, communities, runs, uploads
from service.domain.auth import Principal
from service.store import db
from service.store.models import ClearingRun, Job, WorkerHeartbeat

from .server import Process, Server, database_url, microclear, service_env

ADMIN = "faults-admin-token-0123456789"
ADMIN_P = Principal("admin")
TINY_AGENT = {"name": "t1", "A": [[0.5]], "B": [[1.0]], "H": [[1.0]], "R": [[0.1]], "x0": [1.0], "q": 0.01}


class WorkerEnv(TypedDict):
    """The settings of short leases and heartbeats (typed by key: ``Server(**WORKER_ENV)`` unpacks into
    its ``**env``, not its other keyword arguments)."""

    MICROCLEAR_LEASE_SECONDS: str
    MICROCLEAR_HEARTBEAT_SECONDS: str
    MICROCLEAR_WORKER_POLL_SECONDS: str
    MICROCLEAR_SOLVER_ENGINE: str
    MICROCLEAR_MAX_ATTEMPTS: str


WORKER_ENV: WorkerEnv = {
    "MICROCLEAR_LEASE_SECONDS": "1.0",
    "MICROCLEAR_HEARTBEAT_SECONDS": "0.2",
    "MICROCLEAR_WORKER_POLL_SECONDS": "0.05",
    "MICROCLEAR_SOLVER_ENGINE": "newton",
    "MICROCLEAR_MAX_ATTEMPTS": "50",
}
CLEARED = re.compile(r"job (\d+): run (\d+) cleared")


@pytest.fixture
def migrated() -> Iterator[Callable[[Path | str], db.SessionFactory]]:
    """Migrate a database and open it; its engine is disposed after the test."""
    engines: list[Engine] = []

    def open_db(database: Path | str) -> db.SessionFactory:
        url = database_url(database)
        db.upgrade(url)
        engines.append(db.make_engine(url))
        return db.make_session_factory(engines[-1])

    yield open_db
    for engine in engines:
        engine.dispose()


#: hours of forecast the tiny community has: each submitted clearing takes its own window of them
FORECAST_HOURS = 400


def _tiny_community(factory: db.SessionFactory) -> int:
    with db.unit_of_work(factory) as s:
        c = communities.create_community(s, ADMIN_P, CommunityCreate(name="tiny", horizon=2, price_threshold=20.0))
        a = agents.register_agent(s, ADMIN_P, c.id, AgentCreate(**TINY_AGENT))
        series = ForecastPut(start=c.start, values=[1.0, 2.0] * (FORECAST_HOURS // 2))
        uploads.put_forecast(s, ADMIN_P, c.id, a.id, series)
        return c.id


_next_window = itertools.count()


def _submit(factory: db.SessionFactory, community_id: int, n: int) -> list[int]:
    """n different clearings (windows one hour apart: identical clearings would join one job)."""
    with db.unit_of_work(factory) as s:
        origin = communities.community_or_404(s, community_id).start_at
        out = []
        for _ in range(n):
            start = origin + timedelta(hours=next(_next_window) % (FORECAST_HOURS - 2))
            window = ClearRequest(community_id=community_id, start=start)
            out.append(runs.submit_clear(s, ADMIN_P, community_id, window=window)[1])
        return out


def _worker(database: Path | str, workdir: Path, name: str, *, solve_pool: bool = True) -> Process:
    """``microclear worker --threads 1``; ``solve_pool=False``: its solves on its own thread."""
    isolate = {} if solve_pool else {"MICROCLEAR_ISOLATE_SOLVES": "false"}
    return Process(
        ["worker", "--threads", "1"],
        env=service_env(database, ADMIN, **WORKER_ENV, **isolate),
        cwd=workdir,
        log=workdir / f"{name}.log",
    )


def _wait_done(factory: db.SessionFactory, n_jobs: int, timeout: float) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    while True:
        with factory() as s:
            counts = dict(s.execute(select(Job.status, func.count(Job.id)).group_by(Job.status)).all())
        if counts.get("succeeded", 0) + counts.get("failed", 0) >= n_jobs or time.monotonic() > deadline:
            return {str(k): int(v) for k, v in counts.items()}
        time.sleep(0.1)


def _outcomes(logs: list[Path]) -> collections.Counter[int]:
    """job id → how many times a worker logged (after its commit) that it cleared the job's run."""
    counts: collections.Counter[int] = collections.Counter()
    for path in logs:
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            m = CLEARED.search(line)
            if m:
                counts[int(m.group(1))] += 1
    return counts


def _assert_each_job_done_once(factory: db.SessionFactory, job_ids: list[int], logs: list[Path]) -> None:
    with factory() as s:
        rows = s.execute(select(Job.id, Job.status, Job.lease_token)).all()
        assert {r.id for r in rows} == set(job_ids)
        assert all(r.status == "succeeded" and r.lease_token is None for r in rows), [
            r for r in rows if r.status != "succeeded"
        ]
        cleared = s.execute(select(ClearingRun.job_id, ClearingRun.status, ClearingRun.results)).all()
        assert sorted(r.job_id for r in cleared) == sorted(job_ids)  # one run per job, none lost
        assert all(r.status == "succeeded" and r.results and r.results["prices"] for r in cleared)
    outcomes = _outcomes(logs)
    assert max(outcomes.values(), default=0) == 1, {j: n for j, n in outcomes.items() if n > 1}  # never twice


def test_faults_kill_9_workers_repeatedly_loses_and_duplicates_nothing(
    tmp_path: Path, migrated: Callable[[Path | str], db.SessionFactory]
) -> None:
    database = tmp_path / "faults.sqlite3"
    factory = migrated(database)
    cid = _tiny_community(factory)
    rng = random.Random(6)
    names = [f"w{i}" for i in range(3)]
    # the subject is the worker's leases, not its solve processes: these 27 workers solve on their own
    # threads (a solve pool's forkserver doubles a start's CPU); the workers of the tests below have pools
    procs = {n: _worker(database, tmp_path, f"{n}-0", solve_pool=False) for n in names}
    born = dict.fromkeys(names, time.monotonic())
    logs = [tmp_path / f"{n}-0.log" for n in names]
    job_ids: list[int] = []
    kills = 0
    try:
        time.sleep(2.0)
        while kills < 24 or len(job_ids) < 100:
            if len(job_ids) < 100:
                job_ids += _submit(factory, cid, 5)
            ready = [n for n in names if time.monotonic() - born[n] > 1.5]
            if ready and kills < 24:
                victim = rng.choice(ready)
                procs[victim].kill()
                kills += 1
                log = tmp_path / f"{victim}-{kills}.log"
                logs.append(log)
                procs[victim] = _worker(database, tmp_path, log.stem, solve_pool=False)
                born[victim] = time.monotonic()
            time.sleep(rng.uniform(0.05, 0.35))
        counts = _wait_done(factory, len(job_ids), timeout=120)
        assert counts.get("succeeded") == 100, counts
    finally:
        for p in procs.values():
            p.stop()
    assert kills >= 20
    _assert_each_job_done_once(factory, job_ids, logs)
    with factory() as s:
        assert (s.scalar(select(func.max(Job.attempts))) or 0) >= 1
    check = sqlite3.connect(database)
    try:
        assert check.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        check.close()


def test_faults_three_workers_on_postgres_do_60_jobs_once_each(
    tmp_path: Path, pg_database: str, migrated: Callable[[Path | str], db.SessionFactory]
) -> None:
    factory = migrated(pg_database)
    cid = _tiny_community(factory)
    procs = [_worker(pg_database, tmp_path, f"pg{i}") for i in range(3)]
    try:
        deadline = time.monotonic() + 60
        while True:  # all three are up (their heartbeats are in the database)
            with factory() as s:
                if (s.scalar(select(func.count(WorkerHeartbeat.id))) or 0) >= 3:
                    break
            assert time.monotonic() < deadline, [p.output() for p in procs]
            time.sleep(0.1)
        job_ids = _submit(factory, cid, 60)
        counts = _wait_done(factory, 60, timeout=120)
        assert counts.get("succeeded") == 60, counts
    finally:
        for p in procs:
            p.stop()
    _assert_each_job_done_once(factory, job_ids, [tmp_path / f"pg{i}.log" for i in range(3)])
    with factory() as s:
        per_worker = collections.Counter(w.rsplit("/", 1)[0] for w in s.scalars(select(Job.worker)).all() if w)
    assert len(per_worker) == 3 and sum(per_worker.values()) == 60, per_worker


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_faults_kill_9_api_right_after_201_keeps_the_record(
    tmp_path: Path, kind: str, request: pytest.FixtureRequest
) -> None:
    database: Path | str = tmp_path / "api.sqlite3" if kind == "sqlite" else request.getfixturevalue("pg_database")
    assert microclear("db", "upgrade", env=service_env(database, None), cwd=tmp_path).returncode == 0
    server = Server(database, admin_token=ADMIN, cwd=tmp_path)
    server.wait_ready()
    with server.client(ADMIN) as c:
        r = c.post("/communities", json={"name": "durable", "horizon": 2, "price_threshold": 20.0})
        assert r.status_code == 201
        cid = r.json()["id"]
        key = r.json()["enrollment_key"]
        a = c.post(f"/communities/{cid}/agents", json=TINY_AGENT, headers={"Authorization": f"Bearer {key}"})
        assert a.status_code == 201
    server.kill()
    again = Server(database, admin_token=ADMIN, cwd=tmp_path)
    try:
        again.wait_ready()
        with again.client(ADMIN) as c:
            assert c.get(f"/communities/{cid}").json()["name"] == "durable"
            assert c.get(f"/communities/{cid}/agents/{a.json()['id']}").status_code == 200
            token = a.json()["token"]
            assert c.get(f"/communities/{cid}", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    finally:
        again.stop()
    if kind == "sqlite":
        check = sqlite3.connect(database)
        try:
            assert check.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        finally:
            check.close()


def test_logs_are_json_with_request_ids_and_never_contain_a_token(tmp_path: Path) -> None:
    database = tmp_path / "logs.sqlite3"
    assert microclear("db", "upgrade", env=service_env(database, None), cwd=tmp_path).returncode == 0
    server = Server(database, admin_token=ADMIN, cwd=tmp_path, log_level="info")
    secrets: list[str] = [ADMIN]
    try:
        server.wait_ready()
        with server.client(ADMIN) as c:
            r = c.post("/communities", json={"name": "l", "horizon": 2, "price_threshold": 20.0})
            cid, key = r.json()["id"], r.json()["enrollment_key"]
            secrets.append(key)
            a = c.post(f"/communities/{cid}/agents", json=TINY_AGENT, headers={"Authorization": f"Bearer {key}"})
            token = a.json()["token"]
            secrets.append(token)
            auth = {"Authorization": f"Bearer {token}", "X-Request-ID": "trace-me-42"}
            c.put(f"/communities/{cid}/agents/{a.json()['id']}/forecast", json={"supply_kwh": [1, 2]}, headers=auth)
            assert c.post("/clear", json={"community_id": cid}, headers=auth).status_code == 200
            c.get("/communities", headers={"Authorization": "Bearer wrong-token-value-0123456789"})
            secrets.append("wrong-token-value-0123456789")
            httpx.get(server.base_url + "/nowhere", headers={"Authorization": f"Bearer {token}"})
    finally:
        server.stop()
    out = server.output()
    assert "trace-me-42" in out and '"request_id"' in out and '"status": 201' in out
    for secret in secrets:
        assert secret not in out


@pytest.mark.parametrize("database", ["sqlite", "postgresql"], indirect=True)
def test_faults_a_clear_whose_server_died_mid_wait_is_answered_by_its_run_on_retry(
    database: Path | str, tmp_path: Path, migrated: Callable[[Path | str], db.SessionFactory]
) -> None:
    """Idempotency after a crash (issue 14, finding 12): the key is bound to the run its request
    queued, so a retry gets that run's answer — not 409 for minutes, then a second run."""
    factory = migrated(database)
    cid = _tiny_community(factory)
    key = {"Idempotency-Key": "clear-across-a-crash"}
    body = {"community_id": cid}  # wait=true: the request holds its key while the run is pending
    # no worker: the run stays queued while the request waits; the server is killed meanwhile
    first = Server(database, admin_token=ADMIN, cwd=tmp_path, MICROCLEAR_EMBEDDED_WORKER="false", **WORKER_ENV)
    first.wait_ready()

    def waiting_clear() -> BaseException | None:
        try:
            with first.client(ADMIN) as c:
                c.post("/clear", json=body, headers=key, timeout=120)
        except httpx.TransportError as exc:  # the server died under the request
            return exc
        return None

    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(waiting_clear)
        for _ in range(400):  # until the request has queued its run (and waits for it)
            with db.unit_of_work(factory) as s:
                if s.scalar(select(func.count()).select_from(ClearingRun)) == 1:
                    break
            time.sleep(0.05)
        first.kill()
        assert isinstance(pending.result(timeout=60), httpx.TransportError)
    second = Server(database, admin_token=ADMIN, cwd=tmp_path, **WORKER_ENV)
    second.wait_ready()
    try:
        with second.client(ADMIN) as c:
            r = c.post("/clear", json=body, headers=key)
            assert r.status_code in (200, 202), r.text
            assert r.headers["idempotent-replayed"] == "true"
            run_id = r.json()["id"]
            for _ in range(600):
                if r.status_code == 200:
                    break
                time.sleep(0.05)
                r = c.post("/clear", json=body, headers=key)
            assert r.status_code == 200 and r.json()["status"] == "succeeded" and r.json()["id"] == run_id
        with db.unit_of_work(factory) as s:
            assert s.scalar(select(func.count()).select_from(ClearingRun)) == 1  # never a second run
    finally:
        second.stop()


def test_faults_postgres_connections_killed_under_load_fail_no_job(
    pg_database: str, tmp_path: Path, migrated: Callable[[Path | str], db.SessionFactory]
) -> None:
    """Transient database loss (issue 14, finding 7): while two workers clear 40 jobs, every
    connection of theirs to PostgreSQL is terminated again and again; no job fails for it (each
    is retried or released and claimed again) and each run is cleared once."""
    factory = migrated(pg_database)
    cid = _tiny_community(factory)
    job_ids = _submit(factory, cid, 40)
    workers = [_worker(pg_database, tmp_path, f"w{i}") for i in range(2)]
    for w in workers:  # under load, not at start-up: a worker whose start-up probe is cut off exits (one line)
        for _ in range(600):
            if "running" in w.output() or w.proc.poll() is not None:
                break
            time.sleep(0.1)
        assert "running" in w.output(), w.output()
    # the killer observes on its own connection, the one backend it spares: any other of this
    # process's connections (the factory's pool) is a client backend it terminates, and a pool's
    # pre-ping can pass just before the terminated backend is gone
    killer = db.make_engine(database_url(pg_database))
    kills = 0
    finished = select(func.count(Job.id)).where(Job.status.in_(("succeeded", "failed")))
    try:
        deadline = time.monotonic() + 120
        with killer.connect() as conn:
            while time.monotonic() < deadline:
                kills += int(
                    conn.exec_driver_sql(
                        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE datname = "
                        "current_database() AND pid <> pg_backend_pid() AND backend_type = 'client backend'"
                    ).scalar()
                    or 0
                )
                done = conn.execute(finished).scalar()
                conn.rollback()  # each look a fresh snapshot
                if done == len(job_ids):
                    break
                time.sleep(0.15)
        factory.kw["bind"].dispose()  # the pool's connections were terminated: open new ones
        counts = _wait_done(factory, len(job_ids), timeout=60)
    finally:
        killer.dispose()
        for w in workers:
            w.stop()
    assert kills > 0
    assert counts.get("failed", 0) == 0 and counts.get("succeeded") == len(job_ids), counts
    _assert_each_job_done_once(factory, job_ids, [w.log_path for w in workers])
