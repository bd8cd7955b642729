"""Scenario files: a JSON description of a market, read and validated into a Market.

Shape (more optional keys are allowed and ignored only where listed)::

    {"horizon": 6 | "infinite", "price_threshold": 20.0,
     "start": "2026-10-25T00:00:00+02:00"?, "resolution": "PT15M"? | "interval_minutes": 15?,
     "timezone": "Europe/Berlin"?,
     "agents": [{"name": "b1", "A": [[...]], "B": [[...]], "H": [[...]], "R": [[...]],
                 "q": 0.024 | "Q": [[...]], "x0": [...], "supply_kwh": [a(0), ..., a(N-1)] | SERIES,
                 "x_ref": [...]?, "offset": [...]?}
                | {"name": "h1", "building": {...}}]}   (see solver.microgrid.BUILDING_KEYS)

The time grid: interval t starts at ``start`` + t·``resolution`` (ISO 8601 with its UTC offset;
the resolution in whole minutes dividing a day, ``interval_minutes`` its alias, default 60; both
given must agree), counted in absolute time so a DST change never moves it; ``timezone``
(IANA) is where its times are shown.  A building without its own ``interval_minutes`` takes
the grid's.

An agent's PV forecast a_i(t) is ``supply_kwh``, the name the HTTP API and the CLI's JSON use;
``supply``, its name before 0.3, is still read (every scenario file written so far has it), never
both.  With a ``start``, an agent's ``supply_kwh`` and a building's ``ambient_c`` / ``supply_kwh`` may
be a SERIES ``{"start": ..., "values": [...], "unit": "kWh" | "Wh" | "kW" | "W",
"resolution": ...?}`` (ambient: unit ``"°C"``): it starts at the scenario's start and covers
the horizon (values after it are ignored); energy per interval, or average power converted
with the interval (kWh = kW × hours).  :func:`resolve_series` gives a file's array twin.

``"terminal_price": λ̄`` (a number ≥ 0, finite horizons) makes every agent's terminal weight its
infinite-horizon cost-to-go at that price, with its linear term for a tracking agent
(:mod:`solver.terminal`); without it, the stage weight Q_i.

A grid connection (docs/grid.md, :class:`solver.GridConnection`)::

    "grid": {"import_price": 0.30, "export_price": [0.08, ...] | SERIES,
             "import_limit": 50.0? | [...] | SERIES | null, "export_limit": ...?}

each field a number (the same at every interval), a list of N numbers or a SERIES (prices
with ``"unit": "EUR/kWh" | "EUR/MWh" | "/kWh"``, converted to currency per kWh; limits in the
energy units above, per interval); an absent or ``null`` limit, or a ``null`` entry, is
unlimited.  Errors name the field (``grid.import_price``) and the rule.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .devices import DEVICE_KINDS, device_from_dict
from .errors import InvalidMarketError, refuse_unknown
from .grid import GridConnection
from .microgrid import building_from_dict, renamed_supply
from .model import Agent, FloatArray, Market
from .scenario_grid import ScenarioGrid, grid_minutes, scenario_grid, series_values

AGENT_KEYS = {
    "name",
    "A",
    "B",
    "H",
    "R",
    "Q",
    "q",
    "x0",
    "supply",
    "supply_kwh",
    "x_ref",
    "offset",
    "building",
    "g",
    "input_cost",
    *("u_min", "u_max", "x_min", "x_max"),
    *DEVICE_KINDS,
}
#: a device's bounds (docs/devices.md); ``null`` in one of them means "no bound" there
BOUND_KEYS = ("u_min", "u_max", "x_min", "x_max")
MARKET_KEYS = {
    "horizon",
    "price_threshold",
    "price_cap",
    "agents",
    "description",
    "name",
    "title",
    "notes",
    "interval_minutes",
    "resolution",
    "start",
    "timezone",
    "grid",
    "terminal_price",
}
#: the fields of a scenario's grid connection (solver.GridConnection)
GRID_KEYS = ("import_price", "export_price", "import_limit", "export_limit")


def _horizon(data: dict[str, Any]) -> int | None:
    if "horizon" not in data:
        raise InvalidMarketError("missing field horizon", field="horizon", rule="required")
    horizon = data["horizon"]
    if horizon == "infinite":
        return None
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise InvalidMarketError(
            f'horizon must be a positive integer or "infinite", got {horizon!r}', field="horizon", rule="range"
        )
    return horizon


def _check_top(data: Any) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise InvalidMarketError("a scenario must be a JSON object", field="scenario", rule="type")
    refuse_unknown(data, MARKET_KEYS, what="scenario field")
    agents = data.get("agents")
    if not isinstance(agents, list) or not agents:
        raise InvalidMarketError("agents must be a non-empty list", field="agents", rule="required")
    return data


def _connection_values(value: Any, *, name: str, horizon: int, grid: ScenarioGrid) -> list[float | None]:
    """One field of the grid connection as N values: a number (constant), a list of N numbers
    or a series; a limit may be ``null`` (unlimited), also per entry."""
    field = f"grid.{name}"
    limit = name.endswith("_limit")
    if value is None:
        if limit:
            return [None] * horizon
        raise InvalidMarketError(f"missing field {field}", field=field, rule="required")
    if isinstance(value, dict):
        value = series_values(
            value, grid=grid, horizon=horizon, agent=None, field=field, kind="energy" if limit else "price"
        )
    if isinstance(value, bool) or not isinstance(value, (int, float, list)):
        raise InvalidMarketError(
            f"{field} must be a number, a list of {horizon} numbers or a series, got {value!r}",
            field=field,
            rule="type",
        )
    if not isinstance(value, list):
        return [float(value)] * horizon
    if len(value) != horizon:
        raise InvalidMarketError(
            f"{field} must have N = {horizon} values (one per interval), got {len(value)}", field=field, rule="length"
        )
    allowed = (int, float, type(None)) if limit else (int, float)
    for t, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, allowed):
            what = "a number or null (unlimited)" if limit else "a number"
            raise InvalidMarketError(f"{field}[{t}] must be {what}, got {v!r}", field=field, rule="numeric")
    return [None if v is None else float(v) for v in value]


def _resolve_connection(data: dict[str, Any], horizon: int | None, grid: ScenarioGrid) -> dict[str, Any] | None:
    """The scenario's ``grid`` connection with every field as N values (``None`` = unlimited), or None."""
    raw = data.get("grid")
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise InvalidMarketError("grid must be an object with import_price and export_price", field="grid", rule="type")
    unknown = sorted(set(raw) - set(GRID_KEYS))
    if unknown:
        raise InvalidMarketError(
            f"grid.{unknown[0]} is not a grid connection field (it has {', '.join(GRID_KEYS)})",
            field=f"grid.{unknown[0]}",
            rule="unknown_field",
        )
    if horizon is None:
        raise InvalidMarketError(
            "a grid connection needs a finite horizon (its prices are given per interval)",
            field="grid",
            rule="finite_horizon",
        )
    for key in ("import_price", "export_price"):
        if key not in raw:
            raise InvalidMarketError(f"missing field grid.{key}", field=f"grid.{key}", rule="required")
    return {key: _connection_values(raw.get(key), name=key, horizon=horizon, grid=grid) for key in GRID_KEYS}


def connection_from_dict(resolved: dict[str, Any]) -> GridConnection:
    """The GridConnection of a resolved ``grid`` (:func:`resolve_series`): ``None`` limits are ∞."""

    def limit(values: list[float | None]) -> FloatArray | None:
        if all(v is None for v in values):
            return None
        return np.array([math.inf if v is None else v for v in values], dtype=np.float64)

    def price(values: list[float | None]) -> FloatArray:
        return np.array(values, dtype=np.float64)

    return GridConnection(
        import_price=price(resolved["import_price"]),
        export_price=price(resolved["export_price"]),
        import_limit=limit(resolved["import_limit"]),
        export_limit=limit(resolved["export_limit"]),
    )


def resolve_series(data: Any) -> dict[str, Any]:
    """The scenario's array twin: every series object replaced by its values per interval of
    the horizon from the scenario's start (kWh per interval; ambient in °C), and each building
    without its own ``interval_minutes`` given the grid's when the file states one.

    The input is not modified; a file without series comes back equal to itself (the building
    interval aside).  A ``grid`` connection comes back with each of its four fields as N values
    (a constant repeated, a series resolved, ``None`` for unlimited; prices in currency/kWh,
    limits in kWh per interval).  Errors name the agent and the field (``agents[0].supply.start``,
    ``grid.import_price``).
    """
    data = _check_top(data)
    horizon = _horizon(data)
    grid = scenario_grid(data)
    stated = grid_minutes(data)
    out = dict(data)
    agents: list[Any] = []
    for i, a in enumerate(data["agents"]):
        if not isinstance(a, dict):
            agents.append(a)
            continue
        name = a.get("name", f"agent{i}")
        name = name if isinstance(name, str) else f"agent{i}"
        a = dict(a)
        if "supply_kwh" in a:  # the API's name; ``supply`` (older files) is the key inside
            if "supply" in a:
                raise InvalidMarketError(
                    f"agent '{name}': give supply_kwh only (supply is its old name, still read from older files)",
                    agent=name,
                    field="supply",
                    rule="unknown_field",
                )
            a["supply"] = a.pop("supply_kwh")
        if "supply" in a:
            a["supply"] = series_values(
                a["supply"], grid=grid, horizon=horizon, agent=name, field=f"agents[{i}].supply"
            )
        b = a.get("building")
        if isinstance(b, dict):
            b = renamed_supply(dict(b), agent=name)
            field = f"agents[{i}].building"
            kinds: tuple[tuple[str, Literal["temperature", "energy"]], ...] = (
                ("ambient_c", "temperature"),
                ("supply_kwh", "energy"),
            )
            for key, kind in kinds:
                if key in b:
                    b[key] = series_values(
                        b[key], grid=grid, horizon=horizon, agent=name, field=f"{field}.{key}", kind=kind
                    )
            own = b.get("interval_minutes")
            if stated is not None and own is None:
                b["interval_minutes"] = stated
            elif stated is not None and own != stated:
                raise InvalidMarketError(
                    f"agent '{name}': {field}.interval_minutes = {own!r} is not the scenario's interval ({stated})",
                    agent=name,
                    field=f"{field}.interval_minutes",
                    rule="resolution",
                )
            a["building"] = b
        agents.append(a)
    out["agents"] = agents
    connection = _resolve_connection(data, horizon, grid)
    if connection is not None:
        out["grid"] = connection
    return out


def agent_from_dict(data: Any, index: int, *, horizon: int | None = None) -> Agent:
    """An Agent from its scenario dictionary; errors name the agent and the field.  A device object
    (``"battery"``, ``"ev_session"``, ``"heat_pump"``: :func:`solver.devices.device_from_dict`) needs the
    market's finite ``horizon``."""
    if not isinstance(data, dict):
        raise InvalidMarketError(f"agents[{index}] must be an object", field=f"agents[{index}]", rule="type")
    name = data.get("name", f"agent{index}")
    if not isinstance(name, str) or not name.strip():
        raise InvalidMarketError(
            f"agents[{index}].name must be a non-empty string", field=f"agents[{index}].name", rule="required"
        )
    refuse_unknown(data, AGENT_KEYS, what="field", agent=name)
    kinds = [kind for kind in DEVICE_KINDS if kind in data]
    if kinds:
        extra = sorted(set(data) - {"name", kinds[0]})
        if extra:
            raise InvalidMarketError(
                f"agent '{name}': a {kinds[0]} agent takes only name and {kinds[0]}, not {', '.join(extra)}",
                agent=name,
                field=extra[0],
                rule="unknown_field",
            )
        if horizon is None:
            raise InvalidMarketError(
                f"agent '{name}': a {kinds[0]} needs a finite horizon",
                agent=name,
                field="horizon",
                rule="finite_horizon",
            )
        return device_from_dict(kinds[0], name, data[kinds[0]], horizon=horizon)
    if "building" in data:
        extra = sorted(set(data) - {"name", "building"})
        if extra:
            raise InvalidMarketError(
                f"agent '{name}': a building agent takes only name and building, not {', '.join(extra)}",
                agent=name,
                field=extra[0],
                rule="unknown_field",
            )
        return building_from_dict(name, data["building"])
    has_q, has_Q = "q" in data, "Q" in data
    if has_q == has_Q:
        raise InvalidMarketError(
            f"agent '{name}': give exactly one of q (Q = q·I) or Q (a d×d matrix)",
            agent=name,
            field="q",
            rule="required",
        )
    for key in ("A", "B", "H", "R", "x0", "supply"):
        if key not in data:
            raise InvalidMarketError(f"agent '{name}': missing field {key}", agent=name, field=key, rule="required")
    Q = data["q"] if has_q else data["Q"]
    if has_q and (isinstance(Q, bool) or not isinstance(Q, (int, float))):
        raise InvalidMarketError(f"agent '{name}': q must be a number", agent=name, field="q", rule="numeric")
    return Agent(
        name=name,
        A=data["A"],
        B=data["B"],
        H=data["H"],
        R=data["R"],
        Q=Q,
        x0=data["x0"],
        supply=data["supply"],
        x_ref=data.get("x_ref"),
        offset=data.get("offset"),
        g=data.get("g"),
        input_cost=data.get("input_cost"),
        **{key: _bound_value(data.get(key), lower=key.endswith("min")) for key in BOUND_KEYS},
    )


def _bound_value(value: Any, *, lower: bool) -> Any:
    """A bound as written, with each ``null`` the absent bound (−inf for a minimum, +inf for a maximum)."""
    fill = -math.inf if lower else math.inf
    if value is None:
        return None
    if isinstance(value, list):
        return [fill if v is None else _bound_value(v, lower=lower) if isinstance(v, list) else v for v in value]
    return value


def market_from_dict(data: Any) -> Market:
    """A validated Market from a scenario dictionary (series resolved by :func:`resolve_series`)."""
    data = resolve_series(data)
    horizon = _horizon(data)
    agents = data["agents"]
    if "price_cap" in data and "price_threshold" in data:
        raise InvalidMarketError(
            "give price_threshold only (price_cap is its old name, still read from older files)",
            field="price_cap",
            rule="unknown_field",
        )
    key = "price_cap" if "price_cap" in data else "price_threshold"  # λ†; price_cap before 0.2
    cap = data.get(key)
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, (int, float))):
        raise InvalidMarketError(f"{key} must be a number, got {cap!r}", field=key, rule="numeric")
    lam_bar = data.get("terminal_price")
    if lam_bar is not None and (isinstance(lam_bar, bool) or not isinstance(lam_bar, (int, float))):
        raise InvalidMarketError(
            f"terminal_price must be a number, got {lam_bar!r}", field="terminal_price", rule="numeric"
        )
    return Market(
        agents=tuple(agent_from_dict(a, i, horizon=horizon) for i, a in enumerate(agents)),
        horizon=horizon,
        price_threshold=cap,
        grid=None if data.get("grid") is None else connection_from_dict(data["grid"]),
        terminal_price=lam_bar,
    )


def load_market(path: str | Path) -> Market:
    """Read and validate a scenario file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidMarketError(f"scenario file not found: {p}", field="file", rule="not_found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidMarketError(f"cannot read scenario file {p}: {exc}", field="file", rule="unreadable") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise InvalidMarketError(
            f"{p}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}", field="file", rule="json"
        ) from None
    except ValueError as exc:
        raise InvalidMarketError(f"{p}: {exc}", field="file", rule="finite") from None
    return market_from_dict(data)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number (NaN and Infinity are not allowed)")


__all__ = [
    "AGENT_KEYS",
    "BOUND_KEYS",
    "GRID_KEYS",
    "MARKET_KEYS",
    "ScenarioGrid",
    "agent_from_dict",
    "connection_from_dict",
    "load_market",
    "market_from_dict",
    "resolve_series",
    "scenario_grid",
]
