"""POST /clear, the runs, the shaping cap and replay, through the in-process app (real solver)."""

from __future__ import annotations

import time
from datetime import datetime
from pathlib import Path

import pytest

import solver
from tests.solver.markets import agent_json, ill_conditioned_agent

from .support import AppClient, assert_problem, create_community, paper_community, paper_supply, register, row_counts


def test_clear_paper_community_gives_paper_prices(client: AppClient) -> None:
    c = paper_community(client, start="2027-06-01T00:00:00+02:00")  # ahead: the default window starts there
    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    run = r.json()
    assert r.headers["location"] == f"/clearings/{run['id']}"
    assert run["status"] == "succeeded"
    assert len(run["prices"]) == 6
    assert run["argmax_t"] == 3
    assert run["max_price"] == pytest.approx(20.0, abs=0.05)
    assert all(p >= 0 for p in run["prices"])
    assert [i["start"] for i in run["intervals"]][:2] == ["2027-05-31T22:00:00Z", "2027-05-31T23:00:00Z"]
    assert [i["price"] for i in run["intervals"]] == run["prices"]
    assert {a["name"] for a in run["agents"]} == {"b1", "b2", "b3"}
    # balance: Σ_i e_i(t) = 0 for every interval
    for t in range(6):
        assert abs(sum(a["trades"][t] for a in run["agents"])) < 1e-6
    assert run["certificate"]["certified"] is True
    assert run["certificate"]["max_residual"] <= run["certificate"]["tol"] == solver.CERT_TOL
    assert run["certificate"]["rule"] in ("primal", "complementarity", "sign", "price_bound")
    assert run["shaping_cap"] is None
    assert len(run["snapshot_hash"]) == 64


def test_clear_agent_sees_only_its_own_schedule(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post("/clear?include=schedules", json={"community_id": c.id}, token=c.tokens["b2"])
    assert r.status_code == 200, r.text
    assert [a["name"] for a in r.json()["agents"]] == ["b2"]
    run_id = r.json()["id"]
    for name in ("b1", "b3"):
        got = client.get(f"/clearings/{run_id}?include=schedules", token=c.tokens[name]).json()
        assert [a["name"] for a in got["agents"]] == [name]
        assert got["prices"] == r.json()["prices"]
    assert len(client.get(f"/clearings/{run_id}?include=schedules").json()["agents"]) == 3


def test_clear_without_wait_answers_202_with_location(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post("/clear?include=schedules", json={"community_id": c.id, "wait": False})
    assert r.status_code == 202
    assert r.headers["location"] == f"/clearings/{r.json()['id']}"
    assert r.json()["status"] in ("queued", "running", "succeeded")
    for _ in range(400):
        got = client.get(r.headers["location"]).json()
        if got["status"] == "succeeded":
            break
        time.sleep(0.05)
    assert got["status"] == "succeeded"
    assert got["max_price"] == pytest.approx(20.0, abs=0.05)


def test_clear_missing_forecast_is_422_naming_the_agent_and_interval(client: AppClient, db_path: Path) -> None:
    c = paper_community(client, forecasts=False)
    before = row_counts(db_path)
    body = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "missing-forecast")
    assert "'b1'" in body["detail"]
    assert {a["name"] for a in body["agents"]} == {"b1", "b2", "b3"}
    start = client.get(f"/communities/{c.id}").json()["start"]
    assert {a["first_missing"] for a in body["agents"]} == {start.replace("+00:00", "Z")}
    assert row_counts(db_path) == before


def test_delta_max_bisection_becomes_the_cap_and_patch_above_it_is_rejected(client: AppClient) -> None:
    c = paper_community(client)
    assert_problem(client.get(f"/admin/communities/{c.id}/delta-max"), 404, "not-found")
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"})
    assert r.status_code == 200, r.text
    assert r.json()["delta_max"] == pytest.approx(0.02401, abs=2e-4)
    assert r.json()["applied"] is True
    assert client.get(f"/admin/communities/{c.id}/delta-max").json()["id"] == r.json()["id"]
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["method"] == "bisection" and cap["stale"] is False
    aid = c.agents["b1"]
    bad = assert_problem(
        client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 0.03}, token=c.tokens["b1"]),
        422,
        "shaping-cap-exceeded",
    )
    assert bad["value"] == 0.03 and bad["delta_max"] == pytest.approx(r.json()["delta_max"])
    assert "0.03" in bad["detail"] and "0.024" in bad["detail"]
    ok = client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 0.02}, token=c.tokens["b1"])
    assert ok.status_code == 200 and ok.json()["q"] == 0.02


def test_theorem_bound_is_stored_but_not_applied_by_default(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3"})
    assert r.status_code == 200, r.text
    assert r.json()["method"] == "theorem3" and r.json()["applied"] is False
    assert 0 < r.json()["delta_max"] < 0.001
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"] is None


def test_agent_above_cap_is_cleared_at_the_cap_and_recorded(client: AppClient) -> None:
    c = paper_community(client)
    aid = c.agents["b1"]
    assert client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 0.05}).status_code == 200  # before any cap
    cap = client.post(f"/admin/communities/{c.id}/delta-max", json={}).json()["delta_max"]
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert run["shaping_cap"]["delta_max"] == cap and run["shaping_cap"]["recomputed"] is False
    assert run["shaping_cap"]["capped_agents"] == [
        {"agent_id": aid, "name": "b1", "q_norm_submitted": 0.05, "q_norm_solved": cap}
    ]
    b1 = next(a for a in run["agents"] if a["name"] == "b1")
    assert b1["capped_by_shaping"] is True and b1["q_norm_solved"] == cap
    assert run["within_threshold"] is True and run["max_price"] <= 20.0 * (1 + 1e-4)
    # the summary stored as the run finished is the full answer but for the schedules, for every reader
    for token in (None, *c.tokens.values()):
        reader = {} if token is None else {"token": token}
        whole = client.get(f"/clearings/{run['id']}?include=schedules", **reader).json()
        summary = client.get(f"/clearings/{run['id']}", **reader).json()
        assert summary == {**whole, "agents": None}
    mine = client.get(f"/clearings/{run['id']}", token=c.tokens["b1"]).json()["shaping_cap"]["capped_agents"]
    assert [a["name"] for a in mine] == ["b1"]  # an agent sees itself capped, no other agent
    assert client.get(f"/clearings/{run['id']}", token=c.tokens["b2"]).json()["shaping_cap"]["capped_agents"] == []


def test_cap_is_recomputed_before_clearing_when_a_forecast_changes(client: AppClient) -> None:
    c = paper_community(client)
    first = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"}).json()
    aid = c.agents["b1"]
    more = [v + 0.5 for v in paper_supply("b1")]
    assert client.put(f"/communities/{c.id}/agents/{aid}/forecast", json={"supply_kwh": more}).status_code == 200
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is True
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded"
    assert run["shaping_cap"]["recomputed"] is True
    latest = client.get(f"/admin/communities/{c.id}/delta-max").json()
    assert latest["id"] != first["id"] and latest["method"] == "bisection" and latest["applied"] is True
    assert run["shaping_cap"]["delta_max"] == latest["delta_max"] != first["delta_max"]
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is False
    # the run solved the new forecast
    b1 = next(a for a in run["agents"] if a["name"] == "b1")
    assert b1["supply_kwh"] == more
    # a q change alone does not invalidate the cap
    assert client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 0.01}).status_code == 200
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is False


def test_forecast_put_keeps_old_versions(client: AppClient) -> None:
    c = paper_community(client)
    aid, tok = c.agents["b2"], c.tokens["b2"]
    url = f"/communities/{c.id}/agents/{aid}/forecast"
    r = client.put(url, json={"supply_kwh": [1.0] * 6}, token=tok)
    assert r.json()["version"] == 2
    assert client.get(url, token=tok).json()["supply_kwh"] == [1.0] * 6
    versions = client.get(url + "s", token=tok).json()
    assert [v["version"] for v in versions] == [1, 2]
    assert versions[0]["supply_kwh"] == paper_supply("b2")


def test_run_snapshot_replays_to_the_same_prices(client: AppClient) -> None:
    c = paper_community(client)
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    snap = client.get(f"/clearings/{run['id']}/snapshot").json()
    assert {a["name"] for a in snap["inputs"]["agents"]} == {"b1", "b2", "b3"}
    assert all(a["forecast"]["version"] == 1 for a in snap["inputs"]["agents"])
    assert all(p["q"] == 0.024 and p["q_norm_solved"] == 0.024 for p in snap["preferences"])
    community = snap["inputs"]["community"]
    assert community["horizon"] == 6 and community["price_threshold"] == 20.0
    assert {"numpy", "cvxpy", "clarabel", "microclear", "python"} <= set(snap["packages"])
    assert snap["engine"] in solver.ENGINES
    r = client.get(f"/clearings/{run['id']}/replay")
    assert r.status_code == 200, r.text
    assert r.json()["same"] is True
    assert r.json()["snapshot_hash"] == run["snapshot_hash"]
    assert r.json()["prices"] == pytest.approx(run["prices"], rel=1e-9, abs=1e-9)


def test_a_run_stored_before_a_field_existed_still_replays_and_a_tampered_one_does_not(
    client: AppClient, db_path: Path
) -> None:
    """The stored document is what its hash covers: a run written before a snapshot field existed
    (here the cost-to-go's ``terminal_run_id``) replays with the field's default, as it cleared; a
    stored snapshot changed after the fact is refused (409)."""
    import json
    import sqlite3

    from service.bridge import sha256_of

    c = paper_community(client)
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    with sqlite3.connect(db_path) as conn:
        (raw,) = conn.execute("SELECT snapshot FROM clearing_run WHERE id = ?", (run["id"],)).fetchone()
        doc = json.loads(raw)
        del doc["inputs"]["community"]["terminal_run_id"]  # as a version before it wrote it
        conn.execute(
            "UPDATE clearing_run SET snapshot = ?, snapshot_hash = ? WHERE id = ?",
            (json.dumps(doc), sha256_of(doc), run["id"]),
        )
    r = client.get(f"/clearings/{run['id']}/replay")
    assert r.status_code == 200, r.text
    assert r.json()["same"] is True
    doc["inputs"]["community"]["price_threshold"] = 25.0  # changed, its hash not
    with sqlite3.connect(db_path) as conn:
        conn.execute("UPDATE clearing_run SET snapshot = ? WHERE id = ?", (json.dumps(doc), run["id"]))
    assert (
        "does not match its hash"
        in assert_problem(client.get(f"/clearings/{run['id']}/replay"), 409, "conflict")["detail"]
    )


def test_clear_assumption_1_failure_names_the_interval(client: AppClient, db_path: Path) -> None:
    c = paper_community(client, forecasts=False)
    for name, aid in c.agents.items():
        supply = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0] if name == "b1" else [0.0] * 6
        client.put(f"/communities/{c.id}/agents/{aid}/forecast", json={"supply_kwh": supply})
    before = row_counts(db_path)
    body = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "invalid-market")
    assert body["rule"] == "assumption_1" and "C(2)" in body["detail"]
    assert row_counts(db_path) == before


def test_runs_are_listed_per_community(client: AppClient) -> None:
    c = paper_community(client)
    ids = [client.post("/clear?include=schedules", json={"community_id": c.id}).json()["id"] for _ in range(2)]
    listed = client.get(f"/communities/{c.id}/clearings?include=schedules", token=c.tokens["b3"]).json()
    assert [r["id"] for r in listed] == ids[::-1]  # newest first
    assert all([a["name"] for a in r["agents"]] == ["b3"] for r in listed)


def test_the_runs_list_is_summaries_unless_schedules_are_asked_for(client: AppClient) -> None:
    """A run in the list carries its prices, intervals and money but not every agent's schedule
    (52 KB per 22-agent run, 50 a page); ?include=schedules adds them, in the list as in the run's own
    GET and in POST /clear, whose default answer is the same summary."""
    c = paper_community(client)
    answers = [client.post("/clear", json={"community_id": c.id, "intervals": n}).json() for n in (4, 5, 6)]
    assert [a["status"] for a in answers] == ["succeeded"] * 3 and all(a["agents"] is None for a in answers)
    summaries = client.get(f"/communities/{c.id}/clearings?limit=2")
    full = client.get(f"/communities/{c.id}/clearings?limit=2&include=schedules")
    assert [r["id"] for r in summaries.json()] == [r["id"] for r in full.json()]
    for short, whole in zip(summaries.json(), full.json(), strict=True):
        assert short["agents"] is None and len(whole["agents"]) == 3
        assert short == {**whole, "agents": None}  # the same run but for the schedules
        assert client.get(f"/clearings/{whole['id']}?include=schedules").json() == whole  # the run's full body
        assert client.get(f"/clearings/{whole['id']}").json() == short  # and by default its summary
        assert next(a for a in answers if a["id"] == short["id"]) == short  # POST /clear answered the same
    assert "include=schedules" in full.headers["link"] and "include" not in summaries.headers["link"]
    assert len(summaries.content) * 2 < len(full.content)  # 3 agents of 6 intervals: 6.2 KB against 13.4 KB
    assert_problem(client.get(f"/communities/{c.id}/clearings?include=everything"), 422, "validation")


def test_runs_are_listed_a_page_at_a_time_following_the_link(client: AppClient) -> None:
    c = paper_community(client)
    # five different clearings (an identical one still queued would join the first)
    ids = [
        client.post("/clear?include=schedules", json={"community_id": c.id, "wait": False, "intervals": n}).json()["id"]
        for n in range(2, 7)
    ]
    seen, url = [], f"/communities/{c.id}/clearings?limit=2"
    while url:
        page = client.get(url, token=c.tokens["b1"])
        assert page.status_code == 200
        assert len(page.json()) <= 2
        seen += [r["id"] for r in page.json()]
        link = page.headers.get("link")
        url = link.split(">", 1)[0].lstrip("<") if link else ""
    assert seen == ids[::-1]
    last = client.get(f"/communities/{c.id}/clearings?limit=5")
    assert len(last.json()) == 5 and "link" not in last.headers  # no empty page to follow
    assert_problem(client.get(f"/communities/{c.id}/clearings?limit=0"), 422, "validation")
    assert_problem(client.get(f"/communities/{c.id}/clearings?limit=501"), 422, "validation")


def test_delete_agent_removes_it_from_the_next_clearing(client: AppClient) -> None:
    c = paper_community(client)
    assert client.delete(f"/communities/{c.id}/agents/{c.agents['b3']}", token=c.tokens["b3"]).status_code == 204
    assert_problem(client.get(f"/communities/{c.id}/agents/{c.agents['b3']}"), 404, "not-found")
    assert_problem(client.get(f"/communities/{c.id}", token=c.tokens["b3"]), 401, "unauthorized")  # token gone
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert {a["name"] for a in run["agents"]} == {"b1", "b2"}


def test_timestamps_are_utc(client: AppClient) -> None:
    c = paper_community(client, start="2025-01-01T06:00:00-05:00")
    got = client.get(f"/communities/{c.id}").json()
    assert datetime.fromisoformat(got["start"]) == datetime.fromisoformat("2025-01-01T11:00:00+00:00")


def test_openapi_and_docs_are_served(client: AppClient) -> None:
    spec = client.get("/openapi.json", token=None).json()
    for path in ("/communities", "/clear", "/clearings/{run_id}", "/admin/communities/{community_id}/delta-max"):
        assert path in spec["paths"]
    assert client.get("/docs", token=None).status_code == 200
    health = client.get("/healthz", token=None).json()
    assert health["status"] == "ok" and health["revision"] is not None


@pytest.mark.serial
def test_api_answers_while_a_bisection_runs(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "wait": False})
    assert r.status_code == 202 and r.headers["location"].startswith("/jobs/")
    statuses = []
    for _ in range(200):
        statuses.append(client.get(r.headers["location"]).json()["status"])
        if statuses[-1] != "queued":
            break
        time.sleep(0.01)
    t0 = time.perf_counter()
    assert client.get("/healthz", token=None).status_code == 200
    assert client.get(f"/communities/{c.id}").status_code == 200
    assert time.perf_counter() - t0 < 1.0
    for _ in range(600):
        job = client.get(r.headers["location"]).json()
        if job["status"] in ("succeeded", "failed"):
            break
        time.sleep(0.05)
    assert job["status"] == "succeeded" and job["result"]["shaping_result_id"] >= 1
    assert "running" in statuses or job["status"] == "succeeded"


def test_clear_answers_202_when_no_worker_finishes_in_time(db_path: Path) -> None:
    from service.config import Settings
    from service.store.db import make_engine, make_session_factory
    from service.worker import Worker

    from .support import running_app

    with running_app(db_path, embedded_worker=False, wait_timeout_seconds=0.3) as client:
        assert client.get("/healthz").json()["worker"] is False
        c = paper_community(client)
        r = client.post("/clear?include=schedules", json={"community_id": c.id})  # waits 0.3 s, nobody runs the job
        assert r.status_code == 202
        assert r.json()["status"] == "queued" and r.headers["location"] == f"/clearings/{r.json()['id']}"
        engine = make_engine(f"sqlite:///{db_path}")
        try:
            assert Worker(make_session_factory(engine), Settings(database_url="sqlite://")).run_once()
        finally:
            engine.dispose()
        got = client.get(r.headers["location"]).json()
        assert got["status"] == "succeeded" and got["argmax_t"] == 3


def test_the_safe_delta_max_is_applied_by_default_and_says_how_it_was_established(client: AppClient) -> None:
    c = paper_community(client, "safe")
    paper = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "apply": False}).json()
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "safe"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["method"] == "safe" and body["applied"] is True and body["needed"] is True
    assert body["delta_max"] == pytest.approx(paper["delta_max"], rel=1e-6)
    assert body["result"]["monotone_on_scan"] is True and body["result"]["established_by"].startswith("scan")
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["method"] == "safe" and cap["delta_max"] == body["delta_max"]


def test_a_clearing_that_ends_at_the_engines_rounding_floor_says_so_in_its_run(client: AppClient) -> None:
    """A building whose H has condition number 8e7 (tests/solver/markets.py, seed 3): the default
    target 1e-10 is below what double precision resolves, the Newton engine stops at its rounding
    floor with certified prices (solver.engine.FLOOR_FACTOR), and the run records that beside
    the residual it reached, so the coordinator sees how the price was obtained."""
    market = ill_conditioned_agent(3)
    agent = market.agents[0]
    c = create_community(client, "stiff", horizon=market.horizon, start="2027-06-01T00:00:00+02:00")
    body = agent_json(agent)
    forecast = body.pop("supply")
    assert isinstance(forecast, list)
    register(client, c, body, forecast=forecast)
    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["status"] == "succeeded" and run["certificate"]["certified"] is True
    assert run["solver"]["engine"] == "newton" and "fallback" not in run["solver"]
    assert run["solver"]["dual_rounding_floor"] is True
    assert 0.0 < run["solver"]["dual_kkt_residual"] <= 1e3 * 1e-10
    direct = solver.clear(market)
    assert run["prices"] == pytest.approx(list(direct.prices), rel=1e-6, abs=1e-9 * direct.max_price)


def test_a_repeated_clear_answers_its_run_as_the_repeat_asks(client: AppClient) -> None:
    """An Idempotency-Key binds POST /clear to its run, not to the answer's shape: a repeat with
    ?include=schedules gets the same run with the schedules, one without it the summary."""
    c = paper_community(client)
    key = {"Idempotency-Key": "clear-the-day"}
    first = client.post("/clear", json={"community_id": c.id}, headers=key)
    again = client.post("/clear?include=schedules", json={"community_id": c.id}, headers=key)
    third = client.post("/clear", json={"community_id": c.id}, headers=key)
    assert first.status_code == again.status_code == third.status_code == 200
    assert again.headers["idempotent-replayed"] == "true"
    assert first.json()["agents"] is None and [a["name"] for a in again.json()["agents"]] == ["b1", "b2", "b3"]
    assert {**again.json(), "agents": None} == first.json() == third.json()


def test_a_run_stored_without_a_summary_gets_it_from_the_worker_tick(db_path: Path) -> None:
    """A run that finished before migration 0022 has no stored summary: it is summarised from its
    snapshot and results until the worker's tick stores the same summary, once."""
    from sqlalchemy import null, update

    import service.domain.runs as runs
    import service.store.repository as repo
    from service.store.db import unit_of_work
    from service.store.models import ClearingRun

    from .support import running_app

    with running_app(db_path, schedule_tick_seconds=3600) as client:  # the test ticks, not the worker
        c = paper_community(client)
        aid = c.agents["b1"]
        assert client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 0.05}).status_code == 200
        client.post(f"/admin/communities/{c.id}/delta-max", json={})  # a cap that caps b1
        run_id = client.post("/clear", json={"community_id": c.id}).json()["id"]
        readers: list[dict[str, str]] = [{}, *({"token": t} for t in c.tokens.values())]
        summaries = [client.get(f"/clearings/{run_id}", **r).json() for r in readers]
        factory = client.app.state.runtime.factory
        with unit_of_work(factory) as s:
            s.execute(update(ClearingRun).where(ClearingRun.id == run_id).values(summary=null()))  # as 0022 left it
        assert [client.get(f"/clearings/{run_id}", **r).json() for r in readers] == summaries
        assert runs.backfill_summaries(factory) == 1
        assert runs.backfill_summaries(factory) == 0  # stored once
        with unit_of_work(factory) as s:
            row = repo.get_run(s, run_id)
            assert row is not None and row.summary is not None
        assert [client.get(f"/clearings/{run_id}", **r).json() for r in readers] == summaries
        assert summaries[0]["shaping_cap"]["capped_agents"][0]["name"] == "b1"
