"""The bad-input table: each rule, one request; the status, the problem ``type``, and no row written."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import solver
from service.bridge import problem_from_solver_error

from .support import (
    AppClient,
    assert_problem,
    copy_database,
    create_community,
    fill_ids,
    paper_agent,
    paper_community,
    register,
    row_counts,
    running_app,
)


@dataclass(frozen=True)
class World:
    path: Path
    ids: dict[str, int]


@pytest.fixture(scope="module")
def world(template_db: Path, tmp_path_factory: pytest.TempPathFactory) -> World:
    """``c``: the paper's community with a cap (Theorem 2, applied); ``nofc``: agents without
    forecasts; ``empty``: no agents; ``zero``: C(2) = 0."""
    path = copy_database(template_db, tmp_path_factory.mktemp("validation") / "world.sqlite3")
    with running_app(path) as client:
        c = paper_community(client, "capped")
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem2", "apply": True})
        assert r.status_code == 200 and r.json()["applied"] is True
        nofc = paper_community(client, "no-forecasts", forecasts=False)
        empty = create_community(client, "empty")
        zero = create_community(client, "zero")
        register(client, zero, paper_agent("b1"), forecast=[1.0, 1.0, 0.0, 1.0, 1.0, 1.0])
        run = client.post("/clear", json={"community_id": c.id}).json()
    return World(
        path=path,
        ids={
            "c": c.id,
            "a": c.agents["b1"],
            "nofc": nofc.id,
            "empty": empty.id,
            "zero": zero.id,
            "run": run["id"],
        },
    )


@pytest.fixture
def fresh(world: World, tmp_path: Path) -> Iterator[tuple[AppClient, Path]]:
    path = tmp_path / "world.sqlite3"
    shutil.copyfile(world.path, path)
    with running_app(path) as client:
        yield client, path


@pytest.fixture(scope="module")
def refusing(world: World, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[AppClient, Path]]:
    """One app on a copy of the world for the cases that must write nothing: each compares the
    rows before and after its own request (a fresh app per case cost 0.5 s, 66 times)."""
    path = tmp_path_factory.mktemp("validation-refusals") / "world.sqlite3"
    shutil.copyfile(world.path, path)
    with running_app(path, rate_limit_burst=100_000) as client:  # the cases are not a burst of one caller's
        yield client, path


def agent(**changes: Any) -> dict[str, Any]:
    body = {**paper_agent("b2"), "name": "new", **changes}
    return {k: v for k, v in body.items() if v is not None}


NAN = float("nan")
SPD = [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]]

# (id, method, path, json body or raw bytes, status, problem slug, expected extension members)
CASES: list[tuple[str, str, str, Any, int, str, dict[str, Any]]] = [
    # communities
    (
        "community horizon 0",
        "POST",
        "/communities",
        {"name": "x", "horizon": 0, "price_threshold": 20.0},
        422,
        "validation",
        {},
    ),
    (
        "community horizon float",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6.0, "price_threshold": 20.0},
        422,
        "validation",
        {},
    ),
    (
        "community price_threshold NaN",
        "POST",
        "/communities",
        b'{"name": "x", "horizon": 6, "price_threshold": NaN}',
        422,
        "validation",
        {},
    ),
    (
        "community price_threshold Infinity",
        "POST",
        "/communities",
        b'{"name": "x", "horizon": 6, "price_threshold": Infinity}',
        422,
        "validation",
        {},
    ),
    (
        "community price_threshold boolean",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": True},
        422,
        "validation",
        {},
    ),
    (
        "community price_threshold string",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": "20"},
        422,
        "validation",
        {},
    ),
    (
        "community price_threshold negative",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": -1.0},
        422,
        "validation",
        {},
    ),
    (
        "community unknown field",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": 20.0, "colour": "red"},
        422,
        "validation",
        {},
    ),
    ("community missing name", "POST", "/communities", {"horizon": 6, "price_threshold": 20.0}, 422, "validation", {}),
    (
        "community naive start",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": 20.0, "start": "2025-01-01T00:00:00"},
        422,
        "validation",
        {},
    ),
    ("malformed JSON", "POST", "/communities", b'{"name": "x", "horizon": 6,', 400, "malformed-json", {}),
    (
        "community price_threshold 1e400",
        "POST",
        "/communities",
        b'{"name": "x", "horizon": 6, "price_threshold": 1e400}',
        422,
        "validation",
        {},
    ),
    (
        "community start as a number",
        "POST",
        "/communities",
        {"name": "x", "horizon": 6, "price_threshold": 20.0, "start": 0},
        422,
        "validation",
        {},
    ),
    (
        "invalid UTF-8",
        "POST",
        "/communities",
        b'{"name": "\xff\xfe", "horizon": 6, "price_threshold": 20}',
        400,
        "malformed-json",
        {},
    ),
    ("body not an object", "POST", "/communities", [1, 2], 422, "validation", {}),
    # agents: types
    ("agent NaN in A", "POST", "/communities/{c}/agents", b"NAN_A", 422, "validation", {}),
    ("agent Infinity in x0", "POST", "/communities/{c}/agents", b"INF_X0", 422, "validation", {}),
    ("agent boolean in H", "POST", "/communities/{c}/agents", agent(H=[[True, 0], [0, 1]]), 422, "validation", {}),
    ("agent unknown field", "POST", "/communities/{c}/agents", agent(colour="red"), 422, "validation", {}),
    ("agent both q and Q", "POST", "/communities/{c}/agents", agent(q=0.0001, Q=SPD), 422, "validation", {}),
    (
        "agent neither q nor Q",
        "POST",
        "/communities/{c}/agents",
        {k: v for k, v in agent().items() if k != "q"},
        422,
        "validation",
        {},
    ),
    ("agent q zero", "POST", "/communities/{c}/agents", agent(q=0.0), 422, "validation", {}),
    ("agent empty name", "POST", "/communities/{c}/agents", agent(name=" "), 422, "validation", {}),
    # agents: the solver's rules
    (
        "agent ragged A",
        "POST",
        "/communities/{c}/agents",
        agent(A=[[0.1, 0.2, 0.3], [0.1, 0.2], [0.1, 0.2, 0.3]]),
        422,
        "invalid-market",
        {"rule": "shape", "field": "A"},
    ),
    (
        "agent A not square",
        "POST",
        "/communities/{c}/agents",
        agent(A=[[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]]),
        422,
        "invalid-market",
        {"rule": "shape", "field": "A"},
    ),
    (
        "agent B wrong rows",
        "POST",
        "/communities/{c}/agents",
        agent(B=[[1.0, 2.0], [3.0, 4.0]]),
        422,
        "invalid-market",
        {"rule": "shape", "field": "B"},
    ),
    (
        "agent H wrong size",
        "POST",
        "/communities/{c}/agents",
        agent(H=[[1.0]]),
        422,
        "invalid-market",
        {"rule": "shape", "field": "H"},
    ),
    (
        "agent H not symmetric",
        "POST",
        "/communities/{c}/agents",
        agent(H=[[2.0, 1.0], [0.0, 2.0]]),
        422,
        "invalid-market",
        {"rule": "symmetric", "field": "H"},
    ),
    (
        "agent H not positive definite",
        "POST",
        "/communities/{c}/agents",
        agent(H=[[1.0, 2.0], [2.0, 1.0]]),
        422,
        "invalid-market",
        {"rule": "positive_definite", "field": "H"},
    ),
    (
        "agent R not positive definite",
        "POST",
        "/communities/{c}/agents",
        agent(R=[[-0.3, 0.0], [0.0, 0.3]]),
        422,
        "invalid-market",
        {"rule": "positive_definite", "field": "R"},
    ),
    (
        "agent Q not positive definite",
        "POST",
        "/communities/{c}/agents",
        agent(q=None, Q=[[0.0001, 0, 0], [0, -0.0001, 0], [0, 0, 0.0001]]),
        422,
        "invalid-market",
        {"rule": "positive_definite", "field": "Q"},
    ),
    (
        "agent x0 wrong length",
        "POST",
        "/communities/{c}/agents",
        agent(x0=[1.0, 2.0]),
        422,
        "invalid-market",
        {"rule": "shape", "field": "x0"},
    ),
    (
        "agent duplicate name",
        "POST",
        "/communities/{c}/agents",
        agent(name="b1", q=0.0001),
        409,
        "conflict",
        {"field": "name"},
    ),
    (
        "agent q above the cap",
        "POST",
        "/communities/{c}/agents",
        agent(q=0.01),
        422,
        "shaping-cap-exceeded",
        {"value": 0.01},
    ),
    ("agent unknown community", "POST", "/communities/999/agents", agent(), 404, "not-found", {}),
    # patch
    (
        "patch q above the cap",
        "PATCH",
        "/communities/{c}/agents/{a}",
        {"q": 0.03},
        422,
        "shaping-cap-exceeded",
        {"value": 0.03, "field": "q"},
    ),
    (
        "patch ‖Q‖₂ above the cap",
        "PATCH",
        "/communities/{c}/agents/{a}",
        {"Q": SPD},
        422,
        "shaping-cap-exceeded",
        {"field": "Q"},
    ),
    ("patch q null", "PATCH", "/communities/{c}/agents/{a}", {"q": None}, 422, "validation", {}),
    ("patch nothing", "PATCH", "/communities/{c}/agents/{a}", {}, 422, "validation", {}),
    ("patch unknown field", "PATCH", "/communities/{c}/agents/{a}", {"supply": [1.0]}, 422, "validation", {}),
    (
        "patch H not positive definite",
        "PATCH",
        "/communities/{c}/agents/{a}",
        {"H": [[1.0, 2.0], [2.0, 1.0]]},
        422,
        "invalid-market",
        {"rule": "positive_definite"},
    ),
    ("patch duplicate name", "PATCH", "/communities/{c}/agents/{a}", {"name": "b2"}, 409, "conflict", {}),
    ("patch unknown agent", "PATCH", "/communities/{c}/agents/999", {"q": 0.0001}, 404, "not-found", {}),
    # forecasts
    (
        "forecast wrong length",
        "PUT",
        "/communities/{c}/agents/{a}/forecast",
        {"supply_kwh": [1.0] * 5},
        422,
        "invalid-market",
        {"rule": "length", "field": "supply_kwh"},
    ),
    ("forecast empty", "PUT", "/communities/{c}/agents/{a}/forecast", {"supply_kwh": []}, 422, "validation", {}),
    (
        "forecast NaN",
        "PUT",
        "/communities/{c}/agents/{a}/forecast",
        b'{"supply_kwh": [1, 1, NaN, 1, 1, 1]}',
        422,
        "validation",
        {},
    ),
    (
        "forecast strings",
        "PUT",
        "/communities/{c}/agents/{a}/forecast",
        {"supply_kwh": ["1"] * 6},
        422,
        "validation",
        {},
    ),
    (
        "forecast unknown field",
        "PUT",
        "/communities/{c}/agents/{a}/forecast",
        {"supply_kwh": [1.0] * 6, "units": "kWh"},
        422,
        "validation",
        {},
    ),
    # clearing
    ("clear missing forecast", "POST", "/clear", {"community_id": "{nofc}"}, 422, "missing-forecast", {}),
    ("clear no agents", "POST", "/clear", {"community_id": "{empty}"}, 409, "no-agents", {}),
    ("clear C(t) ≤ 0", "POST", "/clear", {"community_id": "{zero}"}, 422, "invalid-market", {"rule": "assumption_1"}),
    ("clear unknown community", "POST", "/clear", {"community_id": 999}, 404, "not-found", {}),
    ("clear id as string", "POST", "/clear", {"community_id": "1"}, 422, "validation", {}),
    ("clear wait not boolean", "POST", "/clear", {"community_id": "{c}", "wait": "no"}, 422, "validation", {}),
    ("clear unknown field", "POST", "/clear", {"community_id": "{c}", "engine": "x"}, 422, "validation", {}),
    (
        "delta-max unknown method",
        "POST",
        "/admin/communities/{c}/delta-max",
        {"method": "guess"},
        422,
        "validation",
        {},
    ),
    (
        "delta-max missing forecast",
        "POST",
        "/admin/communities/{nofc}/delta-max",
        {"method": "bisection"},
        422,
        "missing-forecast",
        {},
    ),
    (
        "delta-max unknown community",
        "POST",
        "/admin/communities/999/delta-max",
        {"method": "theorem2"},
        404,
        "not-found",
        {},
    ),
    # routing
    ("unknown route", "GET", "/nowhere", None, 404, "not-found", {}),
    ("unknown run", "GET", "/clearings/999", None, 404, "not-found", {}),
    ("id beyond 64 bits", "GET", "/communities/99999999999999999999999", None, 404, "not-found", {}),
    ("path id not an integer", "GET", "/communities/abc", None, 422, "validation", {}),
    ("method not allowed", "DELETE", "/clear", None, 405, "method-not-allowed", {}),
    ("replay needs a succeeded run", "GET", "/clearings/999/replay", None, 404, "not-found", {}),
]

RAW = {
    b"NAN_A": lambda: _raw_agent('"A": [[NaN, 0, 0], [0, 1, 0], [0, 0, 1]]'),
    b"INF_X0": lambda: _raw_agent('"x0": [1, Infinity, 2]'),
}


def _raw_agent(override: str) -> bytes:
    import json

    body = agent(q=0.0001)
    key = override.split(":", 1)[0].strip().strip('"')
    body.pop(key)
    text = json.dumps(body)
    return (text[:-1] + ", " + override + "}").encode()


@pytest.mark.parametrize(
    ("method", "path", "body", "status", "slug", "extra"), [pytest.param(*c[1:], id=c[0]) for c in CASES]
)
def test_bad_input_is_a_problem_and_writes_nothing(
    world: World,
    refusing: tuple[AppClient, Path],
    method: str,
    path: str,
    body: Any,
    status: int,
    slug: str,
    extra: dict[str, Any],
) -> None:
    client, db_path = refusing
    kwargs: dict[str, Any] = {}
    if isinstance(body, bytes):
        raw = RAW[body]() if body in RAW else body
        kwargs = {"content": raw, "headers": {"Content-Type": "application/json"}}
    elif body is not None:
        kwargs = {"json": fill_ids(body, world.ids)}
    before = row_counts(db_path)
    r = client.request(method, fill_ids(path, world.ids), **kwargs)
    problem = assert_problem(r, status, slug)
    for k, v in extra.items():
        assert problem[k] == v, problem
    if slug == "validation":
        assert problem["errors"] and all({"loc", "msg", "type"} <= set(e) for e in problem["errors"])
    assert row_counts(db_path) == before


def test_bad_input_cap_exceeded_states_value_and_cap(world: World, fresh: tuple[AppClient, Path]) -> None:
    client, _ = fresh
    cap = client.get(f"/communities/{world.ids['c']}").json()["shaping_cap"]["delta_max"]
    r = client.patch(f"/communities/{world.ids['c']}/agents/{world.ids['a']}", json={"q": 0.03})
    problem = assert_problem(r, 422, "shaping-cap-exceeded")
    assert problem["value"] == 0.03 and problem["delta_max"] == cap
    assert "0.03" in problem["detail"] and f"{cap:.6g}" in problem["detail"]


def test_bad_input_assumption_1_names_the_interval(world: World, fresh: tuple[AppClient, Path]) -> None:
    client, _ = fresh
    problem = assert_problem(client.post("/clear", json={"community_id": world.ids["zero"]}), 422, "invalid-market")
    assert "C(2)" in problem["detail"]


def test_bad_input_missing_forecast_names_the_agents(world: World, fresh: tuple[AppClient, Path]) -> None:
    client, _ = fresh
    problem = assert_problem(client.post("/clear", json={"community_id": world.ids["nofc"]}), 422, "missing-forecast")
    assert [a["name"] for a in problem["agents"]] == ["b1", "b2", "b3"]
    assert all(a["first_missing"] == problem["agents"][0]["first_missing"] for a in problem["agents"])


@pytest.mark.parametrize(
    ("error", "status", "slug"),
    [
        (solver.InvalidMarketError("bad", agent="b1", field="H", rule="symmetric"), 422, "invalid-market"),
        (solver.InfeasibleError("no x(0) feasible"), 409, "infeasible"),
        (solver.NumericalError("inaccurate", status="optimal_inaccurate"), 503, "solver-failure"),
    ],
)
def test_solver_errors_map_to_problems(error: solver.SolverError, status: int, slug: str) -> None:
    p = problem_from_solver_error(error)
    assert (p.status, p.slug) == (status, slug)
    body = p.to_dict()
    assert body["type"].endswith("/" + slug)
    if isinstance(error, solver.NumericalError):
        assert body["solver_status"] == "optimal_inaccurate"
