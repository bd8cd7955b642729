"""What every body shares: strict numbers, matrices, names, time zones, the request base."""

from __future__ import annotations

import unicodedata
from datetime import datetime
from typing import Annotated, Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from service.enums import JobStatus

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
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


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)
