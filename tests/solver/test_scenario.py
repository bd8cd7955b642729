"""Scenario files with a time grid and time-stamped series (``solver/scenario.py``)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from tests.cli import run_cli
from tests.conftest import EXAMPLES

PAPER: dict[str, Any] = json.loads((EXAMPLES / "paper_finite.json").read_text(encoding="utf-8"))
MICROGRID: dict[str, Any] = json.loads((EXAMPLES / "microgrid.json").read_text(encoding="utf-8"))
START = "2026-10-25T00:00:00+02:00"  # Berlin's autumn DST day: 02:00–03:00 happens twice


def timestamped(unit: str = "kWh", factor: float = 1.0, **series: Any) -> dict[str, Any]:
    """The paper's file on a 15-minute grid from START with each supply as a series in ``unit``."""
    data = copy.deepcopy(PAPER)
    data.update(start=START, resolution="PT15M", timezone="Europe/Berlin")
    for a in data["agents"]:
        a["supply"] = {"start": START, "values": [v * factor for v in a["supply"]], "unit": unit, **series}
    return data


def test_scenario_a_timestamped_file_clears_to_the_prices_of_its_array_twin() -> None:
    twin = solver.clear(solver.market_from_dict({**PAPER, "interval_minutes": 15}))
    got = solver.clear(solver.market_from_dict(timestamped()))
    np.testing.assert_allclose(got.prices, twin.prices, rtol=1e-9, atol=1e-12)
    assert solver.resolve_series(timestamped())["agents"][1]["supply"] == PAPER["agents"][1]["supply"]


@pytest.mark.parametrize(("unit", "factor"), [("Wh", 1000.0), ("kW", 4.0), ("W", 4000.0), ("kWh", 1.0)])
def test_scenario_series_units_convert_to_kwh_per_interval(unit: str, factor: float) -> None:
    # on PT15M a kWh per interval is an average of 4 kW
    resolved = solver.resolve_series(timestamped(unit, factor))
    for got, want in zip(resolved["agents"], PAPER["agents"], strict=True):
        np.testing.assert_allclose(got["supply"], want["supply"], rtol=1e-12, atol=1e-15)


def test_scenario_series_longer_than_the_horizon_keeps_the_horizon() -> None:
    data = timestamped()
    data["agents"][0]["supply"]["values"] += [9.0, 9.0]
    assert len(solver.resolve_series(data)["agents"][0]["supply"]) == 6


def test_scenario_grid_reads_start_resolution_and_zone() -> None:
    grid = solver.scenario_grid(timestamped())
    assert (grid.interval_minutes, grid.resolution, grid.timezone) == (15, "PT15M", "Europe/Berlin")
    assert solver.scenario_grid({"interval_minutes": 90}).resolution == "PT1H30M"
    assert solver.scenario_grid(PAPER) == solver.ScenarioGrid(start=None, interval_minutes=60, timezone=None)
    # the grid counts absolute time: over the DST change the local clock reads 02:45 twice
    day = solver.ScenarioGrid(
        start=solver.scenario_grid(timestamped()).start, interval_minutes=15, timezone="Europe/Berlin"
    )
    times = [t.isoformat(timespec="minutes") for t in day.interval_starts(100)]
    assert times[11] == "2026-10-25T02:45+02:00" and times[15] == "2026-10-25T02:45+01:00"
    assert times[-1] == "2026-10-25T23:45+01:00"


def _with(mutate: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
    data = copy.deepcopy(base or timestamped())
    mutate(data)
    return data


def _supply(**change: Any) -> Any:
    return lambda d: d["agents"][1]["supply"].update(change)


BAD = [
    ("naive start", _supply(start="2026-10-25T00:00:00"), "agents[1].supply.start", "naive"),
    ("off-grid start", _supply(start="2026-10-25T00:05:00+02:00"), "agents[1].supply.start", "off_grid"),
    ("starts late", _supply(start="2026-10-25T00:30:00+02:00"), "agents[1].supply.start", "missing"),
    ("starts early", _supply(start="2026-10-24T23:45:00+02:00"), "agents[1].supply.start", "before_start"),
    ("too short", _supply(values=[1.0, 1.0, 1.0]), "agents[1].supply.values", "missing"),
    ("unknown unit", _supply(unit="MWh"), "agents[1].supply.unit", "unit"),
    ("unknown key", _supply(colour="red"), "agents[1].supply.colour", "unknown_field"),
    ("other resolution", _supply(resolution="PT1H"), "agents[1].supply.resolution", "resolution"),
    ("no scenario start", lambda d: d.pop("start"), "start", "required"),
    ("grids disagree", lambda d: d.update(interval_minutes=30), "resolution", "disagree"),
    ("bad resolution", lambda d: d.update(resolution="PT7M"), "resolution", "resolution"),
    ("day resolution", lambda d: d.update(resolution="P1D"), "resolution", "resolution"),
    ("unknown zone", lambda d: d.update(timezone="Mars/Olympus"), "timezone", "timezone"),
    ("naive scenario start", lambda d: d.update(start="2026-10-25T00:00:00"), "start", "naive"),
]


@pytest.mark.parametrize(("case", "mutate", "field", "rule"), BAD, ids=[c[0] for c in BAD])
def test_scenario_bad_series_and_grids_name_the_field_and_rule(case: str, mutate: Any, field: str, rule: str) -> None:
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict(_with(mutate))
    assert (info.value.field, info.value.rule) == (field, rule), str(info.value)
    assert field in str(info.value) or field == "start"
    if field.startswith("agents[1]"):
        assert info.value.agent == "b2" and "agent 'b2'" in str(info.value)


def test_scenario_missing_data_names_the_first_missing_interval() -> None:
    with pytest.raises(solver.InvalidMarketError, match=r"interval 3 \(2026-10-25T00:45:00\+02:00\)"):
        solver.market_from_dict(_with(_supply(values=[1.0, 1.0, 1.0])))
    with pytest.raises(solver.InvalidMarketError, match=r"interval 0 \(2026-10-25T00:00:00\+02:00\)"):
        solver.market_from_dict(_with(_supply(start="2026-10-25T00:15:00+02:00")))


def test_scenario_building_series_equal_their_arrays_and_take_the_grid_interval() -> None:
    arrays = copy.deepcopy(MICROGRID)
    stamped = copy.deepcopy(MICROGRID)
    stamped.pop("interval_minutes")
    stamped.update(resolution="PT1H", timezone="Australia/Sydney")
    for a in stamped["agents"]:
        if "building" in a:
            b = a["building"]
            b.pop("interval_minutes")  # taken from the grid
            b["ambient_c"] = {"start": stamped["start"], "values": b["ambient_c"], "unit": "°C"}
            b["supply_kwh"] = {
                "start": "2026-01-19T13:00:00Z",
                "values": [v * 1000 for v in b["supply_kwh"]],
                "unit": "Wh",
            }
        else:
            a["supply"] = {"start": stamped["start"], "values": a["supply"]}
    got, want = (solver.clear(solver.market_from_dict(d)) for d in (stamped, arrays))
    np.testing.assert_allclose(got.prices, want.prices, rtol=1e-9, atol=1e-12)
    bad = copy.deepcopy(stamped)
    bad["agents"][0]["building"]["interval_minutes"] = 30
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict(bad)
    assert info.value.field == "agents[0].building.interval_minutes"


def test_scenario_every_example_file_still_loads() -> None:
    for path in sorted(EXAMPLES.glob("*.json")):
        solver.load_market(path)


def test_scenario_cli_clear_shows_the_local_time_of_a_timestamped_file(tmp_path: Path) -> None:
    path = tmp_path / "stamped.json"
    data = timestamped("W", 4000.0)
    data["horizon"] = 6
    path.write_text(json.dumps(data), encoding="utf-8")
    proc = run_cli("clear", str(path))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].split()[:2] == ["interval", "time"]
    assert [ln.split()[1] for ln in lines[1:7]] == [f"2026-10-25T00:{m:02d}+02:00" for m in (0, 15, 30, 45)] + [
        "2026-10-25T01:00+02:00",
        "2026-10-25T01:15+02:00",
    ]
    assert lines[7].startswith("max price 19.98")


def with_connection(connection: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
    """The timestamped paper file (6 quarter-hours from START) with a ``grid`` connection."""
    data = timestamped() if base is None else copy.deepcopy(base)
    data["grid"] = connection
    return data


def test_scenario_grid_connection_from_constants_lists_series_and_nulls() -> None:
    data = with_connection(
        {
            "import_price": 0.3,
            "export_price": [0.05, 0.05, 0.1, 0.1, 0.0, -0.02],
            "import_limit": {"start": START, "values": [4.0, 4.0, 8.0, 8.0, 8.0, 8.0], "unit": "kW"},
            "export_limit": [None, 1.0, None, 2.0, None, 0.0],
        }
    )
    resolved = solver.resolve_series(data)["grid"]
    assert resolved["import_price"] == [0.3] * 6
    assert resolved["import_limit"] == [1.0, 1.0, 2.0, 2.0, 2.0, 2.0]  # kW over a quarter-hour
    assert resolved["export_limit"] == [None, 1.0, None, 2.0, None, 0.0]
    json.dumps(resolved, allow_nan=False)  # the array twin stays JSON (None, not inf)
    grid = solver.market_from_dict(data).grid
    assert grid is not None
    np.testing.assert_array_equal(grid.import_price, np.full(6, 0.3))
    np.testing.assert_array_equal(grid.export_capacity, [np.inf, 1.0, np.inf, 2.0, np.inf, 0.0])
    assert grid.unlimited_export is False and grid.has_limits
    # a price series in EUR/MWh is converted to currency per kWh; absent and null limits are unlimited
    series = {"start": START, "values": [300.0] * 5 + [120.0], "unit": "EUR/MWh"}
    grid = solver.market_from_dict(
        with_connection({"import_price": series, "export_price": 0.0, "import_limit": None})
    ).grid
    assert grid is not None and grid.unlimited_import and grid.unlimited_export and not grid.has_limits
    np.testing.assert_allclose(grid.import_price, [0.3] * 5 + [0.12], rtol=1e-15)
    assert "grid" not in solver.resolve_series(timestamped())  # no grid, no key


@pytest.mark.parametrize(
    ("connection", "field", "rule"),
    [
        ({"import_price": 0.3}, "grid.export_price", "required"),
        ({"import_price": 0.3, "export_price": 0.1, "tariff": 1}, "grid.tariff", "unknown_field"),
        ({"import_price": [0.3] * 5, "export_price": 0.1}, "grid.import_price", "length"),
        ({"import_price": "cheap", "export_price": 0.1}, "grid.import_price", "type"),
        ({"import_price": [0.3] * 5 + [None], "export_price": 0.1}, "grid.import_price", "numeric"),
        ({"import_price": 0.3, "export_price": 0.4}, "grid.export_price", "export_above_import"),
        ({"import_price": 0.3, "export_price": 0.1, "import_limit": -1.0}, "grid.import_limit", "negative"),
        ({"import_price": 0.3, "export_price": 0.1, "export_limit": True}, "grid.export_limit", "type"),
        (
            {"import_price": {"start": START, "values": [0.3] * 6, "unit": "kWh"}, "export_price": 0.1},
            "grid.import_price.unit",
            "unit",
        ),
        (
            {"import_price": {"start": START, "values": [0.3] * 4}, "export_price": 0.1},
            "grid.import_price.values",
            "missing",
        ),
        ("cheap", "grid", "type"),
    ],
)
def test_scenario_grid_connection_errors_name_the_field(connection: Any, field: str, rule: str) -> None:
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict(with_connection(connection))
    assert (info.value.field, info.value.rule) == (field, rule), str(info.value)
    assert info.value.agent is None


def test_scenario_grid_connection_needs_a_finite_horizon() -> None:
    data = json.loads((EXAMPLES / "paper_infinite_s1.json").read_text(encoding="utf-8"))
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict(with_connection({"import_price": 0.3, "export_price": 0.1}, data))
    assert (info.value.field, info.value.rule) == ("grid", "finite_horizon")


def test_an_agents_supply_is_read_as_supply_kwh_the_apis_name_or_supply_the_old_one() -> None:
    """One name for the PV forecast a_i(t): ``supply_kwh`` (as the HTTP API and ``clear --json``);
    ``supply`` is still read from older files, and both at once is refused naming the field."""
    renamed = copy.deepcopy(PAPER)
    for a in renamed["agents"]:
        a["supply_kwh"] = a.pop("supply")
    new, old = solver.clear(solver.market_from_dict(renamed)), solver.clear(solver.market_from_dict(PAPER))
    np.testing.assert_array_equal(new.prices, old.prices)
    assert [a.supply.tolist() for a in new.agents] == [a["supply_kwh"] for a in renamed["agents"]]
    both = copy.deepcopy(PAPER)
    both["agents"][1]["supply_kwh"] = both["agents"][1]["supply"]
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict(both)
    assert info.value.agent == "b2" and info.value.field == "supply" and "supply_kwh only" in str(info.value)
