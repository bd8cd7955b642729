"""POST …/delta-max with method 'regula-falsi' (issue 15, point 6): Algorithm 1's δ_max in fewer clearings."""

from __future__ import annotations

import pytest

from .support import AppClient, assert_problem, paper_community


def test_the_root_finder_gives_algorithm_1s_cap_and_is_applied_by_default(client: AppClient) -> None:
    c = paper_community(client, "root")
    paper = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection", "apply": False}).json()
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "regula-falsi"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["method"] == "regula-falsi" and body["applied"] is True and body["needed"] is True
    width = paper["result"]["bracket"][1] - paper["result"]["bracket"][0]
    assert abs(body["delta_max"] - paper["delta_max"]) <= width
    # the solves, counted: the bracketing and each trial of the trace, against the bisection's 31
    result = body["result"]
    assert result["evaluations"] == 1 + result["doublings"] + len(result["trace"]) <= 12
    assert len(paper["result"]["trace"]) == 30
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["method"] == "regula-falsi" and cap["delta_max"] == body["delta_max"]


def test_an_unknown_method_is_a_problem_naming_the_field(client: AppClient) -> None:
    c = paper_community(client, "root2")
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "secant"})
    body = assert_problem(r, 422, "validation")
    assert "method" in r.text and "regula-falsi" in r.text, body


@pytest.mark.parametrize("method", ["regula-falsi"])
def test_the_root_finder_reports_progress_steps(client: AppClient, method: str) -> None:
    c = paper_community(client, "root3")
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": method, "steps": 12})
    assert r.status_code == 200, r.text
    bracket = r.json()["result"]["bracket"]
    assert bracket[1] - bracket[0] <= 2.0**-12
