"""Small hostile inputs and leaks (issue 14, "smaller") and a newcomer's rough edges (issue 16):
each answers a clear 4xx or is rendered safely, through the in-process app with the real solver."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from service.web.middleware import body_table

from .support import (
    AppClient,
    assert_problem,
    create_community,
    paper_agent,
    paper_community,
    paper_supply,
    register,
)


@pytest.mark.parametrize(("path", "allowed"), [("/healthz", "GET, HEAD"), ("/clear", "POST")])
def test_a_405_names_the_methods_the_path_serves(client: AppClient, path: str, allowed: str) -> None:
    r = client.request("DELETE", path)
    assert_problem(r, 405, "method-not-allowed")
    assert r.headers["allow"] == allowed


def test_a_405_on_a_path_with_parameters_lists_every_method_of_it(client: AppClient) -> None:
    c = paper_community(client, "allow")
    r = client.request("POST", f"/communities/{c.id}")
    assert_problem(r, 405, "method-not-allowed")
    assert {"GET", "HEAD", "PATCH"} <= set(r.headers["allow"].split(", ")) and "POST" not in r.headers["allow"]


def test_healthz_names_the_kind_of_database_never_its_url(client: AppClient, db_path: object) -> None:
    body = client.get("/healthz", token=None).json()
    assert body["database"] == "sqlite"
    assert str(db_path) not in client.get("/healthz", token=None).text


@pytest.mark.parametrize("bad", ["nul\u0000name", "bidi\u202eeman", "zero\u200bwidth", "line\nbreak", "bell\u0007"])
def test_names_with_control_or_invisible_formatting_characters_are_refused(client: AppClient, bad: str) -> None:
    r = client.post("/communities", json={"name": bad, "horizon": 6, "price_threshold": 20.0})
    problem = assert_problem(r, 422, "validation")
    assert problem["errors"][0]["loc"][-1] == "name" or "name" in str(problem["errors"][0]["loc"])
    assert "control or formatting" in problem["detail"]
    c = paper_community(client, "names")
    r = client.post(f"/communities/{c.id}/agents", json={**paper_agent("b1"), "name": bad}, token=c.enrollment_key)
    assert_problem(r, 422, "validation")
    assert client.get("/communities").json()[-1]["name"] == "names"  # nothing else written


@pytest.mark.parametrize("when", ["9999-12-31T00:00:00Z", "1900-01-01T00:00:00Z"])
def test_times_out_of_range_are_refused_at_the_boundary(client: AppClient, when: str) -> None:
    r = client.post("/communities", json={"name": "far", "horizon": 6, "price_threshold": 20.0, "start": when})
    problem = assert_problem(r, 422, "validation")
    assert "start" in str(problem["errors"][0]["loc"]) and "2200" in problem["detail"]


def test_an_agent_named_like_tex_is_drawn_as_plain_text(client: AppClient) -> None:
    c = paper_community(client, "tex")
    name = "$\\frac{$"
    register(client, c, {**paper_agent("b1"), "name": name}, forecast=paper_supply("b1"))
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded", run
    r = client.get(f"/clearings/{run['id']}/schedule.svg")
    assert r.status_code == 200, r.text
    assert b"$\\frac{$" in r.content  # the label as written (text is kept as text in the SVG)


def test_a_refused_clear_tells_an_agent_about_its_own_agent_only(client: AppClient) -> None:
    c = paper_community(client, "private", forecasts=False)
    b2 = c.agents["b2"]
    r = client.put(
        f"/communities/{c.id}/agents/{b2}/forecast", json={"supply_kwh": paper_supply("b2")}, token=c.tokens["b2"]
    )
    assert r.status_code == 200, r.text
    admin = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "missing-forecast")
    assert {a["name"] for a in admin["agents"]} == {"b1", "b3"}  # the admin sees who
    # b2 has its data: it learns that two others lack theirs, not who they are
    theirs = assert_problem(
        client.post("/clear", json={"community_id": c.id}, token=c.tokens["b2"]), 422, "missing-forecast"
    )
    assert theirs["agents"] == [] and "2 other agents" in theirs["detail"]
    # b1 lacks its own: it sees its own entry and one other, unnamed
    mine = assert_problem(
        client.post("/clear", json={"community_id": c.id}, token=c.tokens["b1"]), 422, "missing-forecast"
    )
    assert [a["id"] for a in mine["agents"]] == [c.agents["b1"]] and "1 other agent of" in mine["detail"]
    for body in (theirs, mine):
        assert "b3" not in str(body) and f"'id': {c.agents['b3']}" not in str(body["agents"])


@pytest.mark.parametrize("method", ["theorem2", "theorem3"])
def test_a_closed_form_bound_that_overflows_is_a_problem_not_a_500(client: AppClient, method: str) -> None:
    import numpy as np

    c = paper_community(client, f"huge-{method}")
    agent = {**paper_agent("b1"), "name": "huge"}
    agent["A"] = (np.asarray(agent["A"]) * 1e150).tolist()
    register(client, c, agent, forecast=paper_supply("b1"))
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": method})
    assert 400 <= r.status_code < 500, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "overflow" in r.text


@pytest.mark.parametrize("method", ["theorem2", "theorem3"])
def test_an_unbounded_closed_form_bound_is_null_and_applies_no_cap(client: AppClient, method: str) -> None:
    """A = 0 for every agent: the theorem's bound is ∞ — stored and read as null with unbounded true, and the
    community's cap is 'not needed' (never an infinite number)."""
    c = create_community(client, f"static-{method}")
    for name in ("b1", "b2", "b3"):
        agent = paper_agent(name)
        agent["A"] = [[0.0 for _ in row] for row in agent["A"]]
        register(client, c, agent, forecast=paper_supply(name))
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": method, "apply": True})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["delta_max"] is None and body["unbounded"] is True and body["needed"] is False
    assert body["result"]["unbounded"] is True and "no finite cap is implied" in body["reason"]
    assert client.get(f"/admin/communities/{c.id}/delta-max").json()["unbounded"] is True
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["delta_max"] is None and cap["needed"] is False
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded" and run["shaping_cap"]["capped_agents"] == []


def test_the_front_page_points_to_the_docs_and_the_dashboards(client: AppClient) -> None:
    r = client.get("/", token=None)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for link in ('href="/docs"', 'href="/redoc"', 'href="/openapi.json"', "/communities/{id}/dashboard"):
        assert link in r.text
    assert client.get("/docs", token=None).status_code == 200


def test_communities_are_listed_a_page_at_a_time(client: AppClient) -> None:
    ids = [
        client.post("/communities", json={"name": f"c{k}", "horizon": 2, "price_threshold": 1.0}).json()["id"]
        for k in range(5)
    ]
    seen, url = [], "/communities?limit=2"
    while url:
        page = client.get(url)
        assert page.status_code == 200 and len(page.json()) <= 2
        seen += [c["id"] for c in page.json()]
        link = page.headers.get("link")
        url = link.split(">", 1)[0].lstrip("<") if link else ""
    assert seen == ids
    assert (
        len(client.get("/communities?limit=5").json()) == 5 and "link" not in client.get("/communities?limit=5").headers
    )
    assert_problem(client.get("/communities?limit=0"), 422, "validation")


def test_the_cli_and_the_api_say_the_installed_version() -> None:
    import subprocess
    import sys
    from importlib.metadata import version

    out = subprocess.run([sys.executable, "-m", "service.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == f"microclear {version('microclear')}"
    from service.app import create_app
    from tests.api.support import settings_for

    assert create_app(settings_for(Path("unused.sqlite3"))).version == version("microclear")


def _write_operations(client: AppClient) -> list[tuple[str, str, list[str]]]:
    """(method, path with ids filled, media types read) of every route of the OpenAPI document with a body."""
    out = []
    for template, operations in client.app.openapi()["paths"].items():
        for method, op in operations.items():
            if method in ("post", "put", "patch") and "requestBody" in op:
                path = re.sub(r"\{[^/]+\}", "1", template)
                out.append((method.upper(), path, sorted(op["requestBody"]["content"])))
    return out


def test_every_write_route_answers_415_for_a_body_of_a_type_it_does_not_read(client: AppClient) -> None:
    operations = _write_operations(client)
    writes = {
        (m.upper(), p) for p, ops in client.app.openapi()["paths"].items() for m in ops if m in ("post", "put", "patch")
    }
    # every POST/PUT/PATCH reads a body except the three that issue a secret, an alert's
    # acknowledgement and a community's archiving (they read none)
    bodiless = {
        (m, p) for m, p in writes if not any(m == o[0] and re.sub(r"\{[^/]+\}", "1", p) == o[1] for o in operations)
    }
    assert {p.rsplit("/", 1)[-1] for _m, p in bodiless} == {
        "token",
        "enrollment-key",
        "ven-client",
        "acknowledge",
        "archive",
    }
    assert len(operations) == len(writes) - 5
    # the middleware reads its table off the routes, not the document: the same operations and media types
    table = body_table(client.app.routes)
    assert len(table) == len(operations)
    for method, path, accepted in operations:
        assert [sorted(a) for m, pattern, a in table if m == method and pattern.match(path)][:1] == [accepted]
    # the one route that reads a form is OAuth 2.0's token endpoint (its JSON body is a 415 in
    # tests/api/test_openadr_oauth.py); every other refuses a form
    forms = [(m, p) for m, p, accepted in operations if "application/x-www-form-urlencoded" in accepted]
    assert forms == [("POST", "/openadr3/3.0.1/auth/token")]
    for method, path, accepted in operations:
        if (method, path) in forms:
            continue
        r = client.request(
            method, path, content=b"name=x", headers={"Content-Type": "application/x-www-form-urlencoded"}
        )
        problem = assert_problem(r, 415, "unsupported-media-type")
        assert problem["accepted"] == accepted and problem["field"] == "Content-Type", (method, path)
        assert (
            "application/x-www-form-urlencoded" in problem["detail"]
            and "Content-Type: application/json" in problem["detail"]
        )
        if method != "PUT":
            assert r.headers[f"accept-{method.lower()}"] == ", ".join(accepted)


def test_a_body_without_a_content_type_is_415_and_a_json_suffix_type_is_read(client: AppClient) -> None:
    body = json.dumps({"name": "untyped", "horizon": 2, "price_threshold": 1.0}).encode()
    problem = assert_problem(client.post("/communities", content=body), 415, "unsupported-media-type")
    assert "no Content-Type" in problem["detail"]
    typed = client.post(
        "/communities", content=body, headers={"Content-Type": "application/merge-patch+json; charset=utf-8"}
    )
    assert typed.status_code == 201, typed.text  # (text/csv series uploads: tests/api/test_operation.py)
    empty = client.post("/admin/communities/1/delta-max")  # an optional body may be left out
    assert empty.status_code != 415


def test_the_admin_rotates_an_agents_token_and_the_old_one_stops_working(client: AppClient) -> None:
    c = paper_community(client, "rotate-token")
    b1, old = c.agents["b1"], c.tokens["b1"]
    url = f"/communities/{c.id}/agents/{b1}/token"
    assert_problem(client.post(url, token=old), 403, "forbidden")  # the agent itself may not
    assert_problem(client.post(url, token=c.enrollment_key), 403, "forbidden")
    r = client.post(url)
    assert r.status_code == 200, r.text
    new = r.json()["token"]
    assert r.json() == {"community_id": c.id, "agent_id": b1, "token": new} and new != old
    assert client.get(f"/communities/{c.id}/agents/{b1}", token=new).status_code == 200
    gone = client.get(f"/communities/{c.id}/agents/{b1}", token=old)
    assert_problem(gone, 401, "unauthorized")
    assert gone.headers["www-authenticate"] == "Bearer"
    assert client.get(f"/communities/{c.id}/agents/{c.agents['b2']}", token=c.tokens["b2"]).status_code == 200
    assert_problem(client.post(f"/communities/{c.id}/agents/999999/token"), 404, "not-found")


def test_the_admin_rotates_the_enrollment_key_and_the_old_one_stops_working(client: AppClient) -> None:
    c = paper_community(client, "rotate-key")
    url = f"/communities/{c.id}/enrollment-key"
    assert_problem(client.post(url, token=c.enrollment_key), 403, "forbidden")
    assert_problem(client.post(url, token=c.tokens["b1"]), 403, "forbidden")
    r = client.post(url)
    assert r.status_code == 200, r.text
    key = r.json()["enrollment_key"]
    assert r.json() == {"community_id": c.id, "enrollment_key": key} and key != c.enrollment_key
    agent = {**paper_agent("b1"), "name": "late"}
    assert_problem(client.post(f"/communities/{c.id}/agents", json=agent, token=c.enrollment_key), 401, "unauthorized")
    assert client.post(f"/communities/{c.id}/agents", json=agent, token=key).status_code == 201
    assert client.get(f"/communities/{c.id}", token=c.tokens["b1"]).status_code == 200  # agents keep their tokens


def test_the_agent_create_example_shows_every_form(client: AppClient) -> None:
    from microclear_client.models import AgentCreate

    doc = client.app.openapi()
    body = doc["paths"]["/communities/{community_id}/agents"]["post"]["requestBody"]["content"]["application/json"]
    named = body["examples"]
    assert set(named) == {"matrices", "building", "battery", "heat_pump", "ev"}
    assert "A" in named["matrices"]["value"] and "building" in named["building"]["value"]
    assert "capacity_kwh" in named["battery"]["value"]["battery"]
    assert "rated_kw" in named["heat_pump"]["value"]["heat_pump"]
    assert "max_charge_kw" in named["ev"]["value"]["ev"]
    for example in named.values():
        AgentCreate.model_validate(example["value"])
    assert len(doc["components"]["schemas"]["AgentCreate"]["examples"]) == 5


def test_a_taken_community_name_is_refused_with_409_naming_the_field(client: AppClient) -> None:
    first = create_community(client, "elm-street")
    again = client.post("/communities", json={"name": "elm-street", "horizon": 2, "price_threshold": 1.0})
    problem = assert_problem(again, 409, "conflict")
    assert problem["field"] == "name" and problem["rule"] == "unique" and "'elm-street'" in problem["detail"]
    other = create_community(client, "oak-street")
    renamed = client.patch(f"/communities/{other.id}", json={"name": "elm-street"})
    assert assert_problem(renamed, 409, "conflict")["field"] == "name"
    assert client.patch(f"/communities/{first.id}", json={"name": "elm-street"}).status_code == 200  # its own name
    assert [c["name"] for c in client.get("/communities").json()] == ["elm-street", "oak-street"]


@pytest.mark.parametrize("name", ["microclear.sqlite3", "microclear.sqlite3-wal", "microclear.sqlite3-shm"])
def test_the_demo_database_and_its_wal_files_are_ignored_by_git(name: str) -> None:
    import shutil
    import subprocess

    root = Path(__file__).resolve().parents[2]
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    assert subprocess.run(["git", "check-ignore", "-q", name], cwd=root, timeout=30).returncode == 0


def test_a_query_parameter_that_takes_one_value_given_twice_is_refused_naming_it(client: AppClient) -> None:
    """FastAPI takes the last of ``?programID=1&programID=2`` silently; the service says which
    parameter was repeated. One that takes a list still takes it repeated."""
    p = assert_problem(client.get("/openadr3/3.0.1/events?programID=1&programID=2"), 422, "validation")
    assert p["field"] == "programID" and "2 times" in p["detail"]
    p = assert_problem(client.get("/communities?limit=1&after=0&limit=2"), 422, "validation")
    assert p["field"] == "limit"
    listed = client.get("/openadr3/3.0.1/subscriptions?objects=EVENT&objects=REPORT")
    assert listed.status_code == 200, listed.text
    assert client.get("/openadr3/3.0.1/events?programID=1&skip=0").status_code == 200  # distinct names
