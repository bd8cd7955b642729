"""service.worker: jobs claimed once, outcomes recorded, failures as problems (real solver, real SQLite)."""

from __future__ import annotations

import copy
import threading
from datetime import timedelta

import numpy as np
import pytest
from pydantic_core import from_json

from microclear_client.enums import JobKind
from microclear_client.models import ClearRequest, DeltaMaxRequest
from service.bridge import SCHEMA_VERSION, JobCancelledError, Snapshot, sha256_of
from service.bridge.arrays import decode_agents
from service.domain import inputs, shaping, solved
from service.domain import runs as jobs
from service.recent import Recent
from service.store import db, queue
from service.store import repository as repo
from service.store.models import Community
from service.worker import Worker

from .conftest import ADMIN, paper_community, worker_settings


def test_worker_runs_a_clear_job_and_records_the_run(factory: db.SessionFactory) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
    done: list[int] = []
    worker = Worker(factory, worker_settings(), on_done=done.append)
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
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        # four clearings of different windows (identical ones would join one job)
        ids = [
            jobs.submit_clear(s, ADMIN, cid, window=ClearRequest(community_id=cid, intervals=k))[1]
            for k in (3, 4, 5, 6)
        ]
    finished: list[int] = []
    lock = threading.Lock()
    all_done = threading.Event()

    def on_done(job_id: int) -> None:
        with lock:
            finished.append(job_id)
            if len(finished) == len(ids):
                all_done.set()

    a = Worker(factory, worker_settings(), threads=2, on_done=on_done)
    b = Worker(factory, worker_settings(), threads=1, on_done=on_done)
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
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
        # after submission the inputs frozen in the run are made invalid (C(t) = 0 everywhere)
        run = repo.get_run(s, run_id)
        assert run is not None
        snap = copy.deepcopy(run.snapshot)
        for a in snap["inputs"]["agents"]:
            a["forecast"] = {**a["forecast"], "supply_kwh": [0.0] * 6}
        run.snapshot, run.snapshot_hash = snap, sha256_of(snap)  # a run queued with these inputs
    Worker(factory, worker_settings()).run_once()
    with db.unit_of_work(factory) as s:
        got = jobs.read_run(s, ADMIN, run_id)
        job = queue.get_job(s, job_id)
        assert job is not None and job.status == "failed"
    assert got.status == "failed"
    assert got.failure is not None
    assert got.failure["type"].endswith("/invalid-market") and got.failure["rule"] == "assumption_1"


def test_worker_stop_requeues_an_interrupted_bisection(factory: db.SessionFactory) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        job_id = shaping.submit_delta_max(s, ADMIN, cid, DeltaMaxRequest(method="bisection"))
    worker = Worker(factory, worker_settings())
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

    cid = paper_community(factory)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
        claimed = queue.claim(s, f"{socket.gethostname()}:{pid}:deadbeef/0")
        assert claimed is not None and claimed.id == job_id
    worker = Worker(factory, worker_settings())
    assert worker.recover_orphans() == 1
    assert worker.run_once() is True
    with db.unit_of_work(factory) as s:
        assert queue.job_status(s, job_id) == "succeeded"
        assert jobs.read_run(s, ADMIN, run_id).status == "succeeded"
    assert worker.recover_orphans() == 0


def _shape(value: object) -> object:
    """The key structure of a JSON value (lists by their first item): what a schema fixes."""
    if isinstance(value, dict):
        return {k: _shape(v) for k, v in sorted(value.items())}
    if isinstance(value, list):
        return [_shape(value[0])] if value else []
    return type(value).__name__ if value is not None else None


def test_worker_snapshot_of_a_queued_a_failed_and_a_succeeded_run_has_one_schema(
    factory: db.SessionFactory,
) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        ok_run, _ = jobs.submit_clear(s, ADMIN, cid)
        bad_run, _ = jobs.submit_clear(s, ADMIN, cid, window=ClearRequest(community_id=cid, intervals=5))
        run = repo.get_run(s, bad_run)
        assert run is not None
        snap = copy.deepcopy(run.snapshot)  # make the frozen inputs unsolvable: C(t) = 0
        for a in snap["inputs"]["agents"]:
            a["forecast"]["supply_kwh"] = [0.0] * 5
        run.snapshot, run.snapshot_hash = snap, sha256_of(snap)  # a run queued with these inputs
        queued_run, _ = jobs.submit_clear(s, ADMIN, cid, window=ClearRequest(community_id=cid, intervals=4))
        queued = jobs.run_snapshot(s, ADMIN, queued_run)
        frozen = jobs.run_snapshot(s, ADMIN, ok_run)
    worker = Worker(factory, worker_settings())
    assert worker.run_once() and worker.run_once()  # the first two jobs only
    with db.unit_of_work(factory) as s:
        assert jobs.read_run(s, ADMIN, ok_run).status == "succeeded"
        assert jobs.read_run(s, ADMIN, bad_run).status == "failed"
        assert jobs.read_run(s, ADMIN, queued_run).status == "queued"
        snapshots = [jobs.run_snapshot(s, ADMIN, r) for r in (queued_run, bad_run, ok_run)]
    assert snapshots[0] == queued
    dumped = [x.model_dump(mode="json") for x in snapshots]
    assert _shape(dumped[0]) == _shape(dumped[1]) == _shape(dumped[2])
    assert all(d["schema_version"] == SCHEMA_VERSION for d in dumped)

    # the succeeded run solved exactly what was frozen at submission (no cap to recompute)
    assert snapshots[2] == frozen


def test_worker_fails_a_job_whose_payload_does_not_validate_instead_of_looping(factory: db.SessionFactory) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        job = queue.enqueue(s, kind=JobKind.DELTA_MAX, community_id=cid, payload={"method": "bisection"})
        job_id = job.id
    worker = Worker(factory, worker_settings())
    assert worker.run_once() is True
    assert worker.run_once() is False  # not claimed again
    with db.unit_of_work(factory) as s:
        failed = queue.get_job(s, job_id)
        assert failed is not None and failed.status == "failed"
        assert failed.error is not None and failed.error["type"].endswith("/internal")


def test_memory_budget_admits_what_fits_and_wakes_a_waiter_when_memory_frees() -> None:
    """The admission rule of issue 31, finding 8, on its own: a reservation waits while the running
    ones leave too little, runs alone whatever its size, and a waiter proceeds when one releases."""
    from service.worker import MemoryBudget

    budget = MemoryBudget(100)
    assert budget.acquire(60)
    assert budget.acquire(60, timeout=0) is False and budget.waited == 1  # 60 + 60 > 100: it waits
    assert budget.acquire(40, timeout=0)  # 60 + 40 fits
    budget.release(40)
    got = threading.Event()

    def acquire_then_set() -> None:
        if budget.acquire(60):
            got.set()

    waiter = threading.Thread(target=acquire_then_set)
    waiter.start()
    assert not got.wait(0.2)  # still 60 in use
    budget.release(60)
    waiter.join(5)
    assert got.is_set() and budget.used == 60 and budget.peak == 100
    budget.release(60)
    assert budget.acquire(1000) and budget.used == 1000  # alone, a job larger than the budget runs
    budget.release(1000)
    stopping = MemoryBudget(10)
    stopping.acquire(10)
    with pytest.raises(JobCancelledError):
        stopping.acquire(5, should_stop=lambda: True)


def test_worker_runs_two_jobs_that_do_not_fit_together_one_after_the_other(factory: db.SessionFactory) -> None:
    """Two clearings whose estimates together exceed the running budget, on a worker with two
    threads: both succeed, nothing is killed, and the memory reserved at once never exceeded the
    budget (so they never ran together); with room for both they may."""
    ids = []
    for name in ("one", "two"):
        cid = paper_community(factory, name=name)
        with db.unit_of_work(factory) as s:
            ids.append(jobs.submit_clear(s, ADMIN, cid)[1])
        with db.unit_of_work(factory) as s:
            run = repo.run_for_job(s, ids[-1])
            assert run is not None
            estimate = Snapshot.model_validate(run.snapshot).inputs.cost().bytes
    done = threading.Event()
    finished: list[int] = []

    def on_done(job_id: int) -> None:
        finished.append(job_id)
        if len(finished) == 2:
            done.set()

    worker = Worker(factory, worker_settings(max_running_job_memory_bytes=int(1.5 * estimate)), threads=2,
                    on_done=on_done)  # fmt: skip
    worker.start()
    try:
        assert done.wait(60)
    finally:
        worker.stop()
    with db.unit_of_work(factory) as s:
        assert [queue.job_status(s, j) for j in ids] == ["succeeded", "succeeded"]
    assert worker.memory.peak == estimate and worker.memory.used == 0


def test_a_claim_takes_the_snapshot_its_process_queued_which_is_the_stored_one(factory: db.SessionFactory) -> None:
    """The embedded worker does not parse a run's stored snapshot again when its own process just
    queued it: what it takes equals the stored document (and its hash), and only once, so a retry
    of the job reads the row as stored."""
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        queued = jobs.prepare_clear(s, ADMIN, cid)
        run_id, _ = jobs.enqueue_clear(s, ADMIN, queued, keep_parsed=True)
        other = jobs.prepare_clear(s, ADMIN, cid, window=ClearRequest(community_id=cid, intervals=4))
        other_id, _ = jobs.enqueue_clear(s, ADMIN, other)  # as a process without a worker queues it
    with db.unit_of_work(factory) as s:
        run = repo.get_run(s, run_id, results=False)
        assert run is not None
        taken, _ = jobs.queued_document(s, run)
        assert taken is queued.snapshot  # not parsed again
        stored = Snapshot.model_validate(run.snapshot)
        assert taken == stored and taken.sha256() == run.snapshot_hash
        again, _ = jobs.queued_document(s, run)
        assert again == stored and again is not taken  # taken once: a retry reads the row
        row = repo.get_run(s, other_id, results=False)
        assert row is not None and jobs.queued_document(s, row)[0] is not other.snapshot


def test_a_recorded_run_is_kept_as_the_next_window_reads_it(
    store: db.SessionFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker keeps the run it recorded in memory exactly as the next window's freeze would
    decode it from the stored documents (the same prices and schedules, value for value), so that
    freeze reads neither document, and carries the same states x(0) as a process that decodes them
    (on SQLite and PostgreSQL: the key holds the finish time as each database gives it back)."""
    cid = paper_community(store)
    with db.unit_of_work(store) as s:
        run_id, _ = jobs.submit_clear(s, ADMIN, cid)
    assert Worker(store, worker_settings()).run_once()
    with db.unit_of_work(store) as s:
        run = repo.get_run(s, run_id, results=False)
        assert run is not None and run.status == "succeeded"
        key = (repo.database_of(s), run.id, run.finished_at)
        snapshot_text, results_text, blob = repo.run_documents_text(s, run_id)
        community = repo.get_community(s, cid)
        assert community is not None and results_text is not None and blob is not None
        later = inputs.clearing_window(community, start=run.window_start + timedelta(hours=1), intervals=5)
    kept = solved.recall(key)
    results = from_json(results_text)
    assert results["agents"] == []  # in the arrays beside it
    schedules = [(a.inputs, a.states) for a in (arrays.result() for arrays in decode_agents(blob))]
    stored = solved.solved_run(results["prices"], from_json(snapshot_text)["inputs"]["agents"], schedules)
    assert kept is not None and kept.prices == stored.prices and kept.agents.keys() == stored.agents.keys()
    for agent_id, a in kept.agents.items():
        b = stored.agents[agent_id]
        assert (a.A, a.B, a.offset, a.device) == (b.A, b.B, b.offset, b.device)
        assert np.array_equal(a.inputs, b.inputs) and np.array_equal(a.states, b.states)

    def unread(*args: object) -> None:
        raise AssertionError("the run's documents were read again")

    with db.unit_of_work(store) as s, monkeypatch.context() as m:
        m.setattr(repo, "run_documents_text", unread)
        community = repo.get_community(s, cid)
        assert community is not None
        from_memory = inputs.freeze_inputs(s, community, later)
    monkeypatch.setattr(solved, "_kept", Recent(solved.SOLVED_RUNS_KEPT))  # a process that did not record it
    with db.unit_of_work(store) as s:
        community = repo.get_community(s, cid)
        assert community is not None
        decoded = inputs.freeze_inputs(s, community, later)
    assert [a.x0_source for a in from_memory.agents] == ["previous_run"] * 3
    assert [(a.x0, a.x0_from) for a in from_memory.agents] == [(a.x0, a.x0_from) for a in decoded.agents]
    assert from_memory.initial_prices == decoded.initial_prices == results["prices"][1:]


def test_a_prepared_clear_crosses_to_the_solve_process_as_its_stored_text(factory: db.SessionFactory) -> None:
    """The job sent to the solve process carries the snapshot as the JSON text the run stores (one
    form, validated there), not a pickle of its models; a snapshot that is not the stored one (a
    fresher cap) is sent as its models."""
    import pickle

    from service.domain.compute import PreparedClear, RunFrame

    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, _ = jobs.submit_clear(s, ADMIN, cid)
    with db.unit_of_work(factory) as s:
        run = repo.get_run(s, run_id, results=False)
        assert run is not None
        snapshot, text = jobs.queued_document(s, run)
        assert text == repo.run_snapshot_text(s, run_id) and snapshot.sha256() == run.snapshot_hash
        prepared = PreparedClear.of(run.id, snapshot, RunFrame.of(run), text=text)
        other = PreparedClear.of(run.id, snapshot, RunFrame.of(run), solve=snapshot.model_copy(), text=text)
    sent = pickle.dumps(prepared, protocol=5)
    assert text.encode() in sent and len(sent) < len(text) + 4096  # the text, and little else
    got = pickle.loads(sent)
    assert got.snapshot == snapshot and got.frame == prepared.frame and got.stored_cap == prepared.stored_cap
    assert other.text is None and pickle.loads(pickle.dumps(other, protocol=5)).snapshot == snapshot
