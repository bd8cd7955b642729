"""The service's clock: what "now" is for belief times, ``as_of``, run times and the scheduler.

One clock per process, chosen by ``MICROCLEAR_CLOCK``: ``system`` (the default),
``file:/path/to/instant`` — the instant is read from that file (ISO 8601 with offset) on
every call, so a test can run a real server through days of schedules without sleeping —
or ``offset:SECONDS`` — the machine's time shifted by SECONDS (processes given the same
offset agree; a test puts "now" a known distance from the next interval boundary).
In-process tests install a :class:`ManualClock` with :func:`use`.  Every timestamp the service
writes comes from :func:`now` (``service.store.models.utcnow``).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Protocol


class Clock(Protocol):
    def now(self) -> datetime: ...


class SystemClock:
    """The machine's time, UTC."""

    def now(self) -> datetime:
        return datetime.now(UTC)


class FileClock:
    """The instant written in a file (ISO 8601 with offset), read on every call."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def now(self) -> datetime:
        return _instant(self.path.read_text(encoding="utf-8"), str(self.path))


class OffsetClock:
    """The machine's time shifted by a fixed number of seconds (negative: in the past)."""

    def __init__(self, seconds: float) -> None:
        self.offset = timedelta(seconds=seconds)

    def now(self) -> datetime:
        return datetime.now(UTC) + self.offset


def _instant(text: str, where: str) -> datetime:
    value = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    if value.tzinfo is None:
        raise ValueError(f"{where}: the clock's instant {text!r} has no offset")
    return value.astimezone(UTC)


class ManualClock:
    """A clock a test sets and advances."""

    def __init__(self, start: datetime) -> None:
        if start.tzinfo is None:
            raise ValueError("a clock's time must be timezone-aware")
        self.current = start.astimezone(UTC)

    def now(self) -> datetime:
        return self.current

    def advance(self, by: timedelta) -> datetime:
        self.current += by
        return self.current


def from_setting(value: str) -> Clock:
    """The clock named by ``MICROCLEAR_CLOCK`` (``system``, ``file:PATH`` or ``offset:SECONDS``)."""
    if value == "system":
        return SystemClock()
    if value.startswith("file:"):
        return FileClock(Path(value[len("file:") :]))
    if value.startswith("offset:"):
        return OffsetClock(float(value[len("offset:") :]))
    raise ValueError(f"MICROCLEAR_CLOCK must be 'system', 'file:PATH' or 'offset:SECONDS', got {value!r}")


_clock: Clock = SystemClock()


def use(clock: Clock) -> Clock:
    """Make ``clock`` this process's clock; returns the one it replaces."""
    global _clock
    previous, _clock = _clock, clock
    return previous


def now() -> datetime:
    """Now, UTC, by this process's clock."""
    return _clock.now()


__all__ = ["Clock", "FileClock", "ManualClock", "SystemClock", "from_setting", "now", "use"]
