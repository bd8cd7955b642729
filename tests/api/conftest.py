"""Fixtures: a migrated SQLite template per session, a fresh copy per test."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .support import AppClient, copy_database, migrated_template, running_app


@pytest.fixture(scope="session")
def template_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return migrated_template(tmp_path_factory.mktemp("template"))


@pytest.fixture
def db_path(template_db: Path, tmp_path: Path) -> Path:
    return copy_database(template_db, tmp_path / "microclear.sqlite3")


@pytest.fixture
def client(db_path: Path) -> Iterator[AppClient]:
    with running_app(db_path) as c:
        yield c
