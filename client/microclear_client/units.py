"""The units of the API's text: ISO 8601 durations and resolutions, ISO 4217 currencies, IANA zones.

What a request model checks before it is sent (``microclear_client.models``) and the service checks
again when it arrives (``service.timegrid`` builds its grids on these): pure ``datetime``,
``zoneinfo`` and ``iso4217``.
"""

from __future__ import annotations

import functools
import re
import zoneinfo
from datetime import timedelta
from zoneinfo import ZoneInfo

import iso4217

__all__ = [
    "DAY",
    "GridError",
    "check_currency",
    "check_timezone",
    "duration_text",
    "format_duration",
    "format_resolution",
    "minor_unit",
    "parse_duration",
    "parse_minutes",
    "parse_resolution",
    "positive_duration",
]

DAY = timedelta(days=1)
_MINUTE = timedelta(minutes=1)
_DURATION = re.compile(r"PT(?:([0-9]{1,6})H)?(?:([0-9]{1,6})M)?", re.ASCII)
#: Names zoneinfo finds that are not IANA zones to run a community in.
_NOT_ZONES = frozenset({"localtime", "posixrules", "Factory"})


class GridError(ValueError):
    """A time, duration, currency, zone or schedule refused: ``rule`` is a slug, ``field`` the argument.

    Rules: ``naive``, ``off_grid``, ``resolution``, ``range``, ``count``, ``currency``, ``timezone``,
    ``schedule``.
    """

    def __init__(self, message: str, *, rule: str, field: str) -> None:
        super().__init__(message)
        self.rule = rule
        self.field = field


def duration_text(td: timedelta) -> str:
    """Any positive duration as ISO 8601 hours, minutes and seconds (for messages and formatting)."""
    hours, rest = divmod(td, timedelta(hours=1))
    minutes, rest = divmod(rest, _MINUTE)
    seconds = f"{rest.total_seconds():g}S" if rest else ""
    text = (f"{hours}H" if hours else "") + (f"{minutes}M" if minutes else "") + seconds
    return "PT" + (text or "0S")


def positive_duration(td: timedelta, field: str) -> timedelta:
    """``td`` if it is longer than zero; else refused, naming ``field``."""
    if td <= timedelta(0):
        raise GridError(f"{field} = {td} must be a positive duration", rule="resolution", field=field)
    return td


# --- durations ---------------------------------------------------------------------------------


def parse_minutes(text: str, field: str, *, divides_day: bool) -> timedelta:
    """A positive whole number of minutes written ``PTnH``, ``PTnM`` or ``PTnHnM``."""
    match = _DURATION.fullmatch(text)
    if match is None or match.groups() == (None, None):
        raise GridError(
            f"{field} = {text!r} is not an ISO 8601 duration in hours and minutes such as PT15M, PT1H or PT1H30M"
            " (days and seconds are not accepted: a local day lasts 23 to 25 hours)",
            rule="resolution",
            field=field,
        )
    hours, minutes = (int(g or 0) for g in match.groups())
    td = timedelta(hours=hours, minutes=minutes)
    if not td:
        raise GridError(
            f"{field} = {text} is zero; give a positive duration such as PT15M", rule="resolution", field=field
        )
    if divides_day and DAY % td:
        raise GridError(
            f"{field} = {text} does not divide 24 hours into whole intervals; use e.g. PT5M, PT15M, PT30M or PT1H",
            rule="resolution",
            field=field,
        )
    return td


def parse_resolution(text: str, *, field: str = "resolution") -> timedelta:
    """The interval length written in ISO 8601 as ``PTnM``, ``PTnH`` or ``PTnHnM``.

    It must be at least one minute, whole minutes, and divide 24 hours (PT7M does not). Day,
    week and second designators, signs and fractions are refused.
    """
    return parse_minutes(text, field, divides_day=True)


def parse_duration(text: str, *, field: str, at_most: timedelta) -> timedelta:
    """A positive duration written in ISO 8601 hours and minutes (``PT6H``, ``PT90M``, ``PT1H30M``),
    at most ``at_most``; days, seconds, signs and fractions are refused, naming ``field``."""
    td = parse_minutes(text, field, divides_day=False)
    if td > at_most:
        raise GridError(
            f"{field} = {text} is longer than {duration_text(at_most)}, the most it may be", rule="range", field=field
        )
    return td


def format_duration(td: timedelta) -> str:
    """A non-negative duration as ISO 8601 hours, minutes and seconds (``PT18H``, ``PT45M``, ``PT0S``)."""
    if td < timedelta(0):
        raise GridError(f"duration {td} is negative", rule="range", field="duration")
    return duration_text(td)


def format_resolution(td: timedelta) -> str:
    """The canonical ISO 8601 text of a resolution (``PT15M``, ``PT1H``, ``PT1H30M``); inverse of `parse_resolution`."""
    positive_duration(td, "resolution")
    if td % _MINUTE or DAY % td:
        raise GridError(
            f"resolution = {duration_text(td)} is not whole minutes dividing 24 hours",
            rule="resolution",
            field="resolution",
        )
    return duration_text(td)


# --- currencies and zones ----------------------------------------------------------------------


def check_currency(code: str, *, field: str = "currency") -> str:
    """``code`` if it is an active ISO 4217 alphabetic currency code in capitals that has a minor unit.

    Fund, metal and testing codes (XAU, XDR, XTS, XXX...) have no minor unit and are refused.
    """
    shaped = len(code) == 3 and code.isascii() and code.isalpha()
    try:
        currency = iso4217.Currency(code.upper()) if shaped else None
    except ValueError:
        currency = None
    if currency is None:
        raise GridError(
            f"{field} = {code!r} is not an ISO 4217 currency code; give three capital letters such as EUR, USD or JPY",
            rule="currency",
            field=field,
        )
    if code != currency.code:
        raise GridError(f"{field} = {code!r}: write it in capitals, {currency.code!r}", rule="currency", field=field)
    if currency.exponent is None:
        raise GridError(
            f"{field} = {code!r} ({currency.currency_name}) has no minor unit; it is not a currency to settle in",
            rule="currency",
            field=field,
        )
    return code


def minor_unit(code: str) -> int:
    """The number of decimals of ``code``'s minor unit (2 for EUR, 0 for JPY, 3 for KWD)."""
    exponent = iso4217.Currency(check_currency(code)).exponent
    assert exponent is not None  # check_currency refuses codes without one
    return exponent


@functools.cache
def _zone_names() -> frozenset[str]:
    return frozenset(zoneinfo.available_timezones()) - _NOT_ZONES


def check_timezone(name: str, *, field: str = "timezone") -> ZoneInfo:
    """The IANA zone ``name`` (such as ``Europe/Berlin``); unknown names are refused."""
    if name not in _zone_names():
        near = sorted(n for n in _zone_names() if n.lower() == name.lower())
        hint = f"did you mean {near[0]!r}?" if near else "give an IANA name such as 'Europe/Berlin'"
        raise GridError(f"{field} = {name!r} is not an IANA time zone; {hint}", rule="timezone", field=field)
    return ZoneInfo(name)
