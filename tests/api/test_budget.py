"""Job budgets (issue 14, finding 4): sizes each within the limits but too big together are
refused at submission — POST /clear, δ_max and a replay — with 422 naming the estimate
(solver.estimate_cost, from n, d, m and N) and the budget, before anything is queued or solved."""

from __future__ import annotations

import json
from pathlib import Path

import solver

from .support import ROOT, assert_problem, create_community, paper_community, register, row_counts, running_app


def _paper_estimate(solves: int = 1) -> solver.CostEstimate:
    return solver.estimate_cost([(3, 2), (3, 2), (3, 2)], 6, solves=solves)  # the paper's b1, b2, b3, N = 6


def test_budget_a_clearing_over_the_memory_budget_is_refused_naming_estimate_and_budget(db_path: Path) -> None:
    estimate = _paper_estimate()
    with running_app(db_path, max_job_memory_bytes=estimate.bytes - 1) as client:
        c = paper_community(client)
        before = row_counts(db_path)
        p = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "limit-exceeded")
        assert p["limit"] == "max_job_memory_bytes" and p["max"] == estimate.bytes - 1
        assert p["value"] == estimate.bytes and p["estimate"] == estimate.to_dict()
        assert "MICROCLEAR_MAX_JOB_MEMORY_BYTES" in p["detail"] and "3 agents" in p["detail"]
        assert row_counts(db_path) == before  # nothing queued
    with running_app(db_path, max_job_memory_bytes=estimate.bytes) as client:  # at the budget: accepted
        assert client.post("/clear", json={"community_id": c.id}).json()["status"] == "succeeded"


def test_budget_a_delta_max_counts_every_bisection_step(db_path: Path) -> None:
    one = _paper_estimate()
    with running_app(db_path, max_job_flops=10 * one.flops) as client:
        c = paper_community(client)
        assert client.post("/clear", json={"community_id": c.id}).status_code == 200  # one solve: within
        p = assert_problem(
            client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "steps": 20}),
            422,
            "limit-exceeded",
        )
        # 20 steps, the bracket and the clearing at q → 0 (solver.shaping.require_reachable)
        assert p["limit"] == "max_job_flops" and p["estimate"]["solves"] == 31
        assert p["value"] == _paper_estimate(31).flops
        # a closed-form bound is one evaluation, within the budget
        assert client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3"}).status_code == 200


def test_budget_a_replay_over_the_budget_is_refused(db_path: Path) -> None:
    with running_app(db_path) as client:
        c = paper_community(client)
        run_id = client.post("/clear", json={"community_id": c.id}).json()["id"]
        assert client.get(f"/clearings/{run_id}/replay").json()["same"] is True
    with running_app(db_path, max_job_memory_bytes=1024) as client:  # the budget was lowered since
        p = assert_problem(client.get(f"/clearings/{run_id}/replay"), 422, "limit-exceeded")
        assert p["limit"] == "max_job_memory_bytes" and p["value"] == _paper_estimate().bytes


def test_budget_a_safe_delta_max_with_tracking_buildings_counts_its_box_points(db_path: Path) -> None:
    """The safe search checks 2n + 8 points of the box (0, δ]ⁿ in markets with tracking agents
    (buildings track their setpoint): the budget counts them beside the bracket, the scan and the
    steps (solver.planned_clearings), so a budget that holds the search without them refuses it,
    naming the count, while a bisection of the same steps still runs."""
    microgrid = json.loads((ROOT / "examples" / "microgrid.json").read_text(encoding="utf-8"))
    buildings = [a for a in microgrid["agents"] if "building" in a][:2]
    steps = 8
    with running_app(db_path) as client:
        c = create_community(client, "heatwave", horizon=24, price_threshold=microgrid["price_threshold"])
        shapes = []
        for a in buildings:
            body = {"name": a["name"], "building": {k: v for k, v in a["building"].items() if k != "interval_minutes"}}
            r = client.post(f"/communities/{c.id}/agents", json=body, token=c.enrollment_key)
            assert r.status_code == 201, r.text
            shapes.append((len(r.json()["A"]), len(r.json()["B"][0])))
        grid = next(a for a in microgrid["agents"] if a["name"] == "grid")  # the night's supply
        register(client, c, {k: grid[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}, forecast=grid["supply"])
        shapes.append((len(grid["A"]), len(grid["B"][0])))
    one = solver.estimate_cost(shapes, 24)
    without_box = 1 + 10 + steps + 24  # the clearing at q → 0, the bracket allowance, the steps, the scan
    with running_app(db_path, max_job_flops=without_box * one.flops) as client:
        before = row_counts(db_path)
        p = assert_problem(
            client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "safe", "steps": steps}),
            422,
            "limit-exceeded",
        )
        assert p["estimate"]["solves"] == without_box + 2 * len(shapes) + 8  # n = 3 agents
        assert p["value"] == solver.estimate_cost(shapes, 24, solves=without_box + 14).flops > p["max"]
        assert row_counts(db_path) == before  # nothing queued
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "steps": steps})
        assert r.status_code == 200, r.text
