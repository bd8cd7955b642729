"""Time series in: PV and ambient forecasts, measured states; resolved per interval of a window.

An upload is a series on the community's grid, recorded with the time the service received it
(its belief time, ``recorded_at``).  Uploads may overlap and extend each other; for each
interval of a window the latest upload recorded at or before the clearing's ``as_of`` wins, so
a past clearing can be rebuilt as it was known then (:func:`resolve`).  Units are checked and
converted, never guessed: energy per interval in kWh or Wh, average power in kW or W (times
the interval), temperatures in °C.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Generic, Literal, Protocol, TypeVar

from pydantic import ValidationError

import service.timegrid as timegrid
from service.problems import ProblemError
from service.store.models import Community

PV = "pv_excess_kwh"
AMBIENT = "ambient_c"
#: a building's metered net energy per interval, kWh, > 0 exported (the sign of a trade)
METERED = "metered_kwh"
#: an agent's base load per interval, kWh ≥ 0, taken from its PV: a_i(t) = PV_i(t) − base_i(t)
BASE_LOAD = "base_load_kwh"

#: factor to kWh per interval of an uploaded unit, for an interval of ``hours``
_ENERGY: dict[str, float] = {"kWh": 1.0, "Wh": 1e-3}
_POWER: dict[str, float] = {"kW": 1.0, "W": 1e-3}


#: the physical ranges of what reaches money (issue 31): a building's energy per interval (PV,
#: metered), kWh; a grid connection's limit per interval, kWh; a price, currency/kWh; an ambient
#: temperature, °C.  Far above any real value, and small enough that every amount and every sum of
#: a statement is exact in a 28-digit Decimal (|λ·e| ≤ 10⁹ per row before the solver's own prices)
MAX_BUILDING_KWH = 1e5
MAX_LIMIT_KWH = 1e7
MAX_PRICE = 1e4
MAX_AMBIENT_C = 100.0
#: a measured state component of a matrix agent, its own units
MAX_STATE = 1e9


def require_within(values: Sequence[float], bound: float, *, what: str, unit: str, field: str = "values") -> None:
    """422 naming the first value with |v| > ``bound`` (``what``, in ``unit``) and the bound."""
    k = next((k for k, v in enumerate(values) if not abs(v) <= bound), None)
    if k is not None:
        raise ProblemError(
            422,
            "validation",
            f"{field}[{k}] = {values[k]:g} {unit}: {what} is at most {bound:g} {unit} in magnitude",
            field=f"{field}[{k}]",
            rule="range",
            bound=bound,
        )


def to_kwh(values: Sequence[float], unit: str, resolution: timedelta) -> list[float]:
    """Energy per interval in kWh: kWh and Wh scaled, kW and W (average power) times the interval."""
    hours = resolution.total_seconds() / 3600.0
    if unit in _ENERGY:
        return [v * _ENERGY[unit] for v in values]
    if unit in _POWER:
        return [v * _POWER[unit] * hours for v in values]
    raise ProblemError(422, "validation", f"unit {unit!r} is not kWh, Wh, kW or W", field="unit")


def grid_of(community: Community) -> tuple[datetime, timedelta]:
    """The community's grid: its origin and its interval."""
    return community.start_at, timedelta(minutes=community.interval_minutes)


def check_series(
    community: Community,
    *,
    start: datetime,
    resolution: str | None,
    field: str = "start",
    convertible: bool = False,
) -> tuple[datetime, timedelta]:
    """The series' start in UTC, on the community's grid (else 422), and the series' own interval:
    the community's, or with ``convertible`` a multiple or a divisor of it (:func:`to_grid` puts the
    values on the grid); any other resolution is a 422 naming ``resolution``."""
    origin, step = grid_of(community)
    own = step if resolution is None else timegrid.parse_resolution(resolution)
    fits = own == step or (convertible and (own % step == timedelta(0) or step % own == timedelta(0)))
    if not fits:
        community_step = timegrid.format_resolution(step)
        hint = (
            f"upload at a multiple or a divisor of {community_step}"
            if convertible
            else "upload at the community's resolution"
        )
        raise ProblemError(
            422,
            "validation",
            f"resolution {resolution} is not the community's ({community_step}); {hint}",
            field="resolution",
            rule="resolution",
        )
    try:
        return timegrid.require_on_grid(start, origin, step, field=field), own
    except timegrid.GridError as exc:
        raise ProblemError(422, "off-grid", str(exc), field=field, rule=exc.rule) from None


#: what an uploaded value is, for putting it on another grid: an amount per interval (energy), or
#: a level over it (average power, a temperature)
Kind = Literal["energy", "level"]


def kind_of(unit: str) -> Kind:
    """``energy`` for kWh and Wh (an amount per interval), ``level`` for kW, W and °C."""
    return "energy" if unit in _ENERGY else "level"


def to_grid(
    values: Sequence[float], *, kind: Kind, own: timedelta, step: timedelta
) -> tuple[list[float], dict[str, Any] | None]:
    """``values`` at interval ``own`` as values at the community's ``step``, and the conversion
    (None when ``own`` = ``step``).  Coarser (own = k·step): an amount is split into k equal parts
    (``split``), a level is held for the k intervals (``hold``).  Finer (step = k·own): k
    consecutive amounts are summed (``sum``), levels averaged (``average``); the series must cover
    whole intervals of the grid (a length that is a multiple of k, else 422 naming ``values``)."""
    if own == step:
        return list(values), None
    if own > step:
        k = own // step
        rule = "split" if kind == "energy" else "hold"
        out = [v / k if kind == "energy" else v for v in values for _ in range(k)]
    else:
        k = step // own
        if len(values) % k:
            raise ProblemError(
                422,
                "validation",
                f"{len(values)} values of {timegrid.format_resolution(own)} do not fill whole intervals of the "
                f"community's {timegrid.format_resolution(step)} ({k} per interval): send a multiple of {k}",
                field="values",
                rule="incomplete-interval",
            )
        rule = "sum" if kind == "energy" else "average"
        groups = [values[i : i + k] for i in range(0, len(values), k)]
        out = [math.fsum(g) if kind == "energy" else math.fsum(g) / k for g in groups]
    return out, {"resolution": timegrid.format_resolution(own), "values": len(values), "rule": rule}


def parse_csv(
    raw: bytes, *, quantity: str, step: timedelta, units: Sequence[str] | None = None, own_step: bool = False
) -> dict[str, Any]:
    """A ``text/csv`` upload as the JSON body it stands for: a header ``start,<unit>`` then
    ``<ISO 8601 with offset>,<value>`` rows, one per interval of ``step`` (the community's), in order.
    ``units``: those the header may name (default: °C for ambient temperatures, else energy units).
    With ``own_step`` the rows' interval is the spacing of the first two (``step`` for one row),
    returned as ``resolution`` for :func:`check_series` to judge.

    Returns ``{"start", "values", "unit"}`` (and ``resolution``); 422 ``validation`` naming the row on any error.
    """
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ProblemError(400, "malformed-csv", "the CSV body is not valid UTF-8") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if any(c.strip() for c in r)]
    if len(rows) < 2:
        raise ProblemError(422, "validation", "a CSV series needs a header (start,<unit>) and at least one row")
    header = [c.strip() for c in rows[0]]
    if units is None:
        units = ("°C", "degC") if quantity == AMBIENT else (*_ENERGY, *_POWER)
    if len(header) != 2 or header[0] != "start" or header[1] not in units:
        raise ProblemError(
            422,
            "validation",
            f"the CSV header must be start,<unit> with unit one of {', '.join(units)}; got {','.join(header)}",
            field="header",
        )
    starts: list[datetime] = []
    values: list[float] = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != 2:
            raise ProblemError(422, "validation", f"row {n}: expected start,value, got {len(row)} fields", row=n)
        try:
            ts = datetime.fromisoformat(row[0].strip().replace("Z", "+00:00"))
            value = float(row[1])
        except ValueError:
            raise ProblemError(
                422, "validation", f"row {n}: {row[0]!r} is not an ISO 8601 time or {row[1]!r} not a number", row=n
            ) from None
        if ts.tzinfo is None:
            raise ProblemError(
                422, "validation", f"row {n}: {row[0]} has no offset; give e.g. +02:00 or Z", row=n, rule="naive"
            )
        if not math.isfinite(value):
            raise ProblemError(422, "validation", f"row {n}: the value must be finite", row=n)
        starts.append(ts)
        values.append(value)
    if own_step and len(starts) >= 2 and starts[1] > starts[0]:
        step = starts[1] - starts[0]
    for n, (a, b) in enumerate(itertools.pairwise(starts), start=3):
        if b - a != step:
            raise ProblemError(
                422,
                "validation",
                f"row {n}: {b.isoformat()} does not follow {a.isoformat()} by one interval "
                f"({timegrid.format_resolution(step)})",
                row=n,
            )
    data: dict[str, Any] = {"start": starts[0].isoformat(), "values": values, "unit": header[1]}
    if own_step:
        data["resolution"] = timegrid.format_resolution(step)
    return data


#: a text cell that starts with one of these is a formula to a spreadsheet (OWASP, "CSV Injection")
FORMULA_STARTS = ("=", "+", "-", "@")


def spreadsheet_text(value: str) -> str:
    """A text cell of a CSV answer (a name a member chose) as a spreadsheet shows it, never runs
    it: one that starts like a formula gets a leading ``'`` (numbers are written as they are)."""
    return "'" + value if value.startswith(FORMULA_STARTS) else value


def csv_text(header: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    """Rows as ``text/csv`` (the service's CSV answers: the price curve, statements)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return out.getvalue()


def validation_problem(exc: ValidationError) -> ProblemError:
    """A body that does not validate, as the 422 every route answers."""
    first = exc.errors(include_url=False)[0]
    where = ".".join(str(x) for x in first["loc"]) or "body"
    return ProblemError(422, "validation", f"{where}: {first['msg']}", field=where)


class Upload(Protocol):
    """An uploaded series (a forecast, a metered series, a tariff): where it starts, its values and
    when it was recorded."""

    @property
    def id(self) -> int: ...
    @property
    def version(self) -> int: ...
    @property
    def start_at(self) -> datetime: ...
    @property
    def recorded_at(self) -> datetime: ...
    @property
    def values(self) -> list[Any]: ...


U = TypeVar("U", bound=Upload)


@dataclass(frozen=True)
class Resolved(Generic[U]):
    """A quantity over a window: ``values[k]`` for interval k (None where nothing covers it) and
    the uploads that contributed."""

    values: list[float | None]
    uploads: list[U]

    @property
    def first_missing(self) -> int | None:
        return next((k for k, v in enumerate(self.values) if v is None), None)


def hold_last(values: list[float | None], *, lead: int) -> tuple[list[float | None], list[int]]:
    """The window's values (those after the first ``lead`` look-back intervals) with each gap
    filled by the last value before it, and the window's intervals that were filled."""
    out, filled, last = [], [], None
    for k, v in enumerate(values):
        if v is None and last is not None:
            v = last
            if k >= lead:
                filled.append(k - lead)
        out.append(v)
        last = v if v is not None else last
    return out[lead:], filled


def resolve(uploads: Sequence[U], *, start: datetime, intervals: int, step: timedelta) -> Resolved[U]:
    """Each interval of the window [start, start + intervals·step): the value of the latest
    upload (by ``recorded_at``, then version) that covers it.  ``uploads`` are those recorded by
    the clearing's ``as_of`` (the caller filters)."""
    values: list[float | None] = [None] * intervals
    owner: list[U | None] = [None] * intervals
    for f in sorted(uploads, key=lambda u: (u.recorded_at, u.version)):
        given = f.values
        first = int((f.start_at - start) / step)  # may be negative: the upload starts earlier
        lo, hi = max(first, 0), min(first + len(given), intervals)
        if lo < hi:  # a later upload overwrites what it covers
            values[lo:hi] = [float(v) for v in given[lo - first : hi - first]]
            owner[lo:hi] = [f] * (hi - lo)
    won = set(map(id, owner))  # the uploads that still own an interval
    winners = {id(f): f for f in uploads if id(f) in won}
    return Resolved(values, sorted(winners.values(), key=lambda u: u.version))


__all__ = [
    "AMBIENT",
    "METERED",
    "PV",
    "Resolved",
    "Upload",
    "check_series",
    "csv_text",
    "grid_of",
    "kind_of",
    "parse_csv",
    "resolve",
    "to_grid",
    "to_kwh",
    "validation_problem",
]
