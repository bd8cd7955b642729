"""Shared fixtures: paths to the example scenarios; a private PostgreSQL server for the session."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from service import clock

from . import pg
from .clocks import hour_start_offset

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """One node id per test. pytest 9 builds a test's id from its original name and its parametrize
    ids, and schemathesis's items (``tests/integration/test_fuzz.py``, one per API operation) have
    no parametrize ids: all 51 shared one id, so a failure did not say which operation it was, and
    pytest-xdist, which schedules by id, ran only one of them. Such an item gets its own name as
    its id (``...::test_fuzz_no_5xx_and_responses_match_the_schema[GET /communities]``)."""
    count = Counter(item.nodeid for item in items)
    for item in items:
        if count[item.nodeid] > 1 and item.parent is not None and hasattr(item, "_id"):
            item._id = item.parent.id.child(item.name)
    ids = [item.nodeid for item in items]
    assert len(set(ids)) == len(ids), [i for i, n in Counter(ids).items() if n > 1]


@pytest.fixture(scope="session", autouse=True)
def _clock_at_hour_start() -> Iterator[None]:
    """The session's service clock starts one second into a whole hour (see ``tests/clocks.py``)
    and runs at real speed, so the suite (well under 14 minutes) never meets a quarter-hour
    boundary; a test that needs its own clock installs it with ``service.clock.use`` on top."""
    previous = clock.use(clock.OffsetClock(hour_start_offset()))
    try:
        yield
    finally:
        clock.use(previous)


@pytest.fixture(scope="session")
def paper_finite_path() -> Path:
    return EXAMPLES / "paper_finite.json"


@pytest.fixture(scope="session")
def postgres_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[pg.PostgresServer]:
    """One throwaway PostgreSQL server for the whole session (``tests/pg.py``), started on first use.

    Without PostgreSQL's server binaries the tests that need it are skipped, or fail under CI=true.
    """
    try:
        server = pg.start(log_dir=tmp_path_factory.mktemp("postgres"))
    except pg.PostgresUnavailableError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true and PostgreSQL is needed: {exc}", pytrace=False)
        pytest.skip(f"PostgreSQL unavailable: {exc}")
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture
def pg_database(postgres_server: pg.PostgresServer) -> Iterator[str]:
    """The SQLAlchemy URL of a fresh, empty database on the session's server, dropped afterwards."""
    with postgres_server.database() as url:
        yield url
