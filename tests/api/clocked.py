"""A ManualClock two hours before the paper's hourly window T0 and an app on it: import ``now`` and
``client`` into a test module to run its tests at that instant (runs are then firm for the window)."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from service import clock

from .support import AppClient, running_app

#: the first interval of the window the money, grid and cheap-read tests clear (hourly, N = 6)
T0 = datetime(2027, 3, 1, 8, 0, tzinfo=UTC)
H = timedelta(hours=1)


@pytest.fixture
def now() -> Iterator[clock.ManualClock]:
    manual = clock.ManualClock(T0 - 2 * H)  # before the window: a run is firm for all of it
    previous = clock.use(manual)
    yield manual
    clock.use(previous)


@pytest.fixture
def client(db_path: Path, now: clock.ManualClock) -> Iterator[AppClient]:
    with running_app(db_path) as c:
        yield c


def cleared(client: AppClient, cid: int, **body: Any) -> dict[str, Any]:
    """POST /clear of community ``cid`` (and ``body``): the succeeded run."""
    r = client.post("/clear?include=schedules", json={"community_id": cid, **body})
    assert r.status_code == 200, r.text
    run: dict[str, Any] = r.json()
    assert run["status"] == "succeeded"
    return run
