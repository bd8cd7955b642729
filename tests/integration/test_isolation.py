"""Isolated solves (issue 14, finding 5) against a real ``microclear serve``: a solve runs in a
child process with hard limits, so an out-of-memory or runaway solve fails its own job and
never the server, its worker loop or the next job; the wall-clock limit is enforced by
killing the child, not only between the bisection's evaluations."""

from __future__ import annotations

import statistics
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from .server import PAPER_AGENTS, Server, running_server

ADMIN = "isolation-admin-token"

# wall-clock bounds (the time limit + 5 s, a bystander's p99 under 2 s): run alone (the serial marker)
pytestmark = pytest.mark.serial


def _community(c: httpx.Client, name: str, agents: list[dict[str, Any]], horizon: int) -> int:
    """A community of ``agents`` (name, A, B, H, R, x0, q, supply) over ``horizon`` intervals."""
    r = c.post("/communities", json={"name": name, "horizon": horizon, "price_threshold": 20.0})
    assert r.status_code == 201, r.text
    cid, key = r.json()["id"], r.json()["enrollment_key"]
    for a in agents:
        body = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
        r = c.post(f"/communities/{cid}/agents", json=body, headers={"Authorization": f"Bearer {key}"})
        assert r.status_code == 201, r.text
        r = c.put(f"/communities/{cid}/agents/{r.json()['id']}/forecast", json={"supply_kwh": a["supply"]})
        assert r.status_code in (200, 201), r.text
    return int(cid)


def _paper(c: httpx.Client, name: str, horizon: int = 6) -> int:
    """The paper's b1, b2, b3 with their supply repeated over ``horizon`` intervals."""
    agents = [{**a, "supply": [a["supply"][t % len(a["supply"])] for t in range(horizon)]} for a in PAPER_AGENTS]
    return _community(c, name, agents, horizon)


def _big_agents(n: int, d: int, horizon: int) -> list[dict[str, Any]]:
    """``n`` random agents with d = m (stable A, SPD H and R): the engine holds O(n N d²) floats."""
    rng = np.random.default_rng(7)
    agents = []
    for i in range(n):
        A = rng.standard_normal((d, d))
        A *= 0.8 / max(abs(np.linalg.eigvals(A)))
        Qm, _ = np.linalg.qr(rng.standard_normal((d, d)))
        H = (Qm * rng.uniform(0.5, 2.0, d)) @ Qm.T
        agents.append(
            {
                "name": f"big{i}",
                "A": A.tolist(),
                "B": rng.standard_normal((d, d)).tolist(),
                "H": (0.5 * (H + H.T)).tolist(),
                "R": np.eye(d).tolist(),
                "x0": rng.uniform(-1, 1, d).tolist(),
                "q": 0.5,
                "supply": rng.uniform(0.5, 1.5, horizon).tolist(),
            }
        )
    return agents


class Bystander(threading.Thread):
    """GET /healthz and a small community's read, in a loop, timing each answer."""

    def __init__(self, server: Server, path: str) -> None:
        super().__init__(daemon=True)
        self.server, self.path = server, path
        self.latencies: list[float] = []
        self.codes: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        with self.server.client(ADMIN) as c:
            while not self.done.is_set():
                for path in ("/healthz", self.path):
                    t = time.perf_counter()
                    self.codes.append(c.get(path).status_code)
                    self.latencies.append(time.perf_counter() - t)

    def stop(self) -> tuple[list[int], float]:
        self.done.set()
        self.join(30)
        assert self.latencies, "the bystander got no answer"
        return self.codes, statistics.quantiles(self.latencies, n=100)[98] if len(self.latencies) > 1 else 0.0


@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_a_solve_over_its_memory_limit_fails_resources_exceeded_and_the_next_job_succeeds(
    database: Path | str, tmp_path: Path
) -> None:
    """12 agents with d = m = 32 over N = 800 need ~80 MB of Riccati gains alone (the structure-of-arrays
    engine solves it within 256 MiB; the one before it peaked at 655 MB); under a 48 MiB
    allowance the clearing fails ``resources-exceeded`` (memory), the server answers a
    bystander meanwhile, and the next clearing (the paper's) succeeds in a fresh child."""
    env = {"MICROCLEAR_SOLVE_MEMORY_BYTES": str(48 * 2**20), "MICROCLEAR_WORKER_THREADS": "1"}
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server, server.client(ADMIN) as c:
        big = _community(c, "big", _big_agents(12, 32, 800), 800)
        small = _paper(c, "small")
        bystander = Bystander(server, f"/communities/{small}")
        bystander.start()
        r = c.post("/clear", json={"community_id": big})
        codes, p99 = bystander.stop()
        assert r.status_code == 422, r.text
        problem = r.json()
        assert problem["type"].endswith("/resources-exceeded"), problem
        assert problem["resource"] == "memory" and problem["limit"] == "solve_memory_bytes"
        assert "MICROCLEAR_SOLVE_MEMORY_BYTES" in problem["detail"]
        run = c.get(f"/clearings/{problem['run_id']}").json()
        assert run["status"] == "failed" and run["failure"]["type"].endswith("/resources-exceeded")

        ok = c.post("/clear", json={"community_id": small})
        assert ok.status_code == 200, ok.text
        assert ok.json()["status"] == "succeeded"
        assert set(codes) == {200}, codes
        assert p99 < 2.0, p99
        assert server.proc.poll() is None  # the server lives
        assert c.get("/readyz").status_code == 200  # and so does its worker


@pytest.mark.parametrize("database", ["sqlite"], indirect=True)
def test_a_delta_max_past_its_time_limit_is_stopped_at_the_limit(database: Path | str, tmp_path: Path) -> None:
    """δ_max of the paper's agents over N = 1500 takes ≥ 20 s per λ̄* evaluation on the numpy
    kernels (the demand spans hundreds of orders of magnitude: ~75 Newton iterations each; the
    compiled kernels give up on it as ``non_finite`` within seconds, so this server runs on
    numpy); with a 3 s limit (+ 1 s grace) the bisection's own check (between evaluations)
    would end it after the first, ≥ 20 s; the worker kills its process at the limit: the job
    fails ``time_limit`` within limit + 5 s, a bystander keeps its answers, and a clearing
    after it succeeds.  The time runs from a warm worker: a clearing first waits for the solve
    process to start (a job claimed before then waits for it; 5.5 s on a slow machine, which
    failed this test at 8.2 s)."""
    limit = 3.0
    env = {
        "MICROCLEAR_SOLVER_TIME_LIMIT_SECONDS": str(limit),
        "MICROCLEAR_SOLVE_GRACE_SECONDS": "1",
        "MICROCLEAR_WORKER_THREADS": "1",
        "MICROCLEAR_KERNELS": "numpy",
    }
    with running_server(database, admin_token=ADMIN, cwd=tmp_path, **env) as server, server.client(ADMIN) as c:
        slow = _paper(c, "slow", horizon=1500)
        small = _paper(c, "small")
        warm = c.post("/clear", json={"community_id": small})
        assert warm.status_code == 200 and warm.json()["status"] == "succeeded", warm.text
        bystander = Bystander(server, f"/communities/{small}")
        bystander.start()
        started = time.monotonic()
        r = c.post(f"/admin/communities/{slow}/delta-max", json={"method": "bisection"})
        elapsed = time.monotonic() - started
        codes, p99 = bystander.stop()
        assert r.status_code == 503, r.text
        problem = r.json()
        # stopped by the worker's kill at the limit, or by the solver's own check inside the first
        # clearing (δ_max's clearing at q → 0, one Newton solve, checks its limit between iterations)
        assert problem["solver_status"] == "time_limit"
        assert problem.get("limit", "solver_time_limit_seconds") == "solver_time_limit_seconds"
        assert elapsed < limit + 5.0, f"the δ_max ran {elapsed:.1f} s against a {limit:g} s limit"
        job = c.get(f"/jobs/{problem['job_id']}").json()
        assert job["status"] == "failed" and job["error"]["solver_status"] == "time_limit"
        assert set(codes) == {200}, codes
        assert p99 < 2.0, p99
        ok = c.post("/clear", json={"community_id": small})
        assert ok.status_code == 200 and ok.json()["status"] == "succeeded", ok.text
        assert server.proc.poll() is None
