"""Fixtures of the service tests: a migrated SQLite file per test, the paper's community, settings."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest
from pydantic import SecretStr

import service.clock as clock
from microclear_client.models import AgentCreate, CommunityCreate, ForecastPut
from service.config import Settings
from service.domain import agents, communities, uploads
from service.domain.auth import Principal
from service.store import db

from ..api.support import PAPER, paper_agent

ADMIN = Principal("admin")


@pytest.fixture
def factory(tmp_path: Path) -> Iterator[db.SessionFactory]:
    """Sessions on a fresh, migrated SQLite file."""
    url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    db.upgrade(url)
    engine = db.make_engine(url)
    yield db.make_session_factory(engine)
    engine.dispose()


def paper_community(factory: db.SessionFactory, *, forecasts: bool = True, name: str | None = None) -> int:
    """The paper's community (b1, b2, b3, N = 6, λ† = 20) with its forecasts; its id.  Named
    ``name``, else ``paper``, ``paper-2``, … (names are unique)."""
    with db.unit_of_work(factory) as s:
        if name is None:
            taken = {c.name for c in communities.list_communities(s, ADMIN, limit=10_000)}
            name = next(n for n in ("paper", *(f"paper-{k}" for k in range(2, 10_000))) if n not in taken)
        c = communities.create_community(
            s, ADMIN, CommunityCreate(name=name, horizon=6, price_threshold=20.0, terminal="stage")
        )
        for a in PAPER["agents"]:
            created = agents.register_agent(s, ADMIN, c.id, AgentCreate(**paper_agent(a["name"])))
            if forecasts:
                uploads.put_forecast(s, ADMIN, c.id, created.id, ForecastPut(supply_kwh=a["supply"]))
        return c.id


def worker_settings(**kw: object) -> Settings:
    """Settings of a one-thread worker on the test's database."""
    return Settings(database_url="sqlite://", admin_token=SecretStr("x"), worker_threads=1, **kw)  # type: ignore[arg-type]


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[db.SessionFactory]:
    """Sessions on a fresh, migrated database: a SQLite file, then the session's throwaway PostgreSQL."""
    url = f"sqlite:///{tmp_path / 's.sqlite3'}" if request.param == "sqlite" else request.getfixturevalue("pg_database")
    db.upgrade(url)
    engine = db.make_engine(url)
    yield db.make_session_factory(engine)
    engine.dispose()


def manual_clock(start: datetime) -> Iterator[clock.ManualClock]:
    """The process clock set to ``start`` for a fixture's test (``yield from`` it), then restored."""
    manual = clock.ManualClock(start)
    previous = clock.use(manual)
    yield manual
    clock.use(previous)
