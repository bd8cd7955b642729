"""Schedules fired by the worker on an injected clock: day-ahead across DST changes, rolling with
measurements, downtime, two workers (real solver; SQLite and a throwaway PostgreSQL)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

import service.clock as clock
import service.store.repository as repo
from microclear_client.models import AgentCreate, CommunityCreate, ForecastPut, ScheduleCreate, ScheduleUpdate, StatePut
from service.domain import agents, alerts, communities, runs, schedules, uploads
from service.problems import ProblemError
from service.store import db
from service.store.models import Schedule
from service.worker import Worker

from ..api.support import PAPER, paper_agent
from .conftest import ADMIN, manual_clock, worker_settings

Q = timedelta(minutes=15)


@pytest.fixture
def fake_now() -> Iterator[clock.ManualClock]:
    yield from manual_clock(datetime(2026, 10, 23, 7, 0, tzinfo=UTC))


def _berlin(factory: db.SessionFactory, start: datetime, n: int) -> int:
    """Berlin, PT15M, the paper's three buildings with n quarter-hours of PV from ``start``."""
    with db.unit_of_work(factory) as s:
        c = communities.create_community(
            s,
            ADMIN,
            CommunityCreate(
                name="berlin",
                horizon=8,
                price_threshold=20.0,
                resolution="PT15M",
                start=start,
                timezone="Europe/Berlin",
                terminal="stage",  # the paper's agents, the paper's finite horizon
            ),
        )
        for a in PAPER["agents"]:
            agent = agents.register_agent(s, ADMIN, c.id, AgentCreate(**paper_agent(a["name"])))
            supply = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), n)]
            uploads.put_forecast(s, ADMIN, c.id, agent.id, ForecastPut(start=start, values=supply))
        return c.id


def _drain(factory: db.SessionFactory) -> None:
    worker = Worker(factory, worker_settings())
    while worker.run_once():
        pass


@pytest.mark.slow  # three days of quarter-hours, on both databases
def test_schedules_day_ahead_in_berlin_clears_96_100_96_quarter_hours_across_the_october_change(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    start = datetime(2026, 10, 23, 22, 0, tzinfo=UTC)  # local midnight of Saturday 24 October
    cid = _berlin(store, start, 96 + 100 + 96)
    with db.unit_of_work(store) as s:
        sid = schedules.create_schedule(
            s, ADMIN, cid, ScheduleCreate(kind="day_ahead", gate_closure="12:00", delivery="next_day")
        ).id
    settings = worker_settings()
    gates = [
        datetime(2026, 10, 23, 10, 0, tzinfo=UTC),
        datetime(2026, 10, 24, 10, 0, tzinfo=UTC),
        datetime(2026, 10, 25, 11, 0, tzinfo=UTC),
    ]  # 12:00 in Berlin: +02:00, +02:00, +01:00
    for gate in gates:
        fake_now.current = gate
        fired: list[int] = []

        def worker_tick(out: list[int] = fired) -> None:
            out.append(schedules.tick(store, settings))

        threads = [threading.Thread(target=worker_tick) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(fired) == [0, 1]  # two workers, one clearing
        assert schedules.tick(store, settings) == 0
        _drain(store)
    with db.unit_of_work(store) as s:
        slots = schedules.list_slots(s, ADMIN, cid, sid)
        done = runs.list_runs(s, ADMIN, cid)
    assert [x.action for x in slots] == ["fire", "fire", "fire"]
    by_start = {r.window.start: r for r in done if r.window is not None}
    expected = [
        (datetime(2026, 10, 23, 22, 0, tzinfo=UTC), 96),
        (datetime(2026, 10, 24, 22, 0, tzinfo=UTC), 100),
        (datetime(2026, 10, 25, 23, 0, tzinfo=UTC), 96),
    ]
    for first, n in expected:
        run = by_start[first]
        assert run.status == "succeeded" and run.window is not None and run.window.interval_count == n
        assert run.intervals is not None
        assert [i.start for i in run.intervals] == [first + k * Q for k in range(n)]


def test_schedules_day_ahead_in_march_clears_92_quarter_hours(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    start = datetime(2027, 3, 27, 23, 0, tzinfo=UTC)  # local midnight of Sunday 28 March 2027
    cid = _berlin(store, start, 92)
    fake_now.current = datetime(2027, 3, 27, 8, 0, tzinfo=UTC)
    with db.unit_of_work(store) as s:
        schedules.create_schedule(s, ADMIN, cid, ScheduleCreate(kind="day_ahead", gate_closure="12:00"))
    fake_now.current = datetime(2027, 3, 27, 11, 0, tzinfo=UTC)
    assert schedules.tick(store, worker_settings()) == 1
    _drain(store)
    with db.unit_of_work(store) as s:
        (run,) = runs.list_runs(s, ADMIN, cid)
    assert run.status == "succeeded" and run.window is not None and run.window.interval_count == 92
    assert run.window.start == start and run.window.end == datetime(2027, 3, 28, 22, 0, tzinfo=UTC)


def test_schedules_rolling_carries_the_state_and_commits_each_interval_once(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    cid = _berlin(store, origin, 40)
    fake_now.current = origin - timedelta(hours=1)
    with db.unit_of_work(store) as s:
        sid = schedules.create_schedule(
            s, ADMIN, cid, ScheduleCreate(kind="rolling", every="PT15M", lead="PT5M", window="PT2H")
        ).id
        agent_ids = [a.id for a in agents.list_agents(s, ADMIN, cid)]
    settings = worker_settings()
    measured = {3: [20.0, 30.0, 60.0], 7: [22.0, 31.0, 65.0]}  # b1 reports its state at slots 3 and 7
    for k in range(12):
        slot = origin + k * Q
        if k in measured:
            with db.unit_of_work(store) as s:
                uploads.put_state(s, ADMIN, cid, agent_ids[0], StatePut(at=slot, x=measured[k]))
        fake_now.current = slot - timedelta(minutes=5)
        assert schedules.tick(store, settings) == 1
        _drain(store)
    with db.unit_of_work(store) as s:
        done = sorted(runs.list_runs(s, ADMIN, cid, schedules=True), key=lambda r: r.id)
        curve = runs.price_curve(s, ADMIN, cid, start=origin, end=origin + 12 * Q, max_intervals=100)
    assert len(done) == 12 and all(r.status == "succeeded" for r in done)
    for k, run in enumerate(done):
        assert run.agents is not None
        b1 = run.agents[0]
        want = "registration" if k == 0 else ("measurement" if k in measured else "previous_run")
        assert b1.x0_source == want, (k, b1.x0_source)
        if want == "measurement":
            assert b1.states[0] == measured[k]
        elif want == "previous_run":
            previous = done[k - 1].agents
            assert previous is not None and b1.states[0] == previous[0].states[1]  # receding horizon
            assert b1.x0_from == str(done[k - 1].id)
        assert all(a.x0_source in ("registration", "previous_run") for a in run.agents[1:])
    # each interval's price is the one of the run that cleared it last before it began: run k
    assert [(p.price, p.run_id) for p in curve.intervals] == [(r.prices[0], r.id) for r in done if r.prices]
    # a downtime of 3 hours: the missed slots are skipped, at most the newest fires late
    fake_now.current = origin + 12 * Q - timedelta(minutes=5) + timedelta(hours=3, minutes=3)
    assert schedules.tick(store, settings) <= 1
    with db.unit_of_work(store) as s:
        slots = schedules.list_slots(s, ADMIN, cid, sid)
    assert [x.action for x in slots if origin <= x.window_start < origin + 12 * Q] == ["fire"] * 12
    after = [x.action for x in slots if x.window_start >= origin + 12 * Q]
    assert after.count("late") <= 1 and set(after) <= {"skip", "late", "failed"} and "skip" in after
    # each slot not fired on time is said (issue 30): one alert for the downtime's skipped slots,
    # at the first one's window and with their count (issue 31, finding 4), one for the late one
    with db.unit_of_work(store) as s:
        said = alerts.list_alerts(s, ADMIN, cid, repo.AlertQuery(kinds=("slot_late", "slot_skipped", "slot_failed")))
    skipped = [x for x in slots if x.action == "skip"]
    late = [x for x in slots if x.action in ("late", "failed")]
    kinds = {"late": "slot_late", "failed": "slot_failed"}
    assert sorted((a.at, a.kind) for a in said if a.kind != "slot_skipped") == sorted(
        (x.window_start, kinds[x.action]) for x in late
    )
    summaries = [a for a in said if a.kind == "slot_skipped"]  # one per tick that skipped
    assert sum(a.data.get("count", 1) for a in summaries) == len(skipped)
    downtime = [x for x in skipped if x.window_start >= origin + 12 * Q]
    assert len(downtime) > 1 and any(a.data.get("count") == len(downtime) for a in summaries)
    assert all(a.data["schedule_id"] == sid and a.acknowledged_at is None for a in said)
    # paused: nothing fires; resumed: what was missed is not fired late
    with db.unit_of_work(store) as s:
        schedules.update_schedule(s, ADMIN, cid, sid, ScheduleUpdate(paused=True))
    fake_now.advance(timedelta(hours=1))
    assert schedules.tick(store, settings) == 0
    with db.unit_of_work(store) as s:
        schedules.update_schedule(s, ADMIN, cid, sid, ScheduleUpdate(paused=False))
        before = len(schedules.list_slots(s, ADMIN, cid, sid))
    assert schedules.tick(store, settings) == 0
    with db.unit_of_work(store) as s:
        assert len(schedules.list_slots(s, ADMIN, cid, sid)) == before


def test_schedules_bad_specs_are_refused_naming_the_field(store: db.SessionFactory) -> None:
    from service.problems import ProblemError

    cid = _berlin(store, datetime(2026, 11, 2, tzinfo=UTC), 8)
    for spec, field in (
        ({"kind": "rolling", "every": "PT10M", "lead": "PT5M", "window": "PT1H"}, "every"),
        ({"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT50M"}, "window"),
        ({"kind": "day_ahead", "gate_closure": "25:00"}, "gate_closure"),
    ):
        with pytest.raises(ProblemError) as err, db.unit_of_work(store) as s:
            schedules.create_schedule(s, ADMIN, cid, ScheduleCreate.model_validate(spec))
        assert err.value.status == 422 and err.value.extra.get("field") == field, (spec, err.value)
    for bad in ({"kind": "day_ahead"}, {"kind": "day_ahead", "gate_closure": "12:00", "every": "PT15M"}):
        with pytest.raises(ValueError):
            ScheduleCreate.model_validate(bad)


def test_schedules_day_ahead_with_a_lookahead_solves_past_the_day_and_delivers_only_the_day(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    """Issue 30: a day-ahead schedule with ``lookahead: PT6H`` clears the 92 quarter-hours of the
    March change plus 24 more; only the day is firm (the price curve stops at its end)."""
    start = datetime(2027, 3, 27, 23, 0, tzinfo=UTC)  # local midnight of Sunday 28 March 2027
    cid = _berlin(store, start, 92 + 24)
    fake_now.current = datetime(2027, 3, 27, 8, 0, tzinfo=UTC)
    with db.unit_of_work(store) as s:
        made = schedules.create_schedule(
            s, ADMIN, cid, ScheduleCreate(kind="day_ahead", gate_closure="12:00", lookahead="PT6H")
        )
    assert made.spec["lookahead"] == "PT6H"
    fake_now.current = datetime(2027, 3, 27, 11, 0, tzinfo=UTC)
    assert schedules.tick(store, worker_settings()) == 1
    _drain(store)
    end = datetime(2027, 3, 28, 22, 0, tzinfo=UTC)
    with db.unit_of_work(store) as s:
        (run,) = runs.list_runs(s, ADMIN, cid)
        curve = runs.price_curve(s, ADMIN, cid, start=start, end=end + 24 * Q, max_intervals=200)
    assert run.status == "succeeded" and run.window is not None and run.prices is not None
    assert (run.window.interval_count, run.window.delivery_intervals) == (116, 92)
    assert (run.window.delivery_end, run.window.end, run.window.lookahead) == (end, end + 24 * Q, "PT6H")
    assert [p.run_id for p in curve.intervals] == [run.id] * 92 + [None] * 24
    assert [p.price for p in curve.intervals[:92]] == run.prices[:92]


def test_schedules_a_schedule_that_cannot_be_decided_is_paused_and_never_stops_another(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    """Issue 31, finding 3: one schedule whose slots cannot be decided (here a stored spec whose
    window no clearing accepts, as the API let through before it checked) made every tick raise,
    and the schedules after it never fired.  It is now paused with a ``schedule_failed`` alert for
    its own community, and the other community's schedule fires on time."""
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    first, second = _berlin(store, origin, 40), None
    with db.unit_of_work(store) as s:
        c = communities.create_community(
            s, ADMIN, CommunityCreate(name="other", horizon=8, price_threshold=20.0, resolution="PT15M", start=origin)
        )
        second = c.id
        for a in PAPER["agents"]:
            agent = agents.register_agent(s, ADMIN, second, AgentCreate(**paper_agent(a["name"])))
            supply = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), 40)]
            uploads.put_forecast(s, ADMIN, second, agent.id, ForecastPut(start=origin, values=supply))
    fake_now.current = origin - timedelta(hours=1)
    rolling = ScheduleCreate(kind="rolling", every="PT15M", lead="PT5M", window="PT2H")
    with db.unit_of_work(store) as s:
        bad = schedules.create_schedule(s, ADMIN, first, rolling).id
        good = schedules.create_schedule(s, ADMIN, second, rolling).id
        row = s.get(Schedule, bad)
        assert row is not None and good > bad
        row.spec = {**row.spec, "window": "PT1999999H"}  # ends after 2200: what the API let through
    fake_now.current = origin - timedelta(minutes=5)
    assert schedules.tick(store, worker_settings()) == 1  # the good one fired
    assert schedules.tick(store, worker_settings()) == 0
    with db.unit_of_work(store) as s:
        fired = [x for x in schedules.list_slots(s, ADMIN, second, good) if x.action == "fire"]
        assert [x.window_start for x in fired] == [origin]  # on time (the earlier slots had begun)
        paused = {x.id: x.paused for x in schedules.list_schedules(s, ADMIN, first)}
        said = alerts.list_alerts(s, ADMIN, first, repo.AlertQuery(kinds=("schedule_failed",)))
        other = alerts.list_alerts(s, ADMIN, second, repo.AlertQuery(kinds=("schedule_failed",)))
    assert paused == {bad: True} and other == []
    (alert,) = said
    assert alert.data["schedule_id"] == bad and "paused" in alert.detail


def test_schedules_windows_are_checked_against_a_clearings_bounds_at_creation(store: db.SessionFactory) -> None:
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    cid = _berlin(store, origin, 8)
    cases = [
        (ScheduleCreate(kind="rolling", every="PT15M", lead="PT999999H999999M", window="PT1H"), "validation", "lead"),
        (ScheduleCreate(kind="rolling", every="PT15M", lead="PT5M", window="PT999999H"), "limit-exceeded", "window"),
        (
            ScheduleCreate(kind="rolling", every="PT15M", lead="PT5M", window="PT24H", lookahead="PT168H"),
            "limit-exceeded",
            "window",
        ),
    ]
    for spec, slug, field in cases:
        with db.unit_of_work(store) as s, pytest.raises(ProblemError) as info:
            schedules.create_schedule(s, ADMIN, cid, spec, max_intervals=500)
        assert (info.value.slug, info.value.extra.get("field")) == (slug, field), info.value
    with db.unit_of_work(store) as s:
        assert schedules.list_schedules(s, ADMIN, cid) == []


def test_schedules_a_long_downtime_is_recorded_at_once_and_what_is_due_still_fires(
    store: db.SessionFactory, fake_now: clock.ManualClock
) -> None:
    """Issue 31, finding 4: after seven months away an hourly rolling schedule has ~5000 slots to
    skip. They are written in one transaction with one alert; the slot that is due fires in the
    same tick, and so does another community's day-ahead schedule."""
    origin = datetime(2026, 11, 2, 0, 0, tzinfo=UTC)
    cid = _berlin(store, origin, 8)
    fake_now.current = origin - timedelta(hours=1)
    with db.unit_of_work(store) as s:
        hourly = schedules.create_schedule(
            s, ADMIN, cid, ScheduleCreate(kind="rolling", every="PT1H", lead="PT5M", window="PT2H")
        ).id
    back = datetime(2027, 6, 2, 23, 55, tzinfo=UTC)  # seven months later, 5 minutes before a slot
    fake_now.current = back
    assert schedules.tick(store, worker_settings()) == 0  # its window lacks data: recorded failed
    with db.unit_of_work(store) as s:
        slots = schedules.list_slots(s, ADMIN, cid, hourly)
        said = alerts.list_alerts(s, ADMIN, cid, repo.AlertQuery(kinds=("slot_skipped",), limit=100))
    actions = [x.action for x in slots]
    assert actions[-1] == "failed" and slots[-1].window_start == back + timedelta(minutes=5)
    assert set(actions[:-1]) == {"skip"} and len(actions) > 5000
    (summary,) = said
    assert summary.data["count"] == len(actions) - 1 and summary.at == slots[0].window_start
