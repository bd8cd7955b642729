"""``microclear import``: a scenario file into a running ``microclear serve``, then cleared over HTTP
(through the Python client) to the prices the solver gives the file."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from microclear_client.models import RunRead

from .server import ROOT, THREAD_SOLVES, Server, microclear, running_server, service_env

ADMIN = "import-admin-token"
PAPER: dict[str, Any] = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))
BERLIN = "2026-10-25T00:00:00+02:00"


@pytest.fixture(scope="session")  # once per pytest-xdist worker, however its tests interleave (test_fuzz.py)
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    workdir = tmp_path_factory.mktemp("import")
    with running_server(workdir / "microclear.sqlite3", admin_token=ADMIN, cwd=workdir, **THREAD_SOLVES) as s:
        yield s


def _env(tmp_path: Path) -> dict[str, str]:
    return service_env(tmp_path / "not-used.sqlite3", None)  # import talks HTTP only


def _import(server: Server, path: Path, *args: str, token: str = ADMIN) -> Any:
    return microclear(
        "import", str(path), "--url", server.base_url, "--token", token, *args, env=_env(path.parent), cwd=path.parent
    )


def _write(tmp_path: Path, data: dict[str, Any], name: str = "scenario.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def _clear(server: Server, community_id: int) -> RunRead:
    """Clear the file's window: from the community's start (in the past: the default window is the next one)."""
    with server.api(ADMIN) as c:
        return c.clear(community_id, start=c.get_community(community_id).start)


def test_import_the_paper_file_clears_to_the_solver_prices(server: Server, tmp_path: Path) -> None:
    path = _write(tmp_path, {**PAPER, "start": "2026-06-01T00:00:00+02:00"}, "paper_finite.json")
    done = _import(server, path, "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["name"] == "paper_finite" and out["enrollment_key"]
    assert [a["name"] for a in out["agents"]] == ["b1", "b2", "b3"] and all(a["token"] for a in out["agents"])
    run = _clear(server, out["id"])
    assert run.prices is not None and run.intervals is not None
    expected = solver.clear(solver.load_market(path))
    np.testing.assert_allclose(run.prices, expected.prices, rtol=0, atol=1e-9)
    assert run.intervals[0].start.isoformat() == "2026-05-31T22:00:00+00:00"  # the file's start, in UTC


def test_import_a_timestamped_building_file_in_watts_on_a_berlin_grid(server: Server, tmp_path: Path) -> None:
    building = {
        "thermal_resistance_c_per_kw": 3.0,
        "thermal_capacitance_kwh_per_c": 12.0,
        "cop": 3.5,
        "setpoint_c": 23.0,
        "ambient_c": {"start": BERLIN, "values": [30.0, 31.0, 33.0, 35.0, 36.0, 35.0, 33.0, 31.0], "unit": "°C"},
        "supply_kwh": {"start": BERLIN, "values": [800.0] * 8, "unit": "W"},  # 0.2 kWh per quarter-hour
        "comfort_weight": 0.1,
        "effort_weight": 0.05,
    }
    b1 = {**PAPER["agents"][0], "supply": {"start": "2026-10-24T22:00:00Z", "values": [200.0] * 10, "unit": "Wh"}}
    data = {
        "name": "berlin-block",
        "horizon": 8,
        "price_threshold": 20.0,
        "start": BERLIN,
        "resolution": "PT15M",
        "timezone": "Europe/Berlin",
        "agents": [{"name": "h1", "building": building}, b1],
    }
    path = _write(tmp_path, data)
    done = _import(server, path)
    assert done.returncode == 0, done.stderr
    assert "community 'berlin-block'" in done.stdout and "agent h1: id" in done.stdout
    cid = int(done.stdout.split("id ", 1)[1].split()[0])
    with server.api(ADMIN) as c:
        community = c.get_community(cid)
    assert (community.resolution, community.timezone, community.horizon) == ("PT15M", "Europe/Berlin", 8)
    run = _clear(server, cid)
    assert run.prices is not None
    np.testing.assert_allclose(run.prices, solver.clear(solver.load_market(path)).prices, rtol=0, atol=1e-9)


def test_import_refusals_are_one_line_without_a_traceback(server: Server, tmp_path: Path) -> None:
    path = _write(tmp_path, {**PAPER, "start": "2026-06-01T00:00:00Z"})
    wrong = _import(server, path, token="wrong")
    assert wrong.returncode == 1 and wrong.stdout == ""
    assert wrong.stderr.startswith("microclear: error: 401 ") and wrong.stderr.count("\n") == 1, wrong.stderr
    assert "Traceback" not in wrong.stderr

    no_start = _import(server, _write(tmp_path, PAPER, "no_start.json"))
    assert no_start.returncode == 1 and no_start.stderr.count("\n") == 1 and '"start"' in no_start.stderr

    long_name = "b" * 201  # the solver takes it, the service's names stop at 200 characters
    third = {**PAPER, "start": "2026-06-01T00:00:00Z", "name": "half"}
    third["agents"] = [*PAPER["agents"][:2], {**PAPER["agents"][2], "name": long_name}]
    half = _import(server, _write(tmp_path, third, "half.json"))
    assert half.returncode == 1 and half.stderr.count("\n") == 1, half.stderr
    assert half.stderr.startswith("microclear: error: 422 ") and f"agent '{long_name}'" in half.stderr
    assert "community" in half.stderr and "was created, agents registered: b1, b2" in half.stderr


def test_import_a_file_with_a_grid_connection_carries_its_tariff_and_limits(server: Server, tmp_path: Path) -> None:
    """examples/microgrid_grid.json (a USD time-of-use import tariff as a series, a flat feed-in
    price, a 15 kWh/h feeder) becomes a USD community with that grid connection, and clears to the
    solver's prices and grid exchange for the file."""
    data = json.loads((ROOT / "examples" / "microgrid_grid.json").read_text(encoding="utf-8"))
    path = _write(tmp_path, data, "microgrid_grid.json")
    done = _import(server, path, "--json")
    assert done.returncode == 0, done.stderr
    cid = json.loads(done.stdout)["id"]
    with server.api(ADMIN) as c:
        community = c.get_community(cid)
        tariffs = {q: c.list_tariffs(cid, q) for q in ("import_price", "import_limit_kwh")}
    assert community.currency == "USD" and community.grid is not None and community.grid.import_price is None
    expected = solver.clear(solver.load_market(path))
    assert expected.grid is not None
    assert tariffs["import_price"][0].values == expected.grid.import_price.tolist()
    assert tariffs["import_limit_kwh"][0].values == [15.0] * data["horizon"]
    run = _clear(server, cid)
    assert run.prices is not None and run.intervals is not None
    assert run.settlement is not None and run.settlement.grid is not None
    np.testing.assert_allclose(run.prices, expected.prices, rtol=1e-9, atol=1e-9)
    imports: list[float] = []
    for iv in run.intervals:  # every interval of a run with a grid carries its import
        assert iv.import_kwh is not None, iv
        imports.append(iv.import_kwh)
    np.testing.assert_allclose(imports, expected.grid.import_energy, rtol=1e-7, atol=1e-7)
    assert run.settlement.grid.merchandising_surplus == pytest.approx(
        expected.grid.total_merchandising_surplus, rel=1e-7, abs=1e-9
    )


def test_import_grid_uploads_leave_unlimited_intervals_uncovered() -> None:
    """A limit finite at some intervals only becomes one-interval uploads there (no upload: unlimited)."""
    from service.cli.importer import community_body, grid_uploads

    grid = {"import_price": [0.3, 0.3, 0.3], "export_price": 0.05, "export_limit": [2.0, None, 0.0]}
    data = {**PAPER, "horizon": 3, "start": BERLIN, "grid": grid}
    data["agents"] = [{**a, "supply": a["supply"][:3]} for a in PAPER["agents"]]
    assert community_body(data, "g")["currency"] == "EUR"  # no price series names a currency
    uploads = grid_uploads(data, currency="EUR")
    assert uploads == [
        ("import_price", {"start": BERLIN, "values": [0.3, 0.3, 0.3], "unit": "EUR/kWh"}),
        ("export_price", {"start": BERLIN, "values": [0.05, 0.05, 0.05], "unit": "EUR/kWh"}),
        ("export_limit_kwh", {"start": BERLIN, "values": [2.0], "unit": "kWh"}),
        ("export_limit_kwh", {"start": "2026-10-25T02:00:00+02:00", "values": [0.0], "unit": "kWh"}),
    ]


def test_import_keeps_the_files_own_window_end_and_refuses_a_fixed_terminal_price() -> None:
    """A scenario is solved with φ_i = Q_i (no terminal_price): its community says terminal stage,
    so the service clears it to the file's prices whatever a new community's default; a file with a
    fixed λ̄ has no community equivalent (a community takes λ̄ from its previous run) and is refused."""
    from service.cli.importer import ImportFailedError, community_body

    data = {**PAPER, "start": BERLIN}
    assert community_body(data, "p")["terminal"] == "stage"
    with pytest.raises(ImportFailedError, match="terminal_price"):
        community_body({**data, "terminal_price": 2.0}, "p")
