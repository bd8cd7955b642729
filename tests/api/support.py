"""Helpers for the in-process API tests: a migrated SQLite template, an app client, the paper's agents."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from anyio.from_thread import BlockingPortal, start_blocking_portal
from fastapi import FastAPI
from pydantic import SecretStr

import solver
from service.app import create_app
from service.bridge import Snapshot
from service.config import Settings
from service.store import db
from service.store import repository as repo

ROOT = Path(__file__).resolve().parents[2]
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))
ADMIN_TOKEN = "test-admin-token-0123456789"
AGENT_KEYS = ("name", "A", "B", "H", "R", "x0", "q")


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


def copy_database(src: Path, dst: Path) -> Path:
    for suffix in ("", "-wal", "-shm"):
        s = Path(str(src) + suffix)
        if s.exists():
            shutil.copyfile(s, Path(str(dst) + suffix))
    return dst


def migrated_template(directory: Path) -> Path:
    path = directory / "template.sqlite3"
    db.upgrade(sqlite_url(path))
    return path


def settings_for(path: Path, **overrides: Any) -> Settings:
    """The in-process app's settings.  Solves run on the worker's thread, not in the solve pool's
    child processes (``isolate_solves``): these tests are about the API, and a pool per app made
    them 2.4× slower; the pool itself is tested in tests/service/test_sandbox.py and, behind real
    servers (where it is on, the default), in tests/integration (test_isolation.py among them)."""
    overrides.setdefault("isolate_solves", False)
    # writers wait for SQLite's write lock as long as a loaded machine makes them (the default 5 s gave
    # load-dependent 503s); the 503 after the busy timeout is checked with a short one in test_guard.py
    overrides.setdefault("sqlite_busy_timeout_ms", 120_000)
    overrides.setdefault("webhook_hosts", "127.0.0.1,localhost,::1")  # webhooks to this machine only
    return Settings(database_url=sqlite_url(path), admin_token=SecretStr(ADMIN_TOKEN), **overrides)


class AppClient:
    """A synchronous client for an in-process app, with its lifespan (engine, worker) running."""

    def __init__(self, app: FastAPI, token: str | None = None) -> None:
        self.app = app
        self.token = token
        self._portal_cm: AbstractContextManager[BlockingPortal] | None = None

    def __enter__(self) -> AppClient:
        self._portal_cm = start_blocking_portal()
        self.portal = self._portal_cm.__enter__()
        self._lifespan = self.app.router.lifespan_context(self.app)
        self.portal.call(self._lifespan.__aenter__)
        self._client = httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app), base_url="http://testserver")
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._portal_cm is not None
        self.portal.call(self._client.aclose)
        self.portal.call(self._lifespan.__aexit__, None, None, None)
        self._portal_cm.__exit__(None, None, None)

    def request(self, method: str, url: str, *, token: str | None = "default", **kwargs: Any) -> httpx.Response:
        headers = dict(kwargs.pop("headers", {}))
        tok = self.token if token == "default" else token
        if tok is not None:
            headers["Authorization"] = f"Bearer {tok}"
        return self.portal.call(partial(self._client.request, method, url, headers=headers, **kwargs))

    def get(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("GET", url, **kw)

    def post(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("POST", url, **kw)

    def put(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("PUT", url, **kw)

    def patch(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("PATCH", url, **kw)

    def delete(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("DELETE", url, **kw)


@contextmanager
def running_app(path: Path, **overrides: Any) -> Iterator[AppClient]:
    with AppClient(create_app(settings_for(path, **overrides)), token=ADMIN_TOKEN) as client:
        yield client


@dataclass
class Community:
    id: int
    enrollment_key: str
    agents: dict[str, int] = field(default_factory=dict)
    tokens: dict[str, str] = field(default_factory=dict)


def paper_agent(name: str) -> dict[str, Any]:
    a = next(a for a in PAPER["agents"] if a["name"] == name)
    return {k: a[k] for k in AGENT_KEYS}


def paper_supply(name: str) -> list[float]:
    return list(next(a for a in PAPER["agents"] if a["name"] == name)["supply"])


def create_community(client: AppClient, name: str = "paper", **extra: Any) -> Community:
    # the paper's finite horizon (Assumption 2: φ_i = Q_i), whose prices the tests compare with
    # solver.clear's; a new community's own default is the cost-to-go (tests say so where they mean it)
    body = {
        "name": name,
        "horizon": PAPER["horizon"],
        "price_threshold": PAPER["price_threshold"],
        "terminal": "stage",
        **extra,
    }
    r = client.post("/communities", json=body)
    assert r.status_code == 201, r.text
    return Community(id=r.json()["id"], enrollment_key=r.json()["enrollment_key"])


def register(client: AppClient, c: Community, body: dict[str, Any], *, forecast: list[float] | None = None) -> int:
    r = client.post(f"/communities/{c.id}/agents", json=body, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    aid, token = r.json()["id"], r.json()["token"]
    c.agents[body["name"]], c.tokens[body["name"]] = aid, token
    if forecast is not None:
        r = client.put(f"/communities/{c.id}/agents/{aid}/forecast", json={"supply_kwh": forecast}, token=token)
        assert r.status_code == 200, r.text
    return int(aid)


def paper_community(client: AppClient, name: str = "paper", *, forecasts: bool = True, **extra: Any) -> Community:
    c = create_community(client, name, **extra)
    for a in PAPER["agents"]:
        register(client, c, paper_agent(a["name"]), forecast=a["supply"] if forecasts else None)
    return c


def row_counts(path: Path) -> dict[str, int]:
    engine = db.make_engine(sqlite_url(path))
    try:
        with db.make_session_factory(engine)() as session:
            return repo.row_counts(session)
    finally:
        engine.dispose()


def fill_ids(value: Any, ids: dict[str, int]) -> Any:
    """``value`` with ``{name}`` placeholders replaced by ``ids[name]`` (a lone placeholder by the int)."""
    if isinstance(value, str):
        for k, v in ids.items():
            if value == "{" + k + "}":
                return v
            value = value.replace("{" + k + "}", str(v))
        return value
    if isinstance(value, dict):
        return {k: fill_ids(v, ids) for k, v in value.items()}
    return value


def assert_problem(r: httpx.Response, status: int, slug: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers["content-type"]
    body: dict[str, Any] = r.json()
    assert body["type"] == f"https://microclear.dev/problems/{slug}", body
    assert body["status"] == status
    assert body["title"] and body["detail"]
    return body


def assert_run_certifies(client: AppClient, run: dict[str, Any]) -> Snapshot:
    """The run's own snapshot, solved by nobody but checked by ``solver.certify`` with the run's
    prices, schedules and bound multipliers (the service solved what it says it solved), and its
    replay the same; the snapshot."""
    r = client.get(f"/clearings/{run['id']}/snapshot")
    assert r.status_code == 200, r.text
    snapshot = Snapshot.model_validate(r.json())
    multipliers = [
        None if a.get("bound_multipliers") is None else {k: np.array(v) for k, v in a["bound_multipliers"].items()}
        for a in run["agents"]
    ]
    replay = solver.certify(
        snapshot.to_market(),
        np.array(run["prices"]),
        schedules=[np.array(a["inputs"]) for a in run["agents"]],
        multipliers=multipliers,
    )
    assert replay.certified, replay.summary()
    again = client.get(f"/clearings/{run['id']}/replay")
    assert again.status_code == 200 and again.json()["same"] is True, again.text
    return snapshot


def rendered_figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every matplotlib figure the service renders from now on (``charts.render`` still renders it),
    so that a test reads the data behind a plot's bytes."""
    import service.domain.charts as charts

    seen: list[Any] = []
    real = charts.render

    def spy(fig: Any, fmt: str) -> bytes:
        seen.append(fig)
        return real(fig, fmt)

    monkeypatch.setattr(charts, "render", spy)
    return seen


def ven_token(client: AppClient, c: Community, agent: str, scope: str | None = None) -> str:
    """An OpenADR 3 access token of ``agent``'s new VEN client (its scopes, or ``scope``), fetched
    from the token endpoint with the client's id and secret in the form body."""
    cred = client.post(f"/communities/{c.id}/agents/{c.agents[agent]}/ven-client", token=c.tokens[agent]).json()
    form = {"grant_type": "client_credentials", "client_id": cred["client_id"], "client_secret": cred["client_secret"]}
    r = client.post("/openadr3/3.0.1/auth/token", token=None, data=form | ({} if scope is None else {"scope": scope}))
    assert r.status_code == 200, r.text
    token: str = r.json()["access_token"]
    return token
