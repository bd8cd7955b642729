"""service.worker: jobs claimed once, outcomes recorded, failures as problems (real solver, real SQLite)."""

from __future__ import annotations

import copy
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import SecretStr

from service.config import Settings
from service.domain import communities as registry
from service.domain import runs as jobs
from service.domain import shaping
from service.domain.auth import Principal
from service.schemas import AgentCreate, CommunityCreate, DeltaMaxRequest, ForecastPut
from service.store import db, queue
from service.store import repository as repo
from service.store.models import Community
from service.worker import Worker

from ..api.support import PAPER, paper_agent

ADMIN = Principal("admin")


@pytest.fixture
def factory(tmp_path: Path) -> Iterator[db.SessionFactory]:
    url = f"sqlite:///{tmp_path / 'w.sqlite3'}"
    db.upgrade(url)
    engine = db.make_engine(url)
    yield db.make_session_factory(engine)
    engine.dispose()


def _paper(factory: db.SessionFactory, *, forecasts: bool = True) -> int:
    with db.unit_of_work(factory) as s:
        c = registry.create_community(s, ADMIN, CommunityCreate(name="paper", horizon=6, price_threshold=20.0))
        for a in PAPER["agents"]:
            created = registry.register_agent(s, ADMIN, c.id, AgentCreate(**paper_agent(a["name"])))
            if forecasts:
                registry.put_forecast(s, ADMIN, c.id, created.id, ForecastPut(supply_kwh=a["supply"]))
        return c.id


def _settings() -> Settings:
    return Settings(database_url="sqlite://", admin_token=SecretStr("x"), worker_threads=1)


def test_worker_runs_a_clear_job_and_records_the_run(factory: db.SessionFactory) -> None:
    cid = _paper(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
    done: list[int] = []
    worker = Worker(factory, _settings(), on_done=done.append)
    assert worker.run_once() is True
    assert worker.run_once() is False  # the queue is empty
    assert done == [job_id]
    with db.unit_of_work(factory) as s:
        run = jobs.read_run(s, ADMIN, run_id)
        job = queue.get_job(s, job_id)
        assert job is not None and job.status == "succeeded" and job.finished_at is not None
    assert run.status == "succeeded" and run.argmax_t == 3
    assert run.max_price == pytest.approx(20.0, abs=0.05)


def test_worker_threads_claim_each_job_once(factory: db.SessionFactory) -> None:
    cid = _paper(factory)
    with db.unit_of_work(factory) as s:
        ids = [jobs.submit_clear(s, ADMIN, cid)[1] for _ in range(4)]
    finished: list[int] = []
    lock = threading.Lock()
    all_done = threading.Event()

    def on_done(job_id: int) -> None:
        with lock:
            finished.append(job_id)
            if len(finished) == len(ids):
                all_done.set()

    a = Worker(factory, _settings(), threads=2, on_done=on_done)
    b = Worker(factory, _settings(), threads=1, on_done=on_done)
    a.start()
    b.start()
    try:
        assert all_done.wait(60)
    finally:
        a.stop()
        b.stop()
    assert sorted(finished) == sorted(ids)
    with db.unit_of_work(factory) as s:
        assert all(queue.job_status(s, j) == "succeeded" for j in ids)


def test_worker_records_a_solver_failure_as_the_runs_problem(factory: db.SessionFactory) -> None:
    cid = _paper(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
        # after submission the inputs frozen in the run are made invalid (C(t) = 0 everywhere)
        run = repo.get_run(s, run_id)
        assert run is not None
        snap = copy.deepcopy(run.snapshot)
        for a in snap["inputs"]["agents"]:
            a["forecast"] = {**a["forecast"], "supply_kwh": [0.0] * 6}
        run.snapshot = snap
    Worker(factory, _settings()).run_once()
    with db.unit_of_work(factory) as s:
        got = jobs.read_run(s, ADMIN, run_id)
        job = queue.get_job(s, job_id)
        assert job is not None and job.status == "failed"
    assert got.status == "failed"
    assert got.failure is not None
    assert got.failure["type"].endswith("/invalid-market") and got.failure["rule"] == "assumption_1"


def test_worker_stop_requeues_an_interrupted_bisection(factory: db.SessionFactory) -> None:
    cid = _paper(factory)
    with db.unit_of_work(factory) as s:
        job_id = shaping.submit_delta_max(s, ADMIN, cid, DeltaMaxRequest(method="bisection"))
    worker = Worker(factory, _settings())
    worker._stop.set()  # as if stop() was called while the job runs: it stops at the first step
    assert worker.run_once() is True
    with db.unit_of_work(factory) as s:
        assert queue.job_status(s, job_id) == "queued"
        community = s.get(Community, cid)
        assert community is not None and community.cap_delta_max is None


def test_worker_start_requeues_jobs_of_a_dead_worker_process(factory: db.SessionFactory) -> None:
    import socket
    import subprocess
    import sys

    cid = _paper(factory)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
        claimed = queue.claim(s, f"{socket.gethostname()}:{pid}:deadbeef/0")
        assert claimed is not None and claimed.id == job_id
    worker = Worker(factory, _settings())
    assert worker.recover_orphans() == 1
    assert worker.run_once() is True
    with db.unit_of_work(factory) as s:
        assert queue.job_status(s, job_id) == "succeeded"
        assert jobs.read_run(s, ADMIN, run_id).status == "succeeded"
    assert worker.recover_orphans() == 0
