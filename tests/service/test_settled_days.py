"""Final days on both databases (issue 30): the worker's tick stores each local day once its meter
window closed — a DST day with its 100 quarter-hours — once, whatever the number of workers."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from sqlalchemy import func, select

import service.clock as clock
from microclear_client.models import AgentCreate, CommunityCreate, ForecastPut, MeteredPut
from service.domain import agents, communities, runs, settlement, uploads
from service.store import db
from service.store.models import Alert, SettledDay
from service.worker import Worker

from ..api.support import PAPER, paper_agent
from .conftest import ADMIN, manual_clock, worker_settings

DAY = datetime(2026, 10, 24, 22, 0, tzinfo=UTC)  # local midnight of Sunday 25 October, Berlin: 100 quarter-hours
NEXT = datetime(2026, 10, 25, 23, 0, tzinfo=UTC)
Q = timedelta(minutes=15)


@pytest.fixture
def fake_now() -> Iterator[clock.ManualClock]:
    yield from manual_clock(DAY - timedelta(hours=12))


def test_a_dst_day_is_stored_once_when_its_meter_window_closes(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    with db.unit_of_work(store) as s:
        body = CommunityCreate(
            name="berlin",
            horizon=100,
            price_threshold=20.0,
            resolution="PT15M",
            start=DAY,
            timezone="Europe/Berlin",
            settle_after="PT6H",
        )
        cid = communities.create_community(s, ADMIN, body).id
        ids = []
        for a in PAPER["agents"]:
            agent = agents.register_agent(s, ADMIN, cid, AgentCreate(**paper_agent(a["name"])))
            supply = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), 100)]
            uploads.put_forecast(s, ADMIN, cid, agent.id, ForecastPut(start=DAY, values=supply))
            ids.append(agent.id)
        runs.submit_clear(s, ADMIN, cid, window=None)
    worker = Worker(store, worker_settings())
    while worker.run_once():
        pass
    fake_now.current = NEXT + timedelta(hours=1)
    with db.unit_of_work(store) as s:  # the first building meters all but the last hour
        uploads.put_metered(s, ADMIN, cid, ids[0], MeteredPut(start=DAY, values=[0.1] * 96))
    assert settlement.settle_all(store) == 0  # the meter window is open until 05:00 UTC
    fake_now.current = NEXT + timedelta(hours=6)
    done: list[int] = []
    threads = [threading.Thread(target=lambda: done.append(settlement.settle_all(store))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(done) == [0, 1]  # two workers, one day stored
    assert settlement.settle_all(store) == 0
    with db.unit_of_work(store) as s:
        (day,) = s.scalars(select(SettledDay)).all()
        assert (day.day, day.start_at, day.end_at) == ("2026-10-25", DAY, NEXT)
        assert len(day.lines["intervals"]) == 100
        assert s.scalar(select(func.count()).select_from(Alert).where(Alert.kind == "meters_missing")) == 1
        (alert,) = s.scalars(select(Alert).where(Alert.kind == "meters_missing")).all()
        assert alert.data["agents"] == [{"agent_id": ids[0], "name": "b1", "intervals": 4}]
        read = settlement.statement(s, ADMIN, cid, start=DAY, end=NEXT, max_intervals=200)
    assert (read.final_intervals, read.final_until, read.unsettled_intervals) == (100, NEXT, 0)
    assert len(read.rows) == 300 and len(read.imbalance) == 96
