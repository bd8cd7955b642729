"""The auth matrix: every route × {no token, another community's agent, another agent of the
same community, the right agent, admin} gives the documented status.

The documented rule: no token or an unknown one → 401 (``WWW-Authenticate: Bearer``); a valid
token of the wrong role or community → 403; the
right token → the route's success status.  Enrollment keys may only register agents.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from .support import (
    ADMIN_TOKEN,
    AppClient,
    assert_problem,
    copy_database,
    fill_ids,
    paper_agent,
    paper_community,
    paper_supply,
    register,
    running_app,
)

PRINCIPALS = ("none", "other_community_agent", "other_agent", "right_agent", "admin")


@dataclass(frozen=True)
class World:
    path: Path
    c1: int
    c2: int
    a1: int
    run_id: int
    job_id: int
    tokens: dict[str, str | None]
    enrollment_key: str
    other_enrollment_key: str


@pytest.fixture(scope="module")
def world(template_db: Path, tmp_path_factory: pytest.TempPathFactory) -> World:
    """Community 1 (the paper's b1, b2, b3, a run, a δ_max) and community 2 (agent z1)."""
    d = tmp_path_factory.mktemp("auth")
    path = copy_database(template_db, d / "world.sqlite3")
    with running_app(path) as client:
        c1 = paper_community(client, "one")
        c2 = paper_community(client, "two", forecasts=False)
        register(client, c2, {**paper_agent("b1"), "name": "z1"}, forecast=paper_supply("b1"))
        run = client.post("/clear?include=schedules", json={"community_id": c1.id}).json()
        client.post(f"/admin/communities/{c1.id}/delta-max", json={"method": "theorem3"})
        job = client.post(f"/admin/communities/{c1.id}/delta-max", json={"method": "theorem2", "wait": False})
        assert job.status_code == 202
        job_id = int(job.headers["location"].rsplit("/", 1)[1])
    return World(
        path=path,
        c1=c1.id,
        c2=c2.id,
        a1=c1.agents["b1"],
        run_id=run["id"],
        job_id=job_id,
        tokens={
            "none": None,
            "other_community_agent": c2.tokens["z1"],
            "other_agent": c1.tokens["b2"],
            "right_agent": c1.tokens["b1"],
            "admin": ADMIN_TOKEN,
        },
        enrollment_key=c1.enrollment_key,
        other_enrollment_key=c2.enrollment_key,
    )


@pytest.fixture
def world_client(world: World, tmp_path: Path) -> Iterator[AppClient]:
    path = tmp_path / "world.sqlite3"
    shutil.copyfile(world.path, path)
    with running_app(path) as client:
        yield client


@pytest.fixture(scope="module")
def reading_client(world: World, tmp_path_factory: pytest.TempPathFactory) -> Iterator[AppClient]:
    """One app on a copy of the world for the matrix's cases that change nothing: reads, and
    writes that are refused before they touch anything (a fresh app per case cost 0.5 s, 180 times)."""
    path = tmp_path_factory.mktemp("auth-reads") / "world.sqlite3"
    shutil.copyfile(world.path, path)
    with running_app(path, rate_limit_burst=100_000) as client:  # the cases are not a burst of one caller's
        yield client


NEW_AGENT = {**paper_agent("b3"), "name": "newcomer"}

# (method, path template, json body, expected status per principal in PRINCIPALS order)
ROUTES: list[tuple[str, str, dict[str, Any] | None, tuple[int, int, int, int, int]]] = [
    ("GET", "/healthz", None, (200, 200, 200, 200, 200)),
    ("POST", "/communities", {"name": "x", "horizon": 6, "price_threshold": 20.0}, (401, 403, 403, 403, 201)),
    ("GET", "/communities", None, (401, 403, 403, 403, 200)),
    ("GET", "/communities/{c1}", None, (401, 403, 200, 200, 200)),
    ("POST", "/communities/{c1}/agents", NEW_AGENT, (401, 403, 403, 403, 201)),
    ("GET", "/communities/{c1}/agents", None, (401, 403, 403, 403, 200)),
    ("GET", "/communities/{c1}/agents/{a1}", None, (401, 403, 403, 200, 200)),
    ("PATCH", "/communities/{c1}/agents/{a1}", {"q": 0.02}, (401, 403, 403, 200, 200)),
    ("DELETE", "/communities/{c1}/agents/{a1}", None, (401, 403, 403, 204, 204)),
    ("PUT", "/communities/{c1}/agents/{a1}/forecast", {"supply_kwh": [1.0] * 6}, (401, 403, 403, 200, 200)),
    ("GET", "/communities/{c1}/agents/{a1}/forecast", None, (401, 403, 403, 200, 200)),
    ("GET", "/communities/{c1}/agents/{a1}/forecasts", None, (401, 403, 403, 200, 200)),
    ("GET", "/communities/{c1}/clearings", None, (401, 403, 200, 200, 200)),
    ("PATCH", "/communities/{c1}", {"name": "renamed"}, (401, 403, 403, 403, 200)),
    ("GET", "/communities/{c1}/history", None, (401, 403, 403, 403, 200)),
    (
        "PUT",
        "/communities/{c1}/agents/{a1}/state",
        {"at": "2026-01-01T00:00:00Z", "x": [1.0, 2.0, 3.0]},
        (401, 403, 403, 200, 200),
    ),
    ("GET", "/communities/{c1}/agents/{a1}/state", None, (401, 403, 403, 404, 404)),  # none measured yet
    ("GET", "/communities/{c1}/agents/{a1}/ambient", None, (401, 403, 403, 200, 200)),
    ("POST", "/communities/{c1}/schedules", {"kind": "day_ahead", "gate_closure": "12:00"}, (401, 403, 403, 403, 201)),
    ("GET", "/communities/{c1}/schedules", None, (401, 403, 403, 403, 200)),
    ("POST", "/clear", {"community_id": "{c1}"}, (401, 403, 200, 200, 200)),
    ("GET", "/clearings/{run}", None, (401, 403, 200, 200, 200)),
    ("GET", "/clearings/{run}/snapshot", None, (401, 403, 403, 403, 200)),
    ("GET", "/clearings/{run}/replay", None, (401, 403, 403, 403, 200)),
    ("POST", "/admin/communities/{c1}/delta-max", {"method": "theorem2"}, (401, 403, 403, 403, 200)),
    ("GET", "/admin/communities/{c1}/delta-max", None, (401, 403, 403, 403, 200)),
    ("GET", "/jobs/{job}", None, (401, 403, 403, 403, 200)),
    ("GET", "/jobs/{job}/events", None, (401, 403, 403, 403, 200)),
    ("GET", "/clearings/{run}/prices.svg", None, (401, 403, 200, 200, 200)),
    ("GET", "/clearings/{run}/prices.png", None, (401, 403, 200, 200, 200)),
    ("GET", "/clearings/{run}/schedule.svg", None, (401, 403, 200, 200, 200)),
    ("GET", "/communities/{c1}/dashboard/data", None, (401, 403, 200, 200, 200)),
    ("GET", "/communities/{c1}/dashboard/history", None, (401, 403, 200, 200, 200)),
    # public by design: the page holds no data (it fetches /dashboard/data with the viewer's
    # token); readiness and metrics are for the proxy and the scraper (no ids, no tokens)
    ("GET", "/communities/{c1}/dashboard", None, (200, 200, 200, 200, 200)),
    ("GET", "/readyz", None, (200, 200, 200, 200, 200)),
    ("GET", "/metrics", None, (200, 200, 200, 200, 200)),
]


def _fill(value: Any, w: World) -> Any:
    return fill_ids(value, {"c1": w.c1, "a1": w.a1, "run": w.run_id, "job": w.job_id})


CASES = [
    pytest.param(method, path, body, who, expected[i], id=f"{method} {path} as {who}")
    for method, path, body, expected in ROUTES
    for i, who in enumerate(PRINCIPALS)
]


@pytest.mark.parametrize(("method", "path", "body", "who", "status"), CASES)
def test_auth_matrix_route_status(
    world: World,
    reading_client: AppClient,
    request: pytest.FixtureRequest,
    method: str,
    path: str,
    body: Any,
    who: str,
    status: int,
) -> None:
    kwargs: dict[str, Any] = {} if body is None else {"json": _fill(body, world)}
    # a write that succeeds changes the world: it gets a copy of its own
    changes = method != "GET" and status < 400
    client: AppClient = request.getfixturevalue("world_client") if changes else reading_client
    r = client.request(method, _fill(path, world), token=world.tokens[who], **kwargs)
    if status == 401:
        assert_problem(r, 401, "unauthorized")
        assert r.headers["www-authenticate"] == "Bearer"
    elif status == 403:
        assert_problem(r, 403, "forbidden")
    else:
        assert r.status_code == status, r.text


def test_auth_enrollment_key_only_registers_agents(world: World, world_client: AppClient) -> None:
    key = world.enrollment_key
    r = world_client.post(f"/communities/{world.c1}/agents", json=NEW_AGENT, token=key)
    assert r.status_code == 201
    assert_problem(
        world_client.post(f"/communities/{world.c1}/agents", json=NEW_AGENT, token=world.other_enrollment_key),
        403,
        "forbidden",
    )
    for method, path in (("GET", f"/communities/{world.c1}"), ("GET", f"/clearings/{world.run_id}")):
        assert_problem(world_client.request(method, path, token=key), 403, "forbidden")
    assert_problem(world_client.post("/clear", json={"community_id": world.c1}, token=key), 403, "forbidden")


def test_auth_unknown_token_is_401_with_a_bearer_challenge(world: World, world_client: AppClient) -> None:
    r = world_client.get("/communities", token="not-a-token")
    assert_problem(r, 401, "unauthorized")
    assert r.headers["www-authenticate"] == "Bearer" and "not valid" in r.json()["detail"]
    missing = world_client.get("/communities", token=None)
    assert_problem(missing, 401, "unauthorized")
    assert missing.headers["www-authenticate"] == "Bearer"
    # a valid token without the right is 403 (no challenge: another token would not help this caller)
    valid = world_client.get("/communities", token=world.tokens["right_agent"])
    assert_problem(valid, 403, "forbidden")
    assert "www-authenticate" not in valid.headers and "admin token" in valid.json()["detail"]
    r = world_client.get("/communities", token=None, headers={"Authorization": "Basic dXNlcjpwdw=="})
    assert_problem(r, 401, "unauthorized")


def test_auth_agent_never_sees_another_agents_schedule(world: World, world_client: AppClient) -> None:
    for who, name in (("right_agent", "b1"), ("other_agent", "b2")):
        run = world_client.get(f"/clearings/{world.run_id}?include=schedules", token=world.tokens[who]).json()
        assert [a["name"] for a in run["agents"]] == [name]
        listed = world_client.get(
            f"/communities/{world.c1}/clearings?include=schedules", token=world.tokens[who]
        ).json()
        assert all([a["name"] for a in r["agents"]] == [name] for r in listed)
        cleared = world_client.post(
            "/clear?include=schedules", json={"community_id": world.c1}, token=world.tokens[who]
        ).json()
        assert [a["name"] for a in cleared["agents"]] == [name]
    admin = world_client.get(f"/clearings/{world.run_id}?include=schedules", token=ADMIN_TOKEN).json()
    assert len(admin["agents"]) == 3


def test_auth_admin_gets_404_for_unknown_ids(world_client: AppClient, world: World) -> None:
    for path in ("/communities/999", f"/communities/{world.c1}/agents/999", "/clearings/999", "/jobs/999"):
        assert_problem(world_client.get(path, token=ADMIN_TOKEN), 404, "not-found")
    # an agent of another community is refused before the lookup
    assert_problem(world_client.get("/communities/999", token=world.tokens["right_agent"]), 403, "forbidden")
    # an agent id of another community, under the right community id, is unknown there
    other = world.tokens["other_community_agent"]
    assert other is not None
    assert_problem(world_client.get(f"/communities/{world.c2}/agents/{world.a1}", token=ADMIN_TOKEN), 404, "not-found")


def test_auth_deleted_agents_id_is_never_reused_nor_its_schedules_seen(client: AppClient, db_path: Path) -> None:
    """Issue 14, finding 11: delete the newest agent, register another: it gets a new id (SQLite
    AUTOINCREMENT, migration 0009) and sees no schedule of the old run, nor the old run's
    statement rows; the admin still sees all three."""
    c = paper_community(client)
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded", run
    old = c.agents["b3"]
    assert old == max(c.agents.values())
    assert client.delete(f"/communities/{c.id}/agents/{old}", token=c.tokens["b3"]).status_code == 204
    new = register(client, c, {**paper_agent("b3"), "name": "newcomer"}, forecast=paper_supply("b3"))
    assert new > old
    token = c.tokens["newcomer"]
    got = client.get(f"/clearings/{run['id']}?include=schedules", token=token)
    assert got.status_code == 200 and got.json()["agents"] == [] and got.json()["prices"] == run["prices"]
    listed = client.get(f"/communities/{c.id}/clearings?include=schedules", token=token).json()
    assert all(r["agents"] == [] for r in listed if r["id"] == run["id"])
    assert len(client.get(f"/clearings/{run['id']}?include=schedules").json()["agents"]) == 3


def test_auth_visibility_of_a_run_follows_the_agent_solved_not_its_number() -> None:
    """Even with a reused number, an agent registered after a run was made is not the agent it solved."""
    from datetime import UTC, datetime, timedelta

    from service.domain.auth import Principal, can_see_solved

    made = datetime(2027, 1, 1, tzinfo=UTC)
    before, after = made - timedelta(seconds=1), made + timedelta(seconds=1)
    assert can_see_solved(Principal("agent", community_id=1, agent_id=7, agent_created_at=before), 7, made)
    assert can_see_solved(Principal("agent", community_id=1, agent_id=7, agent_created_at=made), 7, made)
    assert not can_see_solved(Principal("agent", community_id=1, agent_id=7, agent_created_at=after), 7, made)
    assert not can_see_solved(Principal("agent", community_id=1, agent_id=8, agent_created_at=before), 7, made)
    assert can_see_solved(Principal("admin"), 7, made)
