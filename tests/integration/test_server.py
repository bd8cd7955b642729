"""The service as a client sees it: ``microclear serve`` in a subprocess, driven over HTTP with httpx."""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.store.db import head_revision as db_head_revision

from .server import ROOT, Process, Server, microclear, service_env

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
        with server.client(token) as c:
            assert c.get("/communities").status_code == 200
        with server.client("wrong") as c:
            assert c.get("/communities").status_code == 401  # an unknown token: the challenge again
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


def _setup_paper(c: httpx.Client) -> tuple[int, dict[str, tuple[int, str]]]:
    r = c.post(
        "/communities", json={"name": "paper", "horizon": 6, "price_threshold": 20.0, "start": "2027-06-01T00:00:00Z"}
    )
    assert r.status_code == 201, r.text
    cid, key = r.json()["id"], r.json()["enrollment_key"]
    agents: dict[str, tuple[int, str]] = {}
    for a in PAPER["agents"]:
        body = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
        r = c.post(f"/communities/{cid}/agents", json=body, headers={"Authorization": f"Bearer {key}"})
        assert r.status_code == 201, r.text
        agents[a["name"]] = (r.json()["id"], r.json()["token"])
        aid, tok = agents[a["name"]]
        r = c.put(
            f"/communities/{cid}/agents/{aid}/forecast",
            json={"supply_kwh": a["supply"]},
            headers={"Authorization": f"Bearer {tok}"},
        )
        assert r.status_code == 200, r.text
    return cid, agents


def test_server_paper_flow_then_restart_keeps_everything(server: Server, workdir: Path, database: Path | str) -> None:
    with server.client(ADMIN) as c:
        cid, agents = _setup_paper(c)
        # clear: the paper's prices for Q_i = 0.024·I, max ≈ 20 at t = 3
        r = c.post("/clear", json={"community_id": cid})
        assert r.status_code == 200, r.text
        run = r.json()
        assert run["status"] == "succeeded"
        assert run["argmax_t"] == 3 and run["max_price"] == pytest.approx(20.0, abs=0.05)
        assert run["intervals"][3]["start"] == "2027-06-01T03:00:00Z"  # the grid origin is ahead: the default window
        # δ_max by bisection through the admin endpoint ≈ 0.024; it becomes the cap
        r = c.post(f"/admin/communities/{cid}/delta-max", json={"method": "bisection"})
        assert r.status_code == 200, r.text
        delta = r.json()["delta_max"]
        assert delta == pytest.approx(0.024, abs=5e-4)
        # a PATCH above the cap is rejected with the value and the cap
        b1, b1_token = agents["b1"]
        r = c.patch(
            f"/communities/{cid}/agents/{b1}", json={"q": 0.03}, headers={"Authorization": f"Bearer {b1_token}"}
        )
        assert r.status_code == 422
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["type"] == "https://microclear.dev/problems/shaping-cap-exceeded"
        assert r.json()["value"] == 0.03 and r.json()["delta_max"] == delta
        # the agent sees only its own schedule
        mine = c.get(f"/clearings/{run['id']}", headers={"Authorization": f"Bearer {b1_token}"}).json()
        assert [a["name"] for a in mine["agents"]] == ["b1"]
        # a second forecast version for b2, and a run that is not waited for
        b2, b2_token = agents["b2"]
        c.put(f"/communities/{cid}/agents/{b2}/forecast", json={"supply_kwh": [2.0] * 6})
        r = c.post("/clear", json={"community_id": cid, "wait": False})
        assert r.status_code == 202 and r.headers["location"] == f"/clearings/{r.json()['id']}"
        second = r.json()["id"]
        for _ in range(600):
            if c.get(f"/clearings/{second}").json()["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.1)
        second_run = c.get(f"/clearings/{second}").json()
        assert second_run["status"] == "succeeded"
        assert second_run["shaping_cap"]["recomputed"] is True  # b2's forecast changed the cap's inputs
    assert server.stop() in (0, -signal.SIGTERM)  # uvicorn re-raises SIGTERM after a graceful shutdown

    # restart on the same file: communities, agents, forecasts and runs are all still there
    again = Server(database, admin_token=ADMIN, cwd=workdir)
    try:
        again.wait_ready()
        with again.client(ADMIN) as c:
            assert [x["name"] for x in c.get("/communities").json()] == ["paper"]
            assert {a["name"] for a in c.get(f"/communities/{cid}/agents").json()} == {"b1", "b2", "b3"}
            versions = c.get(f"/communities/{cid}/agents/{b2}/forecasts").json()
            assert [v["version"] for v in versions] == [1, 2]
            runs = c.get(f"/communities/{cid}/clearings").json()
            assert [r["id"] for r in runs] == [second, run["id"]]  # newest first
            assert c.get(f"/clearings/{run['id']}").json()["prices"] == run["prices"]
            assert c.get(f"/clearings/{run['id']}/replay").json()["same"] is True
            assert c.get(f"/admin/communities/{cid}/delta-max").json()["method"] == "bisection"
            # the old agent tokens still work, the (recomputed) cap still holds
            cap = c.get(f"/communities/{cid}").json()["shaping_cap"]
            assert cap["delta_max"] == second_run["shaping_cap"]["delta_max"] and cap["stale"] is False
            r = c.patch(
                f"/communities/{cid}/agents/{b1}",
                json={"q": 1.5 * cap["delta_max"]},
                headers={"Authorization": f"Bearer {b1_token}"},
            )
            assert r.status_code == 422
            assert c.get(f"/communities/{cid}", headers={"Authorization": f"Bearer {b2_token}"}).status_code == 200
    finally:
        again.stop()


def test_standalone_worker_process_runs_the_jobs(workdir: Path, database: Path | str) -> None:
    db = database
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=workdir).returncode == 0
    api = Server(db, admin_token=ADMIN, cwd=workdir, extra_args=("--no-worker",))
    worker: Process | None = None
    try:
        api.wait_ready()
        with api.client(ADMIN) as c:
            assert c.get("/healthz").json()["worker"] is False
            cid, _ = _setup_paper(c)
            queued = c.post("/clear", json={"community_id": cid, "wait": False})
            assert queued.status_code == 202
            assert c.get(queued.headers["location"]).json()["status"] == "queued"  # nobody runs it yet
            worker = Process(
                ["worker", "--threads", "1"], env=service_env(db, ADMIN), cwd=workdir, log=workdir / "w.log"
            )
            # a waiting POST /clear is answered once the other process finished the job
            r = c.post("/clear", json={"community_id": cid})
            assert r.status_code == 200, r.text
            assert r.json()["max_price"] == pytest.approx(20.0, abs=0.05)
            assert c.get(queued.headers["location"]).json()["status"] == "succeeded"
    finally:
        api.stop()
        if worker is not None:
            assert worker.stop() == 0, worker.output()
