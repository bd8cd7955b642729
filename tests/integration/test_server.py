"""The service as a client sees it: ``microclear serve`` in a subprocess, driven over HTTP with the
Python client (``microclear_client``)."""

from __future__ import annotations

import json
import signal
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import pytest

from microclear_client import Client, MicroclearError
from service.store.db import head_revision as db_head_revision

from .server import ROOT, Process, Server, enroll_paper_agents, microclear, service_env

ADMIN = "integration-admin-token"
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    return tmp_path


def test_serve_refuses_an_unmigrated_database(workdir: Path) -> None:
    db = workdir / "fresh.sqlite3"
    done = microclear("serve", "--port", "0", env=service_env(db, ADMIN), cwd=workdir)
    assert done.returncode == 2
    assert "not migrated" in done.stderr and "microclear db upgrade" in done.stderr


def test_serve_and_db_upgrade_on_a_read_only_database_answer_one_line_and_exit_2(workdir: Path) -> None:
    """Issue 14 (smaller): a read-only SQLite file is a one-line error, not a traceback, for
    ``db upgrade``, ``serve`` (with and without ``--migrate``) and ``worker``.  Read-only twice over:
    the file and its directory lose write permission (enough unless root) and the URL opens it
    with ``mode=ro`` (which binds root too)."""
    import os
    import stat

    folder = workdir / "ro"
    folder.mkdir()
    db = folder / "ro.sqlite3"
    assert microclear("db", "upgrade", "--revision", "0008", env=service_env(db, None), cwd=workdir).returncode == 0
    read_only = f"sqlite:///file:{db}?mode=ro&uri=true"

    def refused(*args: str) -> str:
        done = microclear(*args, env=service_env(read_only, ADMIN), cwd=workdir)
        assert done.returncode == 2, (args, done.stdout, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in done.stderr, (args, done.stderr)
        assert lines[0].startswith("microclear: error: the database") and "readonly" in lines[0], lines
        return lines[0]

    mode = db.stat().st_mode
    os.chmod(db, stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
    os.chmod(folder, stat.S_IRUSR | stat.S_IXUSR)
    try:
        refused("db", "upgrade")
        refused("serve", "--port", "0", "--migrate")
    finally:
        os.chmod(folder, stat.S_IRWXU)
        os.chmod(db, mode)
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=workdir).returncode == 0  # at head now
    refused("serve", "--port", "0")  # migrated, but it cannot write
    refused("worker")


def test_db_upgrade_then_serve_prints_a_generated_admin_token(workdir: Path) -> None:
    db = workdir / "m.sqlite3"
    up = microclear("db", "upgrade", env=service_env(db, None), cwd=workdir)
    assert up.returncode == 0, up.stderr
    head = db_head_revision()
    assert f"revision {head} (head {head})" in up.stdout
    server = Server(db, admin_token=None, cwd=workdir)
    try:
        server.wait_ready()
        line = next(ln for ln in server.output().splitlines() if ln.startswith("admin token"))
        token = line.rsplit(" ", 1)[1]
        with server.api(token) as api:
            assert api.list_communities() == []
            with pytest.raises(MicroclearError) as refused:
                api.with_token("wrong").list_communities()
            assert refused.value.status == 401  # an unknown token: the challenge again
    finally:
        server.stop()


@pytest.fixture
def server(workdir: Path, database: Path | str) -> Iterator[Server]:
    s = Server(database, admin_token=ADMIN, cwd=workdir, extra_args=("--migrate",))
    try:
        s.wait_ready()
        yield s
    finally:
        s.stop()


def _setup_paper(api: Client) -> tuple[int, dict[str, tuple[int, str]]]:
    community = api.create_community(
        {"name": "paper", "horizon": 6, "price_threshold": 20.0, "start": "2027-06-01T00:00:00Z", "terminal": "stage"}
    )
    cid = community.id
    agents = enroll_paper_agents(api, cid, community.enrollment_key)
    for a in PAPER["agents"]:
        aid, tok = agents[a["name"]]
        api.with_token(tok).put_forecast(cid, aid, {"supply_kwh": a["supply"]})
    return cid, agents


def test_server_paper_flow_then_restart_keeps_everything(server: Server, workdir: Path, database: Path | str) -> None:
    with server.api(ADMIN) as api:
        cid, agents = _setup_paper(api)
        # clear: the paper's prices for Q_i = 0.024·I, max ≈ 20 at t = 3
        run = api.clear(cid)
        assert run.status == "succeeded" and run.intervals is not None and run.prices is not None
        assert run.argmax_t == 3 and run.max_price == pytest.approx(20.0, abs=0.05)
        assert run.intervals[3].start == datetime(
            2027, 6, 1, 3, tzinfo=UTC
        )  # the grid origin is ahead: the default window
        # δ_max by bisection through the admin endpoint ≈ 0.024; it becomes the cap
        delta = api.delta_max(cid, "bisection").delta_max
        assert delta == pytest.approx(0.024, abs=5e-4)
        # a PATCH above the cap is rejected with the value and the cap
        b1, b1_token = agents["b1"]
        as_b1 = api.with_token(b1_token)
        with pytest.raises(MicroclearError) as refused:
            as_b1.update_agent(cid, b1, {"q": 0.03})
        assert refused.value.status == 422
        assert refused.value.type == "https://microclear.dev/problems/shaping-cap-exceeded"
        assert refused.value.extensions["value"] == 0.03 and refused.value.extensions["delta_max"] == delta
        # the agent sees only its own schedule
        mine = as_b1.get_run(run.id, schedules=True)
        assert mine.agents is not None and [a.name for a in mine.agents] == ["b1"]
        # a second forecast version for b2, and a run that is not waited for
        b2, b2_token = agents["b2"]
        api.put_forecast(cid, b2, {"supply_kwh": [2.0] * 6})
        queued = api.clear(cid, wait=False)
        assert queued.status in ("queued", "running", "succeeded")
        second = queued.id
        second_run = api.wait_for_run(second)
        assert second_run.status == "succeeded" and second_run.shaping_cap is not None
        assert second_run.shaping_cap.recomputed is True  # b2's forecast changed the cap's inputs
    assert server.stop() in (0, -signal.SIGTERM)  # uvicorn re-raises SIGTERM after a graceful shutdown

    # restart on the same file: communities, agents, forecasts and runs are all still there
    again = Server(database, admin_token=ADMIN, cwd=workdir)
    try:
        again.wait_ready()
        with again.api(ADMIN) as api:
            assert [x.name for x in api.list_communities()] == ["paper"]
            assert {a.name for a in api.list_agents(cid)} == {"b1", "b2", "b3"}
            assert [v.version for v in api.list_forecasts(cid, b2)] == [1, 2]
            assert [r.id for r in api.list_runs(cid)] == [second, run.id]  # newest first
            assert api.get_run(run.id).prices == run.prices
            assert api.replay(run.id).same is True
            assert api.latest_delta_max(cid).method == "bisection"
            # the old agent tokens still work, the (recomputed) cap still holds
            cap = api.get_community(cid).shaping_cap
            assert cap is not None and cap.delta_max is not None
            assert cap.delta_max == second_run.shaping_cap.delta_max and cap.stale is False
            with pytest.raises(MicroclearError) as refused:
                api.with_token(b1_token).update_agent(cid, b1, {"q": 1.5 * cap.delta_max})
            assert refused.value.status == 422
            assert api.with_token(b2_token).get_community(cid).id == cid
    finally:
        again.stop()


def test_standalone_worker_process_runs_the_jobs(workdir: Path, database: Path | str) -> None:
    db = database
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=workdir).returncode == 0
    api = Server(db, admin_token=ADMIN, cwd=workdir, extra_args=("--no-worker",))
    worker: Process | None = None
    try:
        api.wait_ready()
        with api.api(ADMIN) as c:
            assert c.health().worker is False
            cid, _ = _setup_paper(c)
            queued = c.clear(cid, wait=False)
            assert c.get_run(queued.id).status == "queued"  # nobody runs it yet
            worker = Process(
                ["worker", "--threads", "1"], env=service_env(db, ADMIN), cwd=workdir, log=workdir / "w.log"
            )
            # a waiting POST /clear is answered once the other process finished the job
            assert c.clear(cid).max_price == pytest.approx(20.0, abs=0.05)
            assert c.get_run(queued.id).status == "succeeded"
    finally:
        api.stop()
        if worker is not None:
            assert worker.stop() == 0, worker.output()
