"""Progress of long jobs: bisection steps in GET /jobs/{id} and as server-sent events; who may see a job."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from service.domain import progress
from service.store import queue

from .support import AppClient, assert_problem, paper_community, running_app


def _events(text: str) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for block in text.split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if line and not line.startswith(":"))
        if "event" in fields:
            out.append((fields["event"], json.loads(fields["data"])))
    return out


@pytest.fixture
def slow_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each search step takes ≥ 150 ms (the solver is real; only the progress callback waits): the safe
    search of the paper's example is ~12 steps since its crossing is narrowed by the root finder."""
    real = progress.bisection_recorder

    def recorder(*args: Any, **kwargs: Any) -> Callable[..., None]:
        record = real(*args, **kwargs, min_interval=0.1)

        def slow(*step: Any) -> None:
            time.sleep(0.15)
            record(*step)

        return slow

    monkeypatch.setattr(progress, "bisection_recorder", recorder)


def test_delta_max_job_reports_step_bracket_and_lambda(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "wait": False})
    assert r.status_code == 202, r.text
    job_url = r.headers["location"]
    for _ in range(600):
        job = client.get(job_url).json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.02)
    assert job["status"] == "succeeded", job
    p = job["progress"]
    assert p["phase"] == "bisection" and p["step"] == p["steps"] == 30  # the last step is always recorded
    shaping = client.get(f"/admin/communities/{c.id}/delta-max").json()
    b, d = p["bracket"]
    assert b == shaping["delta_max"] and b < d
    assert p["delta"] in (b, d) and p["price_threshold"] == 20.0
    assert p["lambda_bar"] == pytest.approx(20.0, abs=0.05)  # λ̄*(L_k) closes in on λ†


@pytest.mark.serial
def test_job_events_stream_progress_until_the_job_ends(client: AppClient, slow_steps: None) -> None:
    c = paper_community(client)
    job_url = client.post(f"/admin/communities/{c.id}/delta-max", json={"wait": False}).headers["location"]
    with ThreadPoolExecutor(1) as pool:
        stream = pool.submit(client.get, f"{job_url}/events")
        # the event loop stays free while the stream is open and the bisection runs
        latencies = []
        while not stream.done():
            t0 = time.monotonic()
            assert client.get("/healthz").status_code == 200
            latencies.append(time.monotonic() - t0)
            time.sleep(0.05)
        r = stream.result()
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/event-stream")
    assert max(latencies) < 1.0, latencies
    events = _events(r.text)
    kinds = [k for k, _ in events]
    assert kinds[0] == "job" and kinds[-1] == "end" and kinds.count("end") == 1
    assert events[-1][1]["status"] == "succeeded"
    steps = [e["progress"]["step"] for k, e in events if k == "job" and e["progress"]]
    assert len(steps) >= 3, events  # intermediate steps were streamed while the job ran
    # the default method is the safe search: its scan points, then the narrowing of the crossing
    total = events[-1][1]["progress"]["steps"]
    assert total > 30 and steps == sorted(steps) and steps[-1] == total
    mid = next(e for k, e in events if k == "job" and e["progress"] and e["progress"]["step"] < total)
    assert mid["status"] == "running" and mid["progress"]["steps"] == total
    shaping = client.get(f"/admin/communities/{c.id}/delta-max").json()
    assert shaping["method"] == "safe" and shaping["applied"] is True
    assert shaping["delta_max"] == pytest.approx(0.024, abs=5e-4)  # the paper's δ_max: λ̄* is monotone here


def test_job_events_of_a_finished_job_end_at_once(client: AppClient) -> None:
    c = paper_community(client)
    job_url = client.post(f"/admin/communities/{c.id}/delta-max", json={"wait": False}).headers["location"]
    for _ in range(600):
        if client.get(job_url).json()["status"] == "succeeded":
            break
        time.sleep(0.02)
    assert client.get(f"/communities/{c.id}/dashboard/data").json()["jobs"] == []  # nothing unfinished
    r = client.get(f"{job_url}/events")
    assert r.status_code == 200 and r.text.startswith("retry: 2000")
    assert [k for k, _ in _events(r.text)] == ["job", "end"]


def test_job_auth_admin_or_agent_of_the_community_for_clearing_jobs(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False) as client:  # no worker: the jobs stay queued
        c = paper_community(client)
        other = paper_community(client, "other")
        assert client.post("/clear", json={"community_id": c.id, "wait": False}).status_code == 202
        assert client.post(f"/admin/communities/{c.id}/delta-max", json={"wait": False}).status_code == 202
        jobs = {j["kind"]: j for j in client.get(f"/communities/{c.id}/dashboard/data").json()["jobs"]}
        clear_id, shaping_id = jobs["clear"]["id"], jobs["delta_max"]["id"]
        # an agent of the community sees the clearing job, not the δ_max job, and only the clearing one is listed
        mine = client.get(f"/jobs/{clear_id}", token=c.tokens["b1"])
        assert mine.status_code == 200 and mine.json()["status"] == "queued" and mine.json()["progress"] is None
        agent_jobs = client.get(f"/communities/{c.id}/dashboard/data", token=c.tokens["b1"]).json()["jobs"]
        assert [j["id"] for j in agent_jobs] == [clear_id]
        assert_problem(client.get(f"/jobs/{shaping_id}", token=c.tokens["b1"]), 403, "forbidden")
        assert_problem(client.get(f"/jobs/{clear_id}", token=other.tokens["b1"]), 403, "forbidden")
        assert_problem(client.get(f"/jobs/{clear_id}", token=c.enrollment_key), 403, "forbidden")
        assert_problem(client.get(f"/jobs/{clear_id}", token=None), 401, "unauthorized")
        # unknown ids: 404 for the admin, 403 for an agent (it learns nothing)
        assert_problem(client.get("/jobs/9999"), 404, "not-found")
        assert_problem(client.get("/jobs/9999", token=c.tokens["b1"]), 403, "forbidden")
        # the event stream is authorised the same way, before it starts
        assert_problem(client.get(f"/jobs/{shaping_id}/events", token=c.tokens["b1"]), 403, "forbidden")
        assert_problem(client.get(f"/jobs/{clear_id}/events", token=None), 401, "unauthorized")
        assert_problem(client.get("/jobs/9999/events"), 404, "not-found")


def test_progress_writes_are_throttled(monkeypatch: pytest.MonkeyPatch) -> None:
    writes: list[int] = []

    @contextmanager
    def session(factory: Any) -> Iterator[None]:
        yield None

    monkeypatch.setattr(progress, "unit_of_work", session)
    monkeypatch.setattr(queue, "set_progress", lambda s, job_id, doc: writes.append(doc["step"]))
    clock = iter([0.0, 0.1, 0.2, 0.3, 0.6, 0.7, 1.3, 1.4]).__next__
    record = progress.bisection_recorder(None, 1, min_interval=0.5, clock=clock)  # type: ignore[arg-type]
    for k in range(1, 9):
        record(k, 8, 0.0, 1.0 / k, 0.5 / k, 10.0 + k)
    assert writes == [1, 5, 7, 8]  # the first, then at most one per 0.5 s, and always the last
