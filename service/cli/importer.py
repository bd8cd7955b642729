"""``microclear import``: a scenario file becomes a community of a running service, over HTTP.

Standard library only (``urllib.request``): the command is a client of the public API and
needs neither the database nor the service's settings.  The file is checked in full by the
solver first (``solver.market_from_dict``), so an invalid file creates nothing; then

1. ``POST /communities`` (admin): name, horizon, λ†, resolution, start, time zone, and a grid
   connection when the file has one (its currency from a price series' unit, else EUR);
2. the grid connection's prices as series from the file's start (``PUT …/grid/series/import_price``,
   ``…/export_price``, in currency/kWh) and its finite limits (kWh per interval; an unlimited
   interval is one no upload covers);
3. for each agent ``POST /communities/{id}/agents`` (matrices, or a building with its ambient
   temperature), then ``PUT …/agents/{aid}/forecast``: its supply a_i(t) as a kWh series from
   the file's start (a building's PV excess; zeros when the file gives none), and a building's
   ambient temperatures as a °C series from the file's start (``PUT …/ambient``).

A refusal stops the import: :class:`ImportFailedError` says what the service answered and,
once the community exists, its id and the agents already registered.
"""

from __future__ import annotations

import json
import math
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass
from datetime import timedelta
from typing import Any

import solver

#: seconds to wait for one HTTP answer
TIMEOUT = 30.0
#: a 429 is retried this many times, after the service's Retry-After (at most RETRY_CAP seconds)
RETRIES = 3
RETRY_CAP = 5.0
#: the service's agent fields (solver.Agent's x_ref and offset are not registrable)
MATRIX_KEYS = ("A", "B", "H", "R", "x0", "q", "Q")


class ImportFailedError(Exception):
    """The import stopped; ``str(error)`` is one line for the user."""


@dataclass(frozen=True)
class ImportedAgent:
    """An agent registered by the import; ``token`` is its bearer token (shown only once)."""

    name: str
    id: int
    token: str


@dataclass(frozen=True)
class ImportedCommunity:
    """The community created; ``enrollment_key`` lets buildings register themselves (shown only once)."""

    id: int
    name: str
    enrollment_key: str
    agents: tuple[ImportedAgent, ...]

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "agents": [asdict(a) for a in self.agents]}


def community_body(data: dict[str, Any], name: str) -> dict[str, Any]:
    """The ``POST /communities`` body of a (valid) scenario; refuses what the service cannot hold."""
    grid = solver.scenario_grid(data)
    if grid.start is None:
        raise ImportFailedError(
            'the scenario has no "start": add the grid\'s origin, e.g. "start": "2026-06-01T00:00:00+02:00"'
        )
    if data["horizon"] == "infinite":
        raise ImportFailedError("a community clears a finite horizon: the scenario's horizon is infinite")
    threshold = data.get("price_threshold", data.get("price_cap"))
    if threshold is None:
        raise ImportFailedError('a community needs λ†: add "price_threshold" to the scenario')
    if data.get("terminal_price") is not None:
        raise ImportFailedError(
            'a community takes λ̄ from its previous run, not a fixed "terminal_price": remove it (the community '
            "then ends each window in its cost-to-go at that λ̄) or clear the file with `microclear clear`"
        )
    body: dict[str, Any] = {
        "name": name,
        "horizon": data["horizon"],
        "price_threshold": threshold,
        "resolution": grid.resolution,
        "start": data["start"],
        "terminal": "stage",  # the file's own window: φ_i = Q_i, as `microclear clear` solves it
    }
    if grid.timezone is not None:
        body["timezone"] = grid.timezone
    if data.get("grid") is not None:
        body["grid"] = {"import_price": None, "export_price": None, "import_limit_kwh": None, "export_limit_kwh": None}
        body["currency"] = _currency(data["grid"])
    return body


def _currency(grid: dict[str, Any]) -> str:
    """The currency a file's grid prices are in: the code of a price series' unit (USD/kWh), else EUR."""
    for name in ("import_price", "export_price"):
        value = grid.get(name)
        unit = value.get("unit") if isinstance(value, dict) else None
        if isinstance(unit, str):
            code = unit.split("/", 1)[0]
            if len(code) == 3 and code.isalpha():
                return code
    return "EUR"


def grid_uploads(data: dict[str, Any], *, currency: str) -> list[tuple[str, dict[str, Any]]]:
    """The ``PUT …/grid/series/{quantity}`` bodies of a (valid) file's grid connection: both prices
    over the horizon (currency/kWh), each limit over the horizon where it is finite everywhere, else
    one upload per finite interval (the others stay unlimited: no upload covers them)."""
    connection = solver.market_from_dict(data).grid
    if connection is None:
        return []
    grid = solver.scenario_grid(data)
    origin = grid.start
    assert origin is not None  # community_body checked the start

    def at(t: int) -> str:
        return (origin + timedelta(minutes=grid.interval_minutes * t)).isoformat()

    out: list[tuple[str, dict[str, Any]]] = [
        (name, {"start": at(0), "values": [float(v) for v in values], "unit": f"{currency}/kWh"})
        for name, values in (("import_price", connection.import_price), ("export_price", connection.export_price))
    ]
    limits = (("import_limit_kwh", connection.import_capacity), ("export_limit_kwh", connection.export_capacity))
    for name, limit in limits:
        finite = [t for t, v in enumerate(limit) if math.isfinite(v)]
        if len(finite) == len(limit):
            out.append((name, {"start": at(0), "values": [float(v) for v in limit], "unit": "kWh"}))
        else:
            out += [(name, {"start": at(t), "values": [float(limit[t])], "unit": "kWh"}) for t in finite]
    return out


def agent_bodies(data: dict[str, Any]) -> list[tuple[dict[str, Any], list[float]]]:
    """Each agent's registration body and its supply a_i(t) in kWh per interval from the start.

    ``data`` is a scenario; it is validated (and its series resolved) by the solver here.
    """
    market = solver.market_from_dict(data)
    resolved = solver.resolve_series(data)
    out: list[tuple[dict[str, Any], list[float]]] = []
    for raw, agent in zip(resolved["agents"], market.agents, strict=True):
        supply = [float(v) for v in agent.supply]
        if "building" in raw:
            spec = {
                k: v for k, v in raw["building"].items() if k not in ("interval_minutes", "supply_kwh", "pv_excess_kwh")
            }
            out.append(({"name": agent.name, "building": spec}, supply))
            continue
        extra = sorted(k for k in ("x_ref", "offset") if raw.get(k) is not None)
        if extra:
            raise ImportFailedError(
                f"agent '{agent.name}': the service registers A, B, H, R, x0 and q or Q; "
                f"{', '.join(extra)} cannot be imported (describe it as a building instead)"
            )
        body = {"name": agent.name, **{k: raw[k] for k in MATRIX_KEYS if k in raw}}
        out.append((body, supply))
    return out


class _Client:
    """JSON over HTTP with a bearer token; an error answer becomes one line."""

    def __init__(self, url: str, token: str, timeout: float) -> None:
        if not url.startswith(("http://", "https://")):
            raise ImportFailedError(f"--url must start with http:// or https://, got {url!r}")
        self.base = url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def send(self, method: str, path: str, body: dict[str, Any]) -> dict[str, Any]:
        request = urllib.request.Request(
            self.base + path,
            data=json.dumps(body, allow_nan=False).encode(),
            method=method,
            headers={
                "Authorization": f"Bearer {self.token}",
                "Content-Type": "application/json",
                "Accept": "application/json, application/problem+json",
            },
        )
        for attempt in range(RETRIES + 1):
            try:
                with urllib.request.urlopen(request, timeout=self.timeout) as answer:
                    parsed: dict[str, Any] = json.loads(answer.read())
                    return parsed
            except urllib.error.HTTPError as exc:
                if exc.code == 429 and attempt < RETRIES:
                    time.sleep(_retry_after(exc.headers.get("Retry-After")))
                    continue
                raise ImportFailedError(_problem_line(exc)) from None
            except (urllib.error.URLError, TimeoutError, OSError) as exc:
                reason = getattr(exc, "reason", exc)
                raise ImportFailedError(f"cannot reach {self.base}: {reason}") from None
        raise AssertionError("unreachable")  # pragma: no cover


def _retry_after(header: str | None) -> float:
    try:
        return min(max(float(header or 1), 0.1), RETRY_CAP)
    except ValueError:
        return 1.0


def _problem_line(exc: urllib.error.HTTPError) -> str:
    """``<status> <title>: <detail>`` from an RFC 9457 problem (or whatever the body was)."""
    raw = exc.read()
    try:
        problem = json.loads(raw)
    except ValueError:
        problem = None
    if isinstance(problem, dict):
        title = problem.get("title") or exc.reason
        detail = problem.get("detail") or ""
    else:
        title, detail = exc.reason, raw.decode("utf-8", "replace").strip()
    return " ".join(f"{exc.code} {title}: {detail}".split())


def import_scenario(
    data: dict[str, Any], *, url: str, token: str, name: str, timeout: float = TIMEOUT
) -> ImportedCommunity:
    """Create the scenario's community, agents and forecasts on the service at ``url``.

    ``token`` is the admin token.  Raises :class:`solver.InvalidMarketError` for an invalid
    file (nothing created) and :class:`ImportFailedError` when the service refuses a request.
    """
    agents = agent_bodies(data)  # validates the whole file before anything is created
    community = community_body(data, name)
    tariffs = grid_uploads(data, currency=community.get("currency", "EUR"))
    client = _Client(url, token, timeout)
    created = client.send("POST", "/communities", community)
    cid = int(created["id"])
    for quantity, series in tariffs:
        try:
            client.send("PUT", f"/communities/{cid}/grid/series/{quantity}", series)
        except ImportFailedError as exc:
            raise ImportFailedError(
                f"{exc} (uploading the grid connection's {quantity}; community {cid} was created without agents; "
                "import again with another --name)"
            ) from None
    done: list[ImportedAgent] = []
    series_start, resolution = community["start"], community["resolution"]
    for body, supply in agents:
        step = "registering"
        try:
            a = client.send("POST", f"/communities/{cid}/agents", body)
            step = "uploading the forecast of"
            forecast = {"start": series_start, "resolution": resolution, "values": supply, "unit": "kWh"}
            client.send("PUT", f"/communities/{cid}/agents/{a['id']}/forecast", forecast)
            ambient = body.get("building", {}).get("ambient_c")
            if isinstance(ambient, list):  # the file's temperatures sit at the file's start, not the next window
                step = "uploading the ambient temperatures of"
                series = {"start": series_start, "resolution": resolution, "values": ambient, "unit": "°C"}
                client.send("PUT", f"/communities/{cid}/agents/{a['id']}/ambient", series)
        except ImportFailedError as exc:
            registered = [x.name for x in done] + ([body["name"]] if step != "registering" else [])
            raise ImportFailedError(
                f"{exc} ({step} agent '{body['name']}'; community {cid} was created, agents registered: "
                f"{', '.join(registered) or 'none'}; register the rest to it, or import again with another --name)"
            ) from None
        done.append(ImportedAgent(name=str(a["name"]), id=int(a["id"]), token=str(a["token"])))
    return ImportedCommunity(
        id=cid, name=str(created["name"]), enrollment_key=str(created["enrollment_key"]), agents=tuple(done)
    )
