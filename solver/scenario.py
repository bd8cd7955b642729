"""Scenario files: a JSON description of a market, read and validated into a Market.

Shape (more optional keys are allowed and ignored only where listed)::

    {"horizon": 6 | "infinite", "price_threshold": 20.0,
     "agents": [{"name": "b1", "A": [[...]], "B": [[...]], "H": [[...]], "R": [[...]],
                 "q": 0.024 | "Q": [[...]], "x0": [...], "supply": [a(0), ..., a(N-1)],
                 "x_ref": [...]?, "offset": [...]?}
                | {"name": "h1", "building": {...}}]}   (see solver.microgrid.BUILDING_KEYS)

"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import InvalidMarketError
from .microgrid import building_from_dict
from .model import Agent, Market

AGENT_KEYS = {"name", "A", "B", "H", "R", "Q", "q", "x0", "supply", "x_ref", "offset", "building"}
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
    "start",
}


def agent_from_dict(data: Any, index: int) -> Agent:
    """An Agent from its scenario dictionary; errors name the agent and the field."""
    if not isinstance(data, dict):
        raise InvalidMarketError(f"agents[{index}] must be an object", field=f"agents[{index}]", rule="type")
    name = data.get("name", f"agent{index}")
    if not isinstance(name, str) or not name.strip():
        raise InvalidMarketError(
            f"agents[{index}].name must be a non-empty string", field=f"agents[{index}].name", rule="required"
        )
    unknown = sorted(set(data) - AGENT_KEYS)
    if unknown:
        raise InvalidMarketError(
            f"agent '{name}': unknown field(s) {', '.join(unknown)}", agent=name, field=unknown[0], rule="unknown_field"
        )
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
    )


def market_from_dict(data: Any) -> Market:
    """A validated Market from a scenario dictionary."""
    if not isinstance(data, dict):
        raise InvalidMarketError("a scenario must be a JSON object", field="scenario", rule="type")
    unknown = sorted(set(data) - MARKET_KEYS)
    if unknown:
        raise InvalidMarketError(
            f"unknown scenario field(s) {', '.join(unknown)}", field=unknown[0], rule="unknown_field"
        )
    if "horizon" not in data:
        raise InvalidMarketError("missing field horizon", field="horizon", rule="required")
    horizon = data["horizon"]
    if horizon == "infinite":
        horizon = None
    elif isinstance(horizon, bool) or not isinstance(horizon, int):
        raise InvalidMarketError(
            f'horizon must be a positive integer or "infinite", got {horizon!r}', field="horizon", rule="range"
        )
    agents = data.get("agents")
    if not isinstance(agents, list) or not agents:
        raise InvalidMarketError("agents must be a non-empty list", field="agents", rule="required")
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
    return Market(
        agents=tuple(agent_from_dict(a, i) for i, a in enumerate(agents)),
        horizon=horizon,
        price_threshold=cap,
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
