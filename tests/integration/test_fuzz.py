"""Property-based fuzzing of the whole API with schemathesis, from the app's own OpenAPI document.

A real ``microclear serve`` (SQLite, embedded worker, the paper's community as id 1) is
fuzzed with the admin token: for every operation, generated requests (valid by the schema
and invalid ones) must never answer 5xx, and every response must match the document
(status code documented, content type documented, body valid against its schema, required
headers present).  Bounded: a few examples per operation.

Checks turned off, and why:

* ``positive_data_acceptance`` — a body valid by the JSON schema is often still refused on
  purpose: matrices that are not symmetric / positive definite or of the wrong shape
  (422 ``invalid-market``), unknown ids (404), states the data cannot reach (409).
  Those rules are the solver's, not expressible in JSON Schema.
* ``use_after_free`` and ``ensure_resource_availability`` — stateful checks that assume
  a created resource is readable by the same caller and a deleted one is gone for good;
  agent tokens are shown once and agents are deleted by fuzzed DELETEs, so they report
  expected 403/404 answers.
* ``max_response_time`` — a δ_max bisection may take longer than its default budget; the
  load script measures latency instead.
* ``/jobs/{job_id}/events`` (server-sent events) is excluded: a stream never ends by itself.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import TYPE_CHECKING

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import checks

from .server import ROOT, THREAD_SOLVES, Server, microclear, service_env

if TYPE_CHECKING:  # schemathesis names the Case of an OpenAPI operation for type checkers only
    from schemathesis.specs.openapi.schemas import OpenApiCase


ADMIN = "fuzz-admin-token-0123456789abcdef"
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))


# session, not module: under pytest-xdist's worksteal a worker that runs other modules between
# its fuzz cases set a module fixture up again for each return (5 setups of ~10 s of CPU in a
# run of 4 workers); a session fixture is set up once per worker that fuzzes
@pytest.fixture(scope="session")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    workdir = tmp_path_factory.mktemp("fuzz")
    db = workdir / "fuzz.sqlite3"
    assert microclear("db", "upgrade", env=service_env(db, None), cwd=workdir).returncode == 0
    env = {"MICROCLEAR_RATE_LIMIT_BURST": "100000", "MICROCLEAR_SOLVER_ENGINE": "newton", **THREAD_SOLVES}
    server = Server(db, admin_token=ADMIN, cwd=workdir, extra_args=(), **env)
    try:
        server.wait_ready()
        with server.client(ADMIN) as c:
            r = c.post("/communities", json={"name": "paper", "horizon": 6, "price_threshold": 20.0})
            cid = r.json()["id"]
            for a in PAPER["agents"]:
                body = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
                aid = c.post(f"/communities/{cid}/agents", json=body).json()["id"]
                c.put(f"/communities/{cid}/agents/{aid}/forecast", json={"supply_kwh": a["supply"]})
            assert c.post("/clear", json={"community_id": cid}).status_code == 200
        yield server
    finally:
        server.stop()


def _spec() -> dict[str, object]:
    """The app's own OpenAPI document (building the app touches no database)."""
    from pydantic import SecretStr

    from service.app import create_app
    from service.config import Settings

    return create_app(Settings(admin_token=SecretStr(ADMIN))).openapi()


schema = schemathesis.openapi.from_dict(_spec()).exclude(path_regex=r"/events$")

EXCLUDED = [
    checks.positive_data_acceptance,
    checks.use_after_free,
    checks.ensure_resource_availability,
    checks.max_response_time,
]


@schema.parametrize()
@settings(
    max_examples=6,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
    derandomize=True,
)
def test_fuzz_no_5xx_and_responses_match_the_schema(case: OpenApiCase, fuzz_server: Server) -> None:
    case.call_and_validate(
        base_url=fuzz_server.base_url,
        headers={"Authorization": f"Bearer {ADMIN}"},
        excluded_checks=EXCLUDED,
        timeout=60,
    )


def test_fuzz_problem_schema_is_documented(fuzz_server: Server) -> None:
    spec = httpx.get(fuzz_server.base_url + "/openapi.json", timeout=30).json()
    assert "Problem" in spec["components"]["schemas"]
    for item in spec["paths"].values():
        for op in item.values():
            assert "application/problem+json" in op["responses"]["404"]["content"]
