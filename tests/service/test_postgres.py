"""The same schema and service on PostgreSQL, in a throwaway database on the session's private
server (``pg_database`` in ``tests/conftest.py``; skipped without PostgreSQL's binaries, failed
under CI=true).
"""

from __future__ import annotations

import pytest
from alembic import command
from pydantic import SecretStr

from service.app import create_app
from service.config import Settings
from service.store import db

from ..api.support import ADMIN_TOKEN, AppClient, paper_agent, paper_community


def test_postgres_migrations_upgrade_check_downgrade(pg_database: str) -> None:
    db.upgrade(pg_database)
    command.check(db.alembic_config(pg_database))
    db.downgrade(pg_database, "base")
    engine = db.make_engine(pg_database)
    try:
        assert db.current_revision(engine) is None
    finally:
        engine.dispose()


def test_postgres_clear_paper_community(pg_database: str) -> None:
    db.upgrade(pg_database)
    # the test ticks the worker's periodic tasks itself (below), the worker does not
    settings = Settings(database_url=pg_database, admin_token=SecretStr(ADMIN_TOKEN), schedule_tick_seconds=3600)
    app = create_app(settings)
    with AppClient(app, token=ADMIN_TOKEN) as client:
        c = paper_community(client)
        r = client.post("/clear?include=schedules", json={"community_id": c.id})
        assert r.status_code == 200, r.text
        assert r.json()["argmax_t"] == 3 and r.json()["max_price"] == pytest.approx(20.0, abs=0.05)
        assert [
            a["name"]
            for a in client.get(f"/clearings/{r.json()['id']}?include=schedules", token=c.tokens["b1"]).json()["agents"]
        ] == ["b1"]
        # a run from before migration 0022 (no summary) gets it from the worker's tick, on PostgreSQL too
        from sqlalchemy import null, update

        import service.domain.runs as runs
        from service.store.models import ClearingRun

        summary = client.get(f"/clearings/{r.json()['id']}").json()
        factory = app.state.runtime.factory
        with db.unit_of_work(factory) as s:
            s.execute(update(ClearingRun).values(summary=null()))
        assert runs.backfill_summaries(factory) == 1 and runs.backfill_summaries(factory) == 0
        assert client.get(f"/clearings/{r.json()['id']}").json() == summary


def test_postgres_concurrent_forecast_uploads_of_one_agent_get_consecutive_versions(pg_database: str) -> None:
    """On PostgreSQL writers run concurrently: version numbers are allocated under a row lock
    on the agent, so no upload meets a unique-constraint conflict."""
    from concurrent.futures import ThreadPoolExecutor

    db.upgrade(pg_database)
    app = create_app(Settings(database_url=pg_database, admin_token=SecretStr(ADMIN_TOKEN)))
    with AppClient(app, token=ADMIN_TOKEN) as client:
        c = paper_community(client)
        path = f"/communities/{c.id}/agents/{c.agents['b1']}/forecast"

        def put(i: int) -> int:
            r = client.put(path, json={"supply_kwh": [1.0 + i / 100] * 6}, token=c.tokens["b1"])
            assert r.status_code == 200, r.text
            return int(r.json()["version"])

        with ThreadPoolExecutor(max_workers=12) as pool:
            versions = sorted(pool.map(put, range(24)))
        assert versions == list(range(2, 26))  # version 1 came with the community


def test_postgres_deleted_agents_id_is_not_reused(pg_database: str) -> None:
    """Issue 14, finding 11 on PostgreSQL: a sequence never hands out a deleted agent's id (0009 is a no-op here)."""
    db.upgrade(pg_database)
    app = create_app(Settings(database_url=pg_database, admin_token=SecretStr(ADMIN_TOKEN)))
    with AppClient(app, token=ADMIN_TOKEN) as client:
        c = paper_community(client)
        run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
        old = c.agents["b3"]
        assert client.delete(f"/communities/{c.id}/agents/{old}", token=c.tokens["b3"]).status_code == 204
        r = client.post(f"/communities/{c.id}/agents", json={**paper_agent("b3"), "name": "n"}, token=c.enrollment_key)
        assert r.status_code == 201 and r.json()["id"] > old
        got = client.get(f"/clearings/{run['id']}?include=schedules", token=r.json()["token"]).json()
        assert got["agents"] == []
