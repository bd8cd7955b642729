"""A scenario file's time grid and its series (:mod:`solver.scenario`): interval t starts at
``start`` + t·``resolution`` (ISO 8601 with its UTC offset; whole minutes dividing a day), counted
in absolute time so a DST change never moves it; a SERIES ``{"start", "values", "unit",
"resolution"?}`` becomes its values per interval from the grid's start, in kWh, °C or currency/kWh."""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from .errors import InvalidMarketError

SERIES_KEYS = {"start", "values", "unit", "resolution"}
#: energy units of a series: (kWh per unit, True for average power: × the interval in hours)
ENERGY_UNITS: dict[str, tuple[float, bool]] = {
    "kWh": (1.0, False),
    "Wh": (1e-3, False),
    "kW": (1.0, True),
    "W": (1e-3, True),
}
TEMPERATURE_UNITS = {"°C", "degC"}
#: a price series' unit: a currency (any code, or none) per energy unit; its values become currency/kWh
_PRICE_UNIT = re.compile(r"[^/\s]*/(kWh|MWh|Wh)")
PRICE_UNITS = {"kWh": 1.0, "MWh": 1e-3, "Wh": 1e3}
_DURATION = re.compile(r"PT(?:([0-9]{1,4})H)?(?:([0-9]{1,4})M)?", re.ASCII)
_NOT_ZONES = frozenset({"localtime", "posixrules", "Factory"})


@dataclass(frozen=True)
class ScenarioGrid:
    """A scenario's time grid: interval t starts at ``start`` + t·``interval_minutes`` (absolute time).

    ``start`` is as written (with its offset; ``None`` when the file has none),
    ``timezone`` the IANA zone to show times in (``None``: the offset of ``start``).
    """

    start: datetime | None
    interval_minutes: int = 60
    timezone: str | None = None

    @property
    def resolution(self) -> str:
        """The interval as an ISO 8601 duration (``PT15M``, ``PT1H``, ``PT1H30M``)."""
        hours, minutes = divmod(self.interval_minutes, 60)
        return "PT" + (f"{hours}H" if hours else "") + (f"{minutes}M" if minutes else "")

    def interval_starts(self, count: int) -> list[datetime]:
        """The start of intervals 0..count−1, in ``timezone`` (else in the offset of ``start``)."""
        if self.start is None:
            raise InvalidMarketError("the scenario has no start time", field="start", rule="required")
        step = timedelta(minutes=self.interval_minutes)
        zone = ZoneInfo(self.timezone) if self.timezone else self.start.tzinfo
        return [(self.start + t * step).astimezone(zone) for t in range(count)]


def _aware(value: Any, field: str, *, agent: str | None = None) -> datetime:
    """An ISO 8601 time with its UTC offset (``Z`` allowed)."""
    who = f"agent '{agent}': " if agent else ""
    if not isinstance(value, str):
        raise InvalidMarketError(
            f"{who}{field} must be an ISO 8601 time, got {value!r}", agent=agent, field=field, rule="format"
        )
    try:
        t = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        raise InvalidMarketError(
            f"{who}{field} must be an ISO 8601 time, got {value!r}", agent=agent, field=field, rule="format"
        ) from None
    if t.tzinfo is None or t.utcoffset() is None:
        raise InvalidMarketError(
            f"{who}{field} must carry its UTC offset (e.g. {value}+02:00 or {value}Z)",
            agent=agent,
            field=field,
            rule="naive",
        )
    return t


def _minutes(text: Any, field: str, *, agent: str | None = None) -> int:
    """An ISO 8601 duration ``PTnH``, ``PTnM`` or ``PTnHnM`` in whole minutes dividing a day."""
    who = f"agent '{agent}': " if agent else ""
    match = _DURATION.fullmatch(text) if isinstance(text, str) else None
    if match is None or match.groups() == (None, None):
        raise InvalidMarketError(
            f"{who}{field} must be an ISO 8601 duration in hours and minutes such as PT15M or PT1H, got {text!r}",
            agent=agent,
            field=field,
            rule="resolution",
        )
    hours, minutes = (int(g or 0) for g in match.groups())
    return _divides_day(60 * hours + minutes, field, agent=agent, shown=text)


def _divides_day(minutes: int, field: str, *, agent: str | None = None, shown: Any = None) -> int:
    if minutes < 1 or 1440 % minutes:
        who = f"agent '{agent}': " if agent else ""
        raise InvalidMarketError(
            f"{who}{field} = {shown if shown is not None else minutes} must be whole minutes dividing a day "
            "(1440), e.g. PT15M, PT30M, PT1H",
            agent=agent,
            field=field,
            rule="resolution",
        )
    return minutes


def scenario_grid(data: Any) -> ScenarioGrid:
    """The time grid of a scenario dictionary (``start``, ``resolution`` / ``interval_minutes``,
    ``timezone``), checked; errors name the field."""
    if not isinstance(data, dict):
        raise InvalidMarketError("a scenario must be a JSON object", field="scenario", rule="type")
    minutes = grid_minutes(data)
    start = None if data.get("start") is None else _aware(data["start"], "start")
    zone = data.get("timezone")
    if zone is not None:
        try:
            if not isinstance(zone, str) or zone in _NOT_ZONES:
                raise ValueError(zone)
            ZoneInfo(zone)
        except (ZoneInfoNotFoundError, ValueError):
            raise InvalidMarketError(
                f"timezone must be an IANA time zone such as Europe/Berlin or UTC, got {zone!r}",
                field="timezone",
                rule="timezone",
            ) from None
    return ScenarioGrid(start=start, interval_minutes=minutes or 60, timezone=zone)


def grid_minutes(data: dict[str, Any]) -> int | None:
    """The interval the file states (``resolution`` or ``interval_minutes``), None if neither."""
    given = data.get("interval_minutes")
    if given is not None:
        if isinstance(given, bool) or not isinstance(given, int):
            raise InvalidMarketError(
                f"interval_minutes must be a whole number of minutes, got {given!r}",
                field="interval_minutes",
                rule="resolution",
            )
        given = _divides_day(given, "interval_minutes")
    if data.get("resolution") is None:
        return given
    minutes = _minutes(data["resolution"], "resolution")
    if given is not None and given != minutes:
        raise InvalidMarketError(
            f"resolution {data['resolution']} ({minutes} minutes) and interval_minutes {given} disagree; give one",
            field="resolution",
            rule="disagree",
        )
    return minutes


def series_values(
    value: Any,
    *,
    grid: ScenarioGrid,
    horizon: int | None,
    agent: str | None,
    field: str,
    kind: Literal["energy", "temperature", "price"] = "energy",
) -> Any:
    """A series object's values per interval from the grid's start (kWh, °C, or currency/kWh for
    a price); anything else as is."""
    if not isinstance(value, dict):
        return value
    prefix = f"agent '{agent}': " if agent is not None else ""
    who = f"{prefix}{field}"
    temperature = kind == "temperature"
    unknown = sorted(set(value) - SERIES_KEYS)
    if unknown:
        raise InvalidMarketError(
            f"{prefix}{field}.{unknown[0]} is not a series field (a series has start, values, unit, resolution)",
            agent=agent,
            field=f"{field}.{unknown[0]}",
            rule="unknown_field",
        )
    if "start" not in value:
        raise InvalidMarketError(
            f"{who}: a series needs its start (ISO 8601 with offset)",
            agent=agent,
            field=f"{field}.start",
            rule="required",
        )
    start = _aware(value["start"], f"{field}.start", agent=agent)
    if grid.start is None:
        raise InvalidMarketError(
            f"{who}: a series needs the scenario's start (the grid's origin, ISO 8601 with offset)",
            agent=agent,
            field="start",
            rule="required",
        )
    if value.get("resolution") is not None:
        minutes = _minutes(value["resolution"], f"{field}.resolution", agent=agent)
        if minutes != grid.interval_minutes:
            raise InvalidMarketError(
                f"{who}.resolution = {value['resolution']} is not the scenario's {grid.resolution}",
                agent=agent,
                field=f"{field}.resolution",
                rule="resolution",
            )
    unit = value.get("unit", {"temperature": "°C", "energy": "kWh", "price": "/kWh"}[kind])
    per: re.Match[str] | None = None
    if kind == "price":
        per = _PRICE_UNIT.fullmatch(unit) if isinstance(unit, str) else None
        if per is None:
            raise InvalidMarketError(
                f"{who}.unit must be a currency per energy unit such as EUR/kWh, EUR/MWh or /kWh, got {unit!r}",
                agent=agent,
                field=f"{field}.unit",
                rule="unit",
            )
    else:
        units = sorted(TEMPERATURE_UNITS) if temperature else list(ENERGY_UNITS)
        if unit not in units:
            raise InvalidMarketError(
                f"{who}.unit must be one of {', '.join(units)}, got {unit!r}",
                agent=agent,
                field=f"{field}.unit",
                rule="unit",
            )
    values = value.get("values")
    if (
        not isinstance(values, list)
        or not values
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values)
    ):
        raise InvalidMarketError(
            f"{who}.values must be a non-empty list of numbers", agent=agent, field=f"{field}.values", rule="numeric"
        )
    step = timedelta(minutes=grid.interval_minutes)
    offset = start - grid.start
    if offset % step:
        raise InvalidMarketError(
            f"{who}.start = {value['start']} is not on the scenario's grid ({grid.resolution} from "
            f"{grid.start.isoformat()})",
            agent=agent,
            field=f"{field}.start",
            rule="off_grid",
        )
    first = offset // step  # the series' first interval on the grid
    if first < 0:
        raise InvalidMarketError(
            f"{who}.start = {value['start']} is before the scenario's start {grid.start.isoformat()}",
            agent=agent,
            field=f"{field}.start",
            rule="before_start",
        )
    needed = 1 if horizon is None else horizon
    missing = 0 if first > 0 else (len(values) if len(values) < needed else None)
    if missing is not None:
        when = (grid.start + missing * step).isoformat()
        where = f"{field}.start" if first > 0 else f"{field}.values"
        raise InvalidMarketError(
            f"{prefix}{where}: no value for interval {missing} ({when}); the series covers intervals "
            f"{first} to {first + len(values) - 1} and the horizon needs 0 to {needed - 1}",
            agent=agent,
            field=where,
            rule="missing",
        )
    kept = values if horizon is None else values[:horizon]
    if temperature:
        return [float(v) for v in kept]
    if per is not None:  # a price: currency per kWh
        return [float(v) * PRICE_UNITS[per.group(1)] for v in kept]
    scale, power = ENERGY_UNITS[unit]
    factor = scale * grid.interval_minutes / 60.0 if power else scale
    return [float(v) * factor for v in kept]


__all__ = [
    "ENERGY_UNITS",
    "PRICE_UNITS",
    "SERIES_KEYS",
    "TEMPERATURE_UNITS",
    "ScenarioGrid",
    "grid_minutes",
    "scenario_grid",
    "series_values",
]
