"""The time grid and the schedule calendar of a community: pure ``datetime`` and ``zoneinfo``.

Time is stored in UTC; a community's zone only says where its local days begin and when its
day-ahead gate closes. Every datetime given must be timezone-aware (a naive one is a
:class:`GridError` with rule ``naive`` naming the argument) and every datetime returned is UTC.

A *grid* is an ``origin`` and a ``resolution``: interval k starts at ``origin + k·resolution``,
counted in UTC, so a DST change never moves it.

**Local wall-clock times** (midnight, a gate closure) resolve to the *first instant at which
the local clock reads that time or later*: of a time read twice (autumn) the first reading, of a
time skipped (spring) the instant of the jump. 02:30 on 2026-10-25 in Europe/Berlin is 00:30Z
(CEST); 02:30 on 2026-03-29 is 01:00Z, the moment the clocks jump to 03:00 CEST.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, date, datetime, time, timedelta
from enum import StrEnum
from typing import Protocol, TypeVar
from zoneinfo import ZoneInfo

from microclear_client.units import (
    DAY,
    GridError,
    check_currency,
    check_timezone,
    duration_text,
    format_duration,
    format_resolution,
    minor_unit,
    parse_duration,
    parse_minutes,
    parse_resolution,
    positive_duration,
)

__all__ = [
    "Action",
    "DayAhead",
    "Decision",
    "GridError",
    "Rolling",
    "Schedule",
    "Slot",
    "check_currency",
    "check_timezone",
    "due",
    "final_until",
    "first_off_grid",
    "floor_to_grid",
    "format_duration",
    "format_resolution",
    "interval_starts",
    "local_day",
    "local_day_intervals",
    "minor_unit",
    "next_boundary",
    "on_grid",
    "parse_duration",
    "parse_resolution",
    "parse_schedule",
    "parse_wall_time",
    "require_on_grid",
    "resolve_local",
]

_MINUTE = timedelta(minutes=1)
_MICROSECOND = timedelta(microseconds=1)
_T = TypeVar("_T")


def _iso(value: datetime) -> str:
    """ISO 8601 as given, with ``Z`` for a zero offset."""
    text = value.isoformat()
    return text[:-6] + "Z" if text.endswith("+00:00") else text


def _utc(value: datetime, field: str) -> datetime:
    """``value`` in UTC; a naive datetime is refused, naming ``field``."""
    if value.tzinfo is None or value.utcoffset() is None:
        raise GridError(
            f"{field} = {value.isoformat()} has no time zone; give it with an offset, e.g. {value.isoformat()}Z",
            rule="naive",
            field=field,
        )
    return value.astimezone(UTC)


# --- grids -------------------------------------------------------------------------------------


def floor_to_grid(ts: datetime, origin: datetime, resolution: timedelta) -> datetime:
    """The start (UTC) of the grid interval that contains ``ts``: the last grid time at or before it."""
    start, step = _utc(origin, "origin"), positive_duration(resolution, "resolution")
    return start + (_utc(ts, "ts") - start) // step * step


def on_grid(ts: datetime, origin: datetime, resolution: timedelta) -> bool:
    """Whether ``ts`` is an interval start ``origin + k·resolution`` (k any integer), compared in UTC."""
    return floor_to_grid(ts, origin, resolution) == _utc(ts, "ts")


def require_on_grid(ts: datetime, origin: datetime, resolution: timedelta, *, field: str) -> datetime:
    """``ts`` in UTC if it is on the grid; else a `GridError` (rule ``off_grid``) naming the two nearest grid times."""
    utc = _utc(ts, field)
    below = floor_to_grid(utc, origin, resolution)
    if below != utc:
        zone = ts.tzinfo
        raise GridError(
            f"{field} = {_iso(ts)} is not on the grid of {duration_text(resolution)} intervals from"
            f" {_iso(origin)}; the nearest grid times are {_iso(below.astimezone(zone))}"
            f" and {_iso((below + resolution).astimezone(zone))}",
            rule="off_grid",
            field=field,
        )
    return utc


def first_off_grid(timestamps: Iterable[datetime], origin: datetime, resolution: timedelta) -> int | None:
    """The index of the first timestamp not on the grid, or None when all are on it."""
    for i, ts in enumerate(timestamps):
        if not on_grid(_utc(ts, f"timestamps[{i}]"), origin, resolution):
            return i
    return None


def interval_starts(start: datetime, count: int, resolution: timedelta) -> list[datetime]:
    """The ``count`` interval starts ``start + k·resolution`` (k = 0 … count − 1), in UTC."""
    first, step = _utc(start, "start"), positive_duration(resolution, "resolution")
    if count < 0:
        raise GridError(f"count = {count} must be zero or more", rule="count", field="count")
    return [first + k * step for k in range(count)]


def next_boundary(now: datetime, origin: datetime, resolution: timedelta) -> datetime:
    """The first grid time *strictly after* ``now`` (UTC); on a boundary it is the one after.

    A loop that sleeps until ``next_boundary(now)`` and handles it never sees a boundary twice;
    use `on_grid` to ask whether ``now`` itself is one.
    """
    return floor_to_grid(_utc(now, "now"), origin, resolution) + resolution


# --- local days --------------------------------------------------------------------------------


def resolve_local(day: date, wall: time, tz: ZoneInfo) -> datetime:
    """The first instant (UTC) at which the clock in ``tz`` reads ``wall`` on ``day``, or later.

    A reading that occurs twice gives the first; a skipped one gives the instant of the jump.
    """
    if wall.tzinfo is not None:
        raise GridError(f"wall = {wall} must be a local wall-clock time without tzinfo", rule="timezone", field="wall")
    wanted = datetime.combine(day, wall.replace(fold=0))  # a reading, not one of its two instants
    after = wanted.replace(tzinfo=tz).astimezone(UTC)  # fold=0: the first reading, or past a jump
    if after.astimezone(tz).replace(tzinfo=None) == wanted:
        return after
    before = wanted.replace(tzinfo=tz, fold=1).astimezone(UTC)  # in a gap, fold=1 lands before the jump
    while after - before > _MICROSECOND:  # bisect: the clock reads < wanted at before, >= at after
        mid = before + (after - before) // 2
        if mid.astimezone(tz).replace(tzinfo=None) >= wanted:
            after = mid
        else:
            before = mid
    return after


def final_until(now: datetime, settle_after: timedelta, tz: ZoneInfo) -> datetime:
    """The start of the first local day in ``tz`` that is not final at ``now``: a day is final once
    ``settle_after`` has passed since it ended (UTC)."""
    cutoff = _utc(now, "now") - settle_after
    return local_day(cutoff.astimezone(tz).date(), tz)[0]  # the day holding the cutoff is not final


def local_day(day: date, tz: ZoneInfo) -> tuple[datetime, datetime]:
    """The UTC start and end of the local calendar ``day`` in ``tz``: [its midnight, the next midnight)."""
    return resolve_local(day, time(0), tz), resolve_local(day + DAY, time(0), tz)


def local_day_intervals(day: date, tz: ZoneInfo, resolution: timedelta) -> int:
    """How many intervals of ``resolution`` the local ``day`` holds: 92 / 96 / 100 quarter-hours in Berlin.

    A day that is not a whole number of intervals (23 h 30 min on Lord Howe Island at PT1H) is refused.
    """
    start, end = local_day(day, tz)
    count, rest = divmod(end - start, positive_duration(resolution, "resolution"))
    if rest:
        raise GridError(
            f"the local day {day} in {tz.key} lasts {duration_text(end - start)}, not a whole number of"
            f" {duration_text(resolution)} intervals",
            rule="resolution",
            field="resolution",
        )
    return count


# --- schedules ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Slot:
    """One scheduled clearing: run it at ``fire_at`` for the window [``window_start``, ``window_end``), all UTC."""

    fire_at: datetime
    window_start: datetime
    window_end: datetime


class Action(StrEnum):
    """What to do with a slot that came due: fire on time, fire it late, or skip it."""

    FIRE = "fire"
    LATE = "late"
    SKIP = "skip"


@dataclass(frozen=True)
class Decision:
    """What `due` says to do with one ``slot``."""

    slot: Slot
    action: Action


class Schedule(Protocol):
    """What `due` needs of a schedule: its slots, and how far ahead of its window a slot fires."""

    @property
    def max_lead(self) -> timedelta:
        """An upper bound on ``window_start - fire_at`` over the schedule's slots."""
        ...

    def slots(self, after: datetime, until: datetime) -> list[Slot]:
        """The slots whose ``fire_at`` is in (``after``, ``until``], in order."""
        ...


@dataclass(frozen=True)
class DayAhead:
    """Fires at the local ``gate_closure`` on each local day D and clears the whole local day D + 1."""

    gate_closure: time
    tz: ZoneInfo

    def __post_init__(self) -> None:
        if self.gate_closure.tzinfo is not None:
            raise GridError(
                f"gate_closure = {self.gate_closure} must be a local wall-clock time without an offset",
                rule="timezone",
                field="gate_closure",
            )

    @property
    def max_lead(self) -> timedelta:
        return 2 * DAY  # at most 24 h plus a DST shift, from a gate at 00:00

    def slot_on(self, day: date) -> Slot:
        """The slot whose gate closes on local ``day`` (see `resolve_local` for DST days)."""
        return Slot(resolve_local(day, self.gate_closure, self.tz), *local_day(day + DAY, self.tz))

    def slots(self, after: datetime, until: datetime) -> list[Slot]:
        """The slots whose ``fire_at`` is in (``after``, ``until``], in order."""
        first, last = _utc(after, "after"), _utc(until, "until")
        day, out = first.astimezone(self.tz).date() - DAY, []
        while day <= last.astimezone(self.tz).date() + DAY:
            slot = self.slot_on(day)
            if first < slot.fire_at <= last:
                out.append(slot)
            day += DAY
        return out


@dataclass(frozen=True)
class Rolling:
    """Fires ``lead`` before each grid time ``origin + k·every`` and clears [that time, that time + ``window``)."""

    every: timedelta
    lead: timedelta
    window: timedelta
    origin: datetime

    def __post_init__(self) -> None:
        for name in ("every", "lead", "window"):
            positive_duration(getattr(self, name), name)
        object.__setattr__(self, "origin", _utc(self.origin, "origin"))

    @property
    def max_lead(self) -> timedelta:
        return self.lead

    def slots(self, after: datetime, until: datetime) -> list[Slot]:
        """The slots whose ``fire_at`` is in (``after``, ``until``], in order."""
        first, last = _utc(after, "after"), _utc(until, "until")
        k, out = (first + self.lead - self.origin) // self.every + 1, []
        while (start := self.origin + k * self.every) - self.lead <= last:
            out.append(Slot(start - self.lead, start, start + self.window))
            k += 1
        return out


def due(
    schedule: Schedule,
    last_fired_window_start: datetime | None,
    now: datetime,
    created_at: datetime,
    *,
    grace: timedelta = _MINUTE,
) -> list[Decision]:
    """What to do, at ``now``, with each slot that came due since the last one fired, in order.

    Due slots are those with ``created_at < fire_at <= now`` whose window starts after
    ``last_fired_window_start`` (all since ``created_at`` when nothing fired yet). A slot whose
    window has begun (``window_start <= now``) is skipped: a window that started is never
    cleared. Of the rest only the most recent is fired, ``fire`` when ``now`` is within ``grace``
    of its ``fire_at``, else ``late`` (after a downtime); older ones are skipped. So one call
    fires at most one slot, and a call after recording it returns no further fire.
    """
    at, created = _utc(now, "now"), _utc(created_at, "created_at")
    last = None if last_fired_window_start is None else _utc(last_fired_window_start, "last_fired_window_start")
    after = created if last is None else max(created, last - schedule.max_lead)
    pending = [s for s in schedule.slots(after, at) if last is None or s.window_start > last]
    open_ = [s for s in pending if s.window_start > at]
    chosen = open_[-1] if open_ else None
    decisions = []
    for slot in pending:
        if slot is not chosen:
            decisions.append(Decision(slot, Action.SKIP))
        else:
            decisions.append(Decision(slot, Action.FIRE if at - slot.fire_at <= grace else Action.LATE))
    return decisions


def _field(spec: Mapping[str, object], key: str, parse: Callable[[str], _T], expected: str) -> _T:
    """``spec[key]`` parsed; a missing or malformed value is a `GridError` naming ``key``."""
    value = spec.get(key)
    if isinstance(value, str):
        try:
            return parse(value)
        except GridError:
            raise
        except ValueError:
            pass
    raise GridError(f"{key} = {value!r} is not {expected}", rule="schedule", field=key)


_WALL = re.compile(r"([01][0-9]|2[0-3]):([0-5][0-9])")


def parse_wall_time(text: str) -> time:
    """A local wall-clock time written exactly ``HH:MM`` (00:00 … 23:59); anything else (``1200``,
    ``T12:00``, seconds, fractions, offsets) is a ``ValueError``."""
    match = _WALL.fullmatch(text)
    if match is None:
        raise ValueError(f"{text!r} is not HH:MM")
    return time(int(match.group(1)), int(match.group(2)))


def parse_schedule(spec: Mapping[str, object], *, tz: ZoneInfo) -> DayAhead | Rolling:
    """A schedule from its API spec, in the community's zone ``tz``.

    ``{"kind": "day_ahead", "gate_closure": "12:00"}`` or ``{"kind": "rolling", "every": "PT15M",
    "lead": "PT5M", "window": "PT1H", "origin": "2026-01-01T00:00:00Z"}``.
    """
    kind = spec.get("kind")
    if kind == "day_ahead":
        return DayAhead(_field(spec, "gate_closure", parse_wall_time, "a local time HH:MM such as '12:00'"), tz)
    if kind == "rolling":
        return Rolling(
            every=_field(spec, "every", functools.partial(parse_resolution, field="every"), "a resolution"),
            lead=_field(spec, "lead", lambda t: parse_minutes(t, "lead", divides_day=False), "a duration"),
            window=_field(spec, "window", lambda t: parse_minutes(t, "window", divides_day=False), "a duration"),
            origin=_field(
                spec, "origin", datetime.fromisoformat, "an ISO 8601 datetime such as '2026-01-01T00:00:00Z'"
            ),
        )
    raise GridError(
        f"kind = {kind!r} is not a schedule kind; use 'day_ahead' or 'rolling'", rule="schedule", field="kind"
    )
