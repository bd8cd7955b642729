"""POST …/delta-max: the safe search by default, its verification, and a denser check (issue 29)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import solver

from .support import AppClient, assert_problem, paper_community, row_counts, running_app


def _post(client: AppClient, cid: int, body: dict[str, Any] | None = None) -> Any:
    return client.post(f"/admin/communities/{cid}/delta-max", json=body)


def test_the_default_method_is_safe_applied_and_says_how_it_was_verified(client: AppClient) -> None:
    c = paper_community(client, "safe-default")
    r = _post(client, c.id)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["method"] == "safe" and body["applied"] is True  # the default method's cap is applied
    v = body["result"]["verification"]
    assert v["verified"] is True and v["assumes_monotone"] is False and v["basis"] == "search"
    assert v["verified_on"]["scan_points"] > 0 and v["verified_on"]["box_points"] == 0
    assert v["verified_on"]["bracket"] == body["result"]["bracket"] and "scan points" in v["statement"]
    assert client.get(f"/admin/communities/{c.id}/delta-max").json()["result"]["verification"] == v
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["method"] == "safe" and cap["delta_max"] == body["delta_max"]


def test_the_paper_s_algorithm_1_by_name_says_it_assumes_monotone(client: AppClient) -> None:
    c = paper_community(client, "paper-bisection")
    body = _post(client, c.id, {"method": "bisection", "apply": False}).json()
    assert body["delta_max"] == pytest.approx(0.0240151, abs=5e-8) and body["applied"] is False
    v = body["result"]["verification"]
    assert v["verified"] is False and v["assumes_monotone"] is True
    assert v["verified_on"] == {"scan_points": 0, "box_points": 0, "box_steps": 0, "bracket": body["result"]["bracket"]}
    theorem = _post(client, c.id, {"method": "theorem2"}).json()
    assert theorem["applied"] is False and theorem["result"]["verification"]["basis"] == "theorem"


def test_scan_and_box_ask_the_safe_search_for_a_denser_check(client: AppClient) -> None:
    c = paper_community(client, "dense")
    plain = _post(client, c.id, {"apply": False}).json()["result"]
    r = _post(client, c.id, {"method": "safe", "scan": 48, "box": 2, "apply": False})
    assert r.status_code == 200, r.text
    dense = r.json()["result"]
    assert dense["options"]["scan"] == 48 and dense["options"]["box"] == 2
    on = dense["verification"]["verified_on"]
    assert on["scan_points"] > plain["verification"]["verified_on"]["scan_points"]
    assert on["box_points"] == 2 * 3 + 2  # the paper's n = 3 coordinate pairs and 2 random points, all ≤ λ†
    planned = solver.planned_clearings("safe", 3, tracking=False, scan=48, box=2)
    assert plain["evaluations"] < dense["evaluations"] <= planned  # what the budget counted covers it


@pytest.mark.parametrize("field", ["scan", "box"])
@pytest.mark.parametrize("method", ["bisection", "regula-falsi", "theorem2", "theorem3"])
def test_scan_and_box_are_refused_for_other_methods_naming_the_field(
    client: AppClient, db_path: Path, method: str, field: str
) -> None:
    c = paper_community(client, f"refused-{method}-{field}")
    before = row_counts(db_path)
    p = assert_problem(_post(client, c.id, {"method": method, field: 4}), 422, "validation")
    assert p["detail"].startswith(f"{field}: ") and "method safe only" in p["detail"]
    assert p["errors"][0]["loc"] == ["body", field]
    assert row_counts(db_path) == before  # nothing queued


@pytest.mark.parametrize(("field", "value"), [("scan", 1), ("scan", 10_001), ("box", -1), ("scan", "48")])
def test_scan_and_box_out_of_bounds_are_validation_problems(client: AppClient, field: str, value: object) -> None:
    c = paper_community(client, f"bounds-{field}-{value}")
    p = assert_problem(_post(client, c.id, {field: value}), 422, "validation")
    assert p["errors"][0]["loc"] == ["body", field]


def test_scan_and_box_above_the_settings_are_refused_as_limits(db_path: Path) -> None:
    """MICROCLEAR_MAX_SCAN_POINTS and MICROCLEAR_MAX_BOX_SAMPLES bound the work a client may ask for."""
    with running_app(db_path, max_scan_points=30, max_box_samples=4) as client:
        c = paper_community(client, "limited")
        for field, value, limit in (("scan", 31, "max_scan_points"), ("box", 5, "max_box_samples")):
            p = assert_problem(_post(client, c.id, {field: value}), 422, "limit-exceeded")
            assert p["limit"] == limit and p["field"] == field and p["value"] == value
            assert f"MICROCLEAR_{limit.upper()}" in p["detail"]
        assert _post(client, c.id, {"scan": 30, "box": 4}).status_code == 200


def test_the_budget_counts_the_scan_and_box_asked_for(db_path: Path) -> None:
    """solver.planned_clearings with the request's scan and box: a budget that holds the default
    safe search refuses a denser one, naming the solves it would take."""
    one = solver.estimate_cost([(3, 2), (3, 2), (3, 2)], 6)  # the paper's b1, b2, b3, N = 6
    default = solver.planned_clearings("safe", 3, tracking=False)
    with running_app(db_path, max_job_flops=default * one.flops) as client:
        c = paper_community(client, "budget")
        assert _post(client, c.id, {"apply": False}).status_code == 200
        p = assert_problem(_post(client, c.id, {"scan": 48, "box": 8}), 422, "limit-exceeded")
        assert p["limit"] == "max_job_flops"
        assert p["estimate"]["solves"] == default + (48 - solver.SCAN_POINTS) + 2 * 3 + 8
