"""service.timegrid against independent libraries: isodate, pycountry, dateutil, and brute force."""

from __future__ import annotations

import itertools
import subprocess
import sys
from collections.abc import Callable
from datetime import UTC, date, datetime, time, timedelta, timezone
from functools import partial
from types import ModuleType
from typing import Any
from zoneinfo import ZoneInfo

import isodate
import pycountry
import pytest
from dateutil import tz as dtz
from hypothesis import given, settings
from hypothesis import strategies as st

import microclear_client.units as units
from service import timegrid
from service.timegrid import (
    Action,
    DayAhead,
    GridError,
    Rolling,
    Slot,
    check_currency,
    check_timezone,
    due,
    first_off_grid,
    floor_to_grid,
    format_resolution,
    interval_starts,
    local_day,
    local_day_intervals,
    minor_unit,
    next_boundary,
    on_grid,
    parse_resolution,
    parse_schedule,
    require_on_grid,
    resolve_local,
)

BERLIN = ZoneInfo("Europe/Berlin")
SYDNEY = ZoneInfo("Australia/Sydney")
ORIGIN = datetime(2026, 1, 1, tzinfo=UTC)
Q = timedelta(minutes=15)
H = timedelta(hours=1)
DIVISORS = [m for m in range(1, 1441) if 1440 % m == 0]


def utc(text: str) -> datetime:
    return datetime.fromisoformat(text).astimezone(UTC)


def refused(call: Callable[[], object], rule: str, field: str) -> GridError:
    with pytest.raises(GridError) as info:
        call()
    assert isinstance(info.value, ValueError)
    assert (info.value.rule, info.value.field) == (rule, field), str(info.value)
    return info.value


def _defined_here(module: ModuleType) -> set[str]:
    return {
        n for n, v in vars(module).items() if not n.startswith("_") and getattr(v, "__module__", "") == module.__name__
    }


def test_timegrid_all_matches_public_names() -> None:
    """timegrid's names are its own and the client's units it builds on (re-exported, the same objects)."""
    own = _defined_here(timegrid)
    assert own <= set(timegrid.__all__)
    reexported = set(timegrid.__all__) - own
    assert reexported <= set(units.__all__)
    assert all(getattr(timegrid, n) is getattr(units, n) for n in reexported)
    assert _defined_here(units) <= set(units.__all__)


# --- durations ---------------------------------------------------------------------------------


@pytest.mark.parametrize("minutes", DIVISORS)
def test_resolution_every_divisor_of_a_day_round_trips_with_isodate(minutes: int) -> None:
    td = timedelta(minutes=minutes)
    text = format_resolution(td)
    assert isodate.parse_duration(text) == td == parse_resolution(text)
    assert isodate.parse_duration(f"PT{minutes}M") == parse_resolution(f"PT{minutes}M")
    assert "H0M" not in text and not text.endswith("0H")  # canonical: no zero parts


@given(hours=st.integers(0, 30), minutes=st.integers(0, 200), form=st.sampled_from(["{h}H{m}M", "{h}H", "{m}M"]))
def test_parse_resolution_accepts_exactly_positive_divisors_of_a_day(hours: int, minutes: int, form: str) -> None:
    text = "PT" + form.format(h=hours, m=minutes)
    length = isodate.parse_duration(text)
    if length > timedelta(0) and timedelta(days=1) % length == timedelta(0):
        assert parse_resolution(text) == length
        assert isodate.parse_duration(format_resolution(length)) == length
    else:
        error = refused(lambda: parse_resolution(text), "resolution", "resolution")
        assert text in str(error)


REFUSED_TEXTS = ["P1D", "P0DT15M", "PT7M", "PT0M", "PT0H", "-PT15M", "PT30S", "PT15M30S", "PT0.5H", "pt15m"]
REFUSED_TEXTS += ["", "PT", "15", "PT25H", "PT15M ", "P1W", "PT1H-30M", "PT١٥M"]


@pytest.mark.parametrize("text", REFUSED_TEXTS)
def test_parse_resolution_refuses(text: str) -> None:
    error = refused(lambda: parse_resolution(text), "resolution", "resolution")
    assert repr(text) in str(error) or text in str(error)


@pytest.mark.parametrize("td", [timedelta(0), -Q, timedelta(seconds=90), timedelta(minutes=7), timedelta(days=2)])
def test_format_resolution_refuses_what_parse_would(td: timedelta) -> None:
    refused(lambda: format_resolution(td), "resolution", "resolution")


def test_format_resolution_is_canonical() -> None:
    assert [format_resolution(timedelta(minutes=m)) for m in (15, 60, 90, 1440)] == [
        "PT15M",
        "PT1H",
        "PT1H30M",
        "PT24H",
    ]
    assert parse_resolution("PT90M") == parse_resolution("PT1H30M") == timedelta(minutes=90)


# --- currencies and zones ----------------------------------------------------------------------

# pycountry has no minor units: these are ISO 4217's own (list one, 2026).
MINOR_UNITS = {"EUR": 2, "USD": 2, "AUD": 2, "JPY": 0, "KWD": 3, "CHF": 2, "GBP": 2, "BHD": 3, "ISK": 0, "CLF": 4}
NO_MINOR_UNIT = {"XAG", "XAU", "XBA", "XBB", "XBC", "XBD", "XDR", "XPD", "XPT", "XSU", "XTS", "XUA", "XXX"}


@pytest.mark.parametrize("code", sorted(MINOR_UNITS))
def test_check_currency_sample_agrees_with_pycountry(code: str) -> None:
    assert pycountry.currencies.get(alpha_3=code) is not None
    assert check_currency(code) == code
    assert minor_unit(code) == MINOR_UNITS[code]


def test_check_currency_accepts_every_pycountry_currency_with_a_minor_unit() -> None:
    for currency in pycountry.currencies:
        code = currency.alpha_3
        if code in NO_MINOR_UNIT:
            refused(partial(check_currency, code), "currency", "currency")
        else:
            assert check_currency(code) == code


@pytest.mark.parametrize(
    ("code", "hint"),
    [("XYZ", "EUR"), ("eur", "'EUR'"), ("Eur", "'EUR'"), ("EURO", "EUR"), ("", "EUR"), ("XAU", "minor")],
)
def test_check_currency_refuses(code: str, hint: str) -> None:
    error = refused(lambda: check_currency(code), "currency", "currency")
    assert repr(code) in str(error) and hint in str(error)
    refused(lambda: minor_unit(code), "currency", "currency")


def test_check_timezone() -> None:
    assert check_timezone("Europe/Berlin") is BERLIN
    assert "'Europe/Berlin'" in str(refused(lambda: check_timezone("europe/berlin"), "timezone", "timezone"))
    for name in ("Mars/Olympus_Mons", "", "../../etc/passwd", "localtime", "Europe"):
        assert repr(name) in str(refused(partial(check_timezone, name), "timezone", "timezone"))


# --- naive datetimes ---------------------------------------------------------------------------

NAIVE = datetime(2026, 10, 25, 0, 7)
ROLLING = Rolling(every=Q, lead=timedelta(minutes=5), window=Q, origin=ORIGIN)


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: on_grid(NAIVE, ORIGIN, Q), "ts"),
        (lambda: on_grid(ORIGIN, NAIVE, Q), "origin"),
        (lambda: floor_to_grid(NAIVE, ORIGIN, Q), "ts"),
        (lambda: require_on_grid(NAIVE, ORIGIN, Q, field="start"), "start"),
        (lambda: first_off_grid([ORIGIN, NAIVE], ORIGIN, Q), "timestamps[1]"),
        (lambda: interval_starts(NAIVE, 3, Q), "start"),
        (lambda: next_boundary(NAIVE, ORIGIN, Q), "now"),
        (lambda: Rolling(Q, Q, Q, NAIVE), "origin"),
        (lambda: ROLLING.slots(NAIVE, ORIGIN), "after"),
        (lambda: DayAhead(time(12), BERLIN).slots(ORIGIN, NAIVE), "until"),
        (lambda: due(ROLLING, NAIVE, ORIGIN, ORIGIN), "last_fired_window_start"),
        (lambda: due(ROLLING, None, NAIVE, ORIGIN), "now"),
        (lambda: due(ROLLING, None, ORIGIN, NAIVE), "created_at"),
    ],
)
def test_naive_datetimes_are_refused_by_name(call: Callable[[], object], field: str) -> None:
    assert field in str(refused(call, "naive", field))


# --- grids -------------------------------------------------------------------------------------


def test_require_on_grid_names_value_grid_and_neighbours() -> None:
    ts = datetime(2026, 10, 25, 0, 7, tzinfo=timezone(timedelta(hours=2)))
    message = str(refused(lambda: require_on_grid(ts, ORIGIN, Q, field="start"), "off_grid", "start"))
    assert message.startswith(
        "start = 2026-10-25T00:07:00+02:00 is not on the grid of PT15M intervals from 2026-01-01T00:00:00Z"
    )
    assert "2026-10-25T00:00:00+02:00 and 2026-10-25T00:15:00+02:00" in message
    assert require_on_grid(ts.replace(minute=15), ORIGIN, Q, field="start") == utc("2026-10-24T22:15:00Z")


def test_on_grid_counts_in_utc_not_on_the_wall_clock() -> None:
    # Same tzinfo on both sides: Python would subtract wall clocks (3 h); the real distance is 2 h.
    origin, ts = datetime(2026, 3, 29, 0, tzinfo=BERLIN), datetime(2026, 3, 29, 3, tzinfo=BERLIN)
    assert on_grid(ts, origin, timedelta(hours=2))
    assert not on_grid(ts, origin, timedelta(hours=3))


zones = st.sampled_from([UTC, BERLIN, SYDNEY, ZoneInfo("Asia/Kolkata"), ZoneInfo("America/St_Johns")])
instants = st.datetimes(datetime(2000, 1, 1), datetime(2040, 1, 1), timezones=zones, allow_imaginary=False)


@given(ts=instants, origin=instants, minutes=st.sampled_from(DIVISORS), zone=zones)
def test_grid_invariants(ts: datetime, origin: datetime, minutes: int, zone: Any) -> None:
    step, instant = timedelta(minutes=minutes), ts.astimezone(UTC)  # compared in UTC: ts may sit in a DST fold
    floor, after = floor_to_grid(ts, origin, step), next_boundary(ts, origin, step)
    assert floor <= instant < floor + step and after == floor + step and instant < after <= instant + step
    assert on_grid(floor, origin, step) and on_grid(after, origin, step)
    assert ((after - origin.astimezone(UTC)) / step).is_integer()
    assert (
        on_grid(ts, origin, step) == (floor == instant) == on_grid(ts.astimezone(zone), origin.astimezone(zone), step)
    )
    if floor == instant:
        checked = require_on_grid(ts, origin, step, field="ts")
        assert checked == instant and checked.tzinfo is UTC
    else:
        refused(lambda: require_on_grid(ts, origin, step, field="ts"), "off_grid", "ts")


def test_next_boundary_is_strictly_after() -> None:
    on = datetime(2026, 3, 29, 3, tzinfo=BERLIN)  # 01:00Z, just after the spring jump
    assert next_boundary(on, ORIGIN, Q) == utc("2026-03-29T01:15Z")
    assert next_boundary(utc("2026-03-29T01:00:00.000001Z"), ORIGIN, Q) == utc("2026-03-29T01:15Z")
    assert next_boundary(utc("2026-03-29T00:59:59.999999Z"), ORIGIN, Q) == utc("2026-03-29T01:00Z")


def test_timegrid_imports_no_database_web_or_numerics() -> None:
    heavy = ["fastapi", "numpy", "sqlalchemy", "starlette", "solver"]
    code = f"import sys, service.timegrid; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_first_off_grid() -> None:
    on = interval_starts(ORIGIN, 4, Q)
    assert first_off_grid(on, ORIGIN, Q) is None and first_off_grid([], ORIGIN, Q) is None
    assert first_off_grid([on[0], on[1], on[2] + timedelta(seconds=1), on[3] + H / 7], ORIGIN, Q) == 2


def test_interval_starts() -> None:
    start = datetime(2026, 3, 29, 1, tzinfo=BERLIN)
    starts = interval_starts(start, 8, Q)
    assert len(starts) == 8 and starts[0] == start and all(s.tzinfo is UTC for s in starts)
    assert all(b - a == Q for a, b in itertools.pairwise(starts))
    assert interval_starts(start, 0, Q) == []
    refused(lambda: interval_starts(start, -1, Q), "count", "count")
    refused(lambda: interval_starts(start, 1, timedelta(0)), "resolution", "resolution")


# --- local days --------------------------------------------------------------------------------


def dateutil_day(day: date, name: str) -> timedelta:
    """The length of a local day, computed by dateutil's own tz database reader."""
    zone = dtz.gettz(name)
    start = datetime(day.year, day.month, day.day, tzinfo=zone)
    nxt = day + timedelta(days=1)
    return datetime(nxt.year, nxt.month, nxt.day, tzinfo=zone).astimezone(UTC) - start.astimezone(UTC)


@pytest.mark.parametrize(
    ("name", "day", "quarters", "hours"),
    [
        ("Europe/Berlin", date(2026, 3, 29), 92, 23),
        ("Europe/Berlin", date(2026, 10, 25), 100, 25),
        ("Europe/Berlin", date(2026, 10, 26), 96, 24),
        ("Europe/Berlin", date(2026, 7, 1), 96, 24),
        ("Australia/Sydney", date(2026, 4, 5), 100, 25),  # southern hemisphere: DST ends in April
        ("Australia/Sydney", date(2026, 10, 4), 92, 23),  # and starts in October
        ("Australia/Sydney", date(2026, 1, 15), 96, 24),
    ],
)
def test_local_day_intervals_on_dst_days(name: str, day: date, quarters: int, hours: int) -> None:
    zone = ZoneInfo(name)
    assert local_day_intervals(day, zone, Q) == quarters == dateutil_day(day, name) / Q
    assert local_day_intervals(day, zone, H) == hours
    start, end = local_day(day, zone)
    assert start == datetime(day.year, day.month, day.day, tzinfo=dtz.gettz(name)).astimezone(UTC)
    assert end - start == dateutil_day(day, name)


def test_local_day_utc_bounds_in_berlin() -> None:
    assert local_day(date(2026, 3, 29), BERLIN) == (utc("2026-03-28T23:00Z"), utc("2026-03-29T22:00Z"))
    assert local_day(date(2026, 10, 25), BERLIN) == (utc("2026-10-24T22:00Z"), utc("2026-10-25T23:00Z"))


DST_ZONES = ["Europe/Berlin", "Australia/Sydney", "Australia/Lord_Howe", "America/New_York", "Europe/London"]


@settings(max_examples=300)
@given(day=st.dates(date(1990, 1, 1), date(2037, 12, 31)), name=st.sampled_from([*DST_ZONES, "Asia/Kolkata"]))
def test_local_day_agrees_with_dateutil(day: date, name: str) -> None:
    length = dateutil_day(day, name)
    start, end = local_day(day, ZoneInfo(name))
    assert end - start == length
    assert local_day_intervals(day, ZoneInfo(name), Q) == length / Q


def test_local_day_intervals_refuses_a_day_that_is_not_whole_intervals() -> None:
    lord_howe = ZoneInfo("Australia/Lord_Howe")  # a 30-minute DST shift: 23 h 30 min on 2026-10-04
    assert local_day_intervals(date(2026, 10, 4), lord_howe, Q) == 94
    error = refused(lambda: local_day_intervals(date(2026, 10, 4), lord_howe, H), "resolution", "resolution")
    assert "PT23H30M" in str(error) and "2026-10-04" in str(error)


def test_local_day_without_a_midnight_begins_at_the_jump() -> None:
    santiago = ZoneInfo("America/Santiago")  # 2026-09-06: 00:00 -04 jumps to 01:00 -03
    assert local_day(date(2026, 9, 6), santiago) == (utc("2026-09-06T04:00Z"), utc("2026-09-07T03:00Z"))
    apia = ZoneInfo("Pacific/Apia")  # 2011-12-30 was skipped to cross the date line
    assert local_day_intervals(date(2011, 12, 30), apia, Q) == 0


@settings(max_examples=300)
@given(day=st.dates(date(2020, 1, 1), date(2030, 12, 31)), wall=st.times(), name=st.sampled_from(
    ["Europe/Berlin", "Australia/Lord_Howe", "America/Santiago", "America/Havana"]))  # fmt: skip
def test_resolve_local_is_the_first_instant_reading_wall_or_later(day: date, wall: time, name: str) -> None:
    zone, wanted = ZoneInfo(name), datetime.combine(day, wall)
    at = resolve_local(day, wall, zone)
    assert at.astimezone(zone).replace(tzinfo=None) >= wanted
    assert (at - timedelta(microseconds=1)).astimezone(zone).replace(tzinfo=None) < wanted


def test_resolve_local_ignores_the_fold_of_the_wall_time() -> None:
    """Found by the property above: Santiago skips 00:00–01:00 on 3 September 2028; a wall time with
    fold=1 landed an hour before the jump, on the day before."""
    santiago = ZoneInfo("America/Santiago")
    jump = utc("2028-09-03T04:00Z")
    assert resolve_local(date(2028, 9, 3), time(0, fold=1), santiago) == jump
    assert resolve_local(date(2028, 9, 3), time(0), santiago) == jump


def test_resolve_local_on_berlin_dst_days() -> None:
    assert resolve_local(date(2026, 3, 29), time(2, 30), BERLIN) == utc("2026-03-29T01:00Z")  # skipped: the jump
    assert resolve_local(date(2026, 10, 25), time(2, 30), BERLIN) == utc("2026-10-25T00:30Z")  # twice: the first
    assert resolve_local(date(2026, 10, 25), time(12), BERLIN) == utc("2026-10-25T11:00Z")


# --- schedules ---------------------------------------------------------------------------------


def test_day_ahead_around_the_autumn_change() -> None:
    schedule = DayAhead(time(12), BERLIN)
    slots = schedule.slots(utc("2026-10-23T00:00Z"), utc("2026-10-25T23:59Z"))
    assert [s.fire_at for s in slots] == [utc("2026-10-23T10:00Z"), utc("2026-10-24T10:00Z"), utc("2026-10-25T11:00Z")]
    starts = ["2026-10-23T22:00Z", "2026-10-24T22:00Z", "2026-10-25T23:00Z"]
    assert [s.window_start for s in slots] == [utc(t) for t in starts]
    assert [(s.window_end - s.window_start) / Q for s in slots] == [96, 100, 96]
    days = (date(2026, 10, 24), date(2026, 10, 25), date(2026, 10, 26))
    assert [local_day_intervals(d, BERLIN, Q) for d in days] == [96, 100, 96]
    assert all(a.window_end == b.window_start for a, b in itertools.pairwise(slots))
    # (after, until]: a slot firing exactly at `after` is left out, one exactly at `until` is in.
    assert schedule.slots(utc("2026-10-23T10:00Z"), utc("2026-10-24T10:00Z")) == slots[1:2]


def test_day_ahead_in_spring() -> None:
    (slot,) = DayAhead(time(12), BERLIN).slots(utc("2026-03-28T00:00Z"), utc("2026-03-28T23:00Z"))
    assert slot == Slot(utc("2026-03-28T11:00Z"), utc("2026-03-28T23:00Z"), utc("2026-03-29T22:00Z"))
    assert (slot.window_end - slot.window_start) / Q == 92
    (skipped_gate,) = DayAhead(time(2, 30), BERLIN).slots(utc("2026-03-28T23:00Z"), utc("2026-03-29T22:00Z"))
    assert skipped_gate.fire_at == utc("2026-03-29T01:00Z")


def test_day_ahead_refuses_a_gate_with_an_offset() -> None:
    refused(lambda: DayAhead(time(12, tzinfo=UTC), BERLIN), "timezone", "gate_closure")


def test_rolling_twelve_slots() -> None:
    slots = ROLLING.slots(utc("2026-03-01T00:00Z"), utc("2026-03-01T03:00Z"))
    assert len(slots) == 12
    assert slots[0] == Slot(utc("2026-03-01T00:10Z"), utc("2026-03-01T00:15Z"), utc("2026-03-01T00:30Z"))
    assert slots[-1].fire_at == utc("2026-03-01T02:55Z")
    for a, b in itertools.pairwise(slots):
        assert b.fire_at - a.fire_at == Q and b.window_start == a.window_end
    assert all(on_grid(s.window_start, ORIGIN, Q) and s.window_start - s.fire_at == timedelta(minutes=5) for s in slots)


@pytest.mark.parametrize("field", ["every", "lead", "window"])
def test_rolling_refuses_non_positive_durations(field: str) -> None:
    values: dict[str, Any] = {"every": Q, "lead": Q, "window": Q, "origin": ORIGIN, field: timedelta(0)}
    refused(lambda: Rolling(**values), "resolution", field)


def test_due_on_time_then_nothing() -> None:
    last = utc("2026-03-01T00:15Z")  # the slot fired at 00:10
    assert due(ROLLING, last, utc("2026-03-01T00:20Z"), ORIGIN) == []
    (decision,) = due(ROLLING, last, utc("2026-03-01T00:25:10Z"), ORIGIN)
    assert decision.action is Action.FIRE and decision.slot.window_start == utc("2026-03-01T00:30Z")
    assert due(ROLLING, decision.slot.window_start, utc("2026-03-01T00:25:10Z"), ORIGIN) == []


def test_due_after_three_hours_down_skips_and_fires_one_late() -> None:
    last = utc("2026-03-01T00:15Z")
    decisions = due(ROLLING, last, utc("2026-03-01T03:12Z"), ORIGIN)
    assert [d.slot.window_start for d in decisions] == interval_starts(utc("2026-03-01T00:30Z"), 12, Q)
    assert [d.action for d in decisions] == [Action.SKIP] * 11 + [Action.LATE]
    # back two minutes later: the last window (03:15) has begun, so all are skipped.
    assert {d.action for d in due(ROLLING, last, utc("2026-03-01T03:15Z"), ORIGIN)} == {Action.SKIP}


def test_due_day_ahead_after_a_downtime() -> None:
    schedule = DayAhead(time(12), BERLIN)
    decisions = due(schedule, utc("2026-10-23T22:00Z"), utc("2026-10-25T12:30Z"), ORIGIN)
    assert [(d.slot.window_start, d.action) for d in decisions] == [
        (utc("2026-10-24T22:00Z"), Action.SKIP),  # 25 Oct had begun
        (utc("2026-10-25T23:00Z"), Action.LATE),  # 26 Oct has not: cleared late
    ]


def test_due_ignores_slots_due_before_the_schedule_existed() -> None:
    created = utc("2026-03-01T00:12Z")
    (decision,) = due(ROLLING, None, utc("2026-03-01T00:25Z"), created)
    assert decision == timegrid.Decision(ROLLING.slots(created, utc("2026-03-01T00:25Z"))[0], Action.FIRE)


@given(
    every=st.integers(1, 120), lead=st.integers(1, 300), window=st.integers(1, 240),
    last=st.none() | st.integers(-50, 400), now=st.integers(0, 800), created=st.integers(-100, 300),
)  # fmt: skip
def test_due_rolling_matches_brute_force(
    every: int, lead: int, window: int, last: int | None, now: int, created: int
) -> None:
    minute = timedelta(minutes=1)
    schedule = Rolling(every * minute, lead * minute, window * minute, ORIGIN)
    at, created_at = ORIGIN + now * minute, ORIGIN + created * minute
    last_at = None if last is None else ORIGIN + last * minute
    decisions = due(schedule, last_at, at, created_at)
    expected = [  # every slot k by brute force: due, not yet fired, fired after the schedule existed
        ORIGIN + k * every * minute for k in range(-200, 1201)
        if created_at < ORIGIN + (k * every - lead) * minute <= at
        and (last_at is None or ORIGIN + k * every * minute > last_at)
    ]  # fmt: skip
    assert [d.slot.window_start for d in decisions] == expected
    fired = [d for d in decisions if d.action is not Action.SKIP]
    assert len(fired) <= 1
    for d in fired:
        assert d.slot.fire_at <= at < d.slot.window_start and d == decisions[-1]
    open_ = [d for d in decisions if d.slot.window_start > at]
    assert (len(fired) == 1) == bool(open_)
    if fired:
        assert fired[0] == open_[-1]
        assert (fired[0].action is Action.LATE) == (at - fired[0].slot.fire_at > timedelta(minutes=1))
        assert due(schedule, fired[0].slot.window_start, at, created_at) == []


def test_parse_schedule() -> None:
    assert parse_schedule({"kind": "day_ahead", "gate_closure": "12:00"}, tz=BERLIN) == DayAhead(time(12), BERLIN)
    spec = {"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT1H", "origin": "2026-01-01T00:00:00Z"}
    assert parse_schedule(spec, tz=BERLIN) == Rolling(Q, timedelta(minutes=5), H, ORIGIN)
    refused(lambda: parse_schedule({**spec, "every": "PT7M"}, tz=BERLIN), "resolution", "every")
    refused(lambda: parse_schedule({**spec, "lead": "5 minutes"}, tz=BERLIN), "resolution", "lead")
    refused(lambda: parse_schedule({**spec, "origin": "2026-01-01T00:00:00"}, tz=BERLIN), "naive", "origin")
    refused(lambda: parse_schedule({**spec, "origin": "yesterday"}, tz=BERLIN), "schedule", "origin")
    refused(lambda: parse_schedule({"kind": "rolling"}, tz=BERLIN), "schedule", "every")
    refused(
        lambda: parse_schedule({"kind": "day_ahead", "gate_closure": "25:00"}, tz=BERLIN), "schedule", "gate_closure"
    )
    # exactly HH:MM, as documented (issue 31, finding 6): an offset, seconds, fractions, a missing
    # colon or a leading T were accepted before
    for lenient in ("12:00+01:00", "1200", "T12:00", "12:00:00", "12:00:00.5", "23:59:59.999999", "7:30", "24:00"):
        refused(
            partial(parse_schedule, {"kind": "day_ahead", "gate_closure": lenient}, tz=BERLIN),
            "schedule",
            "gate_closure",
        )
    day_ahead = parse_schedule({"kind": "day_ahead", "gate_closure": "23:59"}, tz=BERLIN)
    assert isinstance(day_ahead, DayAhead) and day_ahead.gate_closure == time(23, 59)
    refused(lambda: parse_schedule({"kind": "weekly"}, tz=BERLIN), "schedule", "kind")
