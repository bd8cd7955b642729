"""The integration suite runs on SQLite and on PostgreSQL (a throwaway database per test, on the
session's private server: ``pg_database`` in ``tests/conftest.py``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Path | str]:
    """A SQLite file path, or a PostgreSQL URL: the same test on both."""
    if request.param == "sqlite":
        yield tmp_path / "microclear.sqlite3"
    else:
        yield request.getfixturevalue("pg_database")


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def module_database(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path | str]:
    """A database shared by one module's tests on one pytest-xdist worker: for the black-box files
    whose tests each make communities of their own, so that one real server serves them all."""
    if request.param == "sqlite":
        yield tmp_path_factory.mktemp("module-db") / "microclear.sqlite3"
    else:
        with request.getfixturevalue("postgres_server").database() as url:
            yield url


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test in this directory starts real servers or subprocesses: all are ``slow``, so
    ``make test-fast`` (``-m "not slow"``) runs the in-process tests only."""
    here = Path(__file__).parent
    for item in items:
        if item.path.is_relative_to(here):
            item.add_marker(pytest.mark.slow)
