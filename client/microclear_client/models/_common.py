"""What every body shares: strict numbers, matrices, names, time zones, timestamps, resolutions,
lookaheads, the terminal cost, the request base."""

from __future__ import annotations

import unicodedata
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import AfterValidator, AwareDatetime, BaseModel, BeforeValidator, ConfigDict, Field

import microclear_client.units as timegrid
from microclear_client.enums import JobStatus

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
NonNegativeFloat = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
StrictInt = Annotated[int, Field(strict=True)]
Matrix = Annotated[list[list[FiniteFloat]], Field(min_length=1)]
Vector = Annotated[list[FiniteFloat], Field(min_length=1)]


def _plain_name(value: str) -> str:
    """A name shown to people: no control characters (NUL, newlines, escapes) and no invisible
    formatting characters (bidirectional overrides and isolates, zero-width marks), which would
    disguise one name as another or break a plot or a log line."""
    for ch in value:
        category = unicodedata.category(ch)
        if category in ("Cc", "Cf"):
            what = unicodedata.name(ch, category)
            raise ValueError(f"must not contain control or formatting characters; found U+{ord(ch):04X} ({what})")
    return value


Name = Annotated[str, Field(min_length=1, max_length=200, pattern=r"\S"), AfterValidator(_plain_name)]

RunStatus = JobStatus  # a clearing run has its job's statuses


def _iso_text(value: Any) -> Any:
    """A timestamp is ISO 8601 text (a number is not a time: pydantic would read it as Unix seconds)."""
    if not isinstance(value, str | datetime):
        raise ValueError("must be an ISO 8601 date-time string with an offset, e.g. 2025-06-01T00:00:00Z")
    return value


def _iana_zone(value: str) -> str:
    """An IANA time-zone name that this machine's tz database knows."""
    try:
        ZoneInfo(value)
    except (ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"unknown time zone {value!r}; use an IANA name such as Australia/Sydney or UTC") from None
    return value


TimeZoneName = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_iana_zone)]


def _resolution(value: str) -> str:
    return timegrid.format_resolution(timegrid.parse_resolution(value))


Resolution = Annotated[
    str,
    Field(description="ISO 8601 duration of one interval that divides a day: PT15M, PT30M, PT1H, …"),
    AfterValidator(_resolution),
]


#: the range of times the service accepts: a market clears neither before 1970 nor after 2200
EARLIEST, LATEST = datetime(1970, 1, 1, tzinfo=UTC), datetime(2200, 1, 1, tzinfo=UTC)


def _in_range(value: datetime) -> datetime:
    if not EARLIEST <= value < LATEST:
        raise ValueError(f"must be from {EARLIEST.isoformat()} to before {LATEST.isoformat()}, got {value.isoformat()}")
    return value


Timestamp = Annotated[AwareDatetime, BeforeValidator(_iso_text), AfterValidator(_in_range)]


#: the longest lookahead a community, a schedule or a clearing may ask for
MAX_LOOKAHEAD = timedelta(days=7)
LOOKAHEAD = (
    "ISO 8601 hours and minutes (PT12H), or PT0S for none: a window is solved over its delivery plus this much "
    "more; only the delivery's prices are firm (the price curve, statements, OpenADR), the lookahead's are "
    "advisory (in the run, marked) and its forecasts must be there (or the missing-data policy applies); a whole "
    "number of the community's intervals, at most PT168H"
)


def _lookahead(value: str) -> str:
    if value in ("PT0S", "PT0M", "PT0H"):
        return "PT0S"
    return timegrid.format_duration(timegrid.parse_duration(value, field="lookahead", at_most=MAX_LOOKAHEAD))


Lookahead = Annotated[str, Field(max_length=16), AfterValidator(_lookahead)]


Terminal = Literal["stage", "cost_to_go"]
TERMINAL = (
    "a window's terminal cost: stage (φ_i = Q_i, the paper's finite horizon: the window ends the world) or "
    "cost_to_go (each agent's infinite-horizon cost-to-go at λ̄, the mean of the prices delivered over the day "
    "before the window, the window's own without one; recorded in each run; docs/terminal-cost.md)"
)


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)
