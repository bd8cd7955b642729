"""``microclear simulate``: a rolling operation of a one-day scenario over synthetic days."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.cli import run_cli
from tests.conftest import EXAMPLES

MICROGRID = str(EXAMPLES / "microgrid.json")


def test_cli_simulate_json_stitches_one_committed_price_per_interval(tmp_path: Path) -> None:
    csv_path = tmp_path / "prices.csv"
    proc = run_cli("simulate", MICROGRID, "--days", "2", "--window", "24", "--json", "--csv", str(csv_path))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    prices, first = out["prices"], [run[0] for run in out["window_prices"]]
    assert len(prices) == 48 and out["steps"] == 48 and out["window"] == 24 and out["days"] == 2
    assert all(p >= 0.0 for p in prices)
    assert prices == first  # each stitched price is exactly the first price of its step's clearing
    assert out["solver"]["status"] == ["optimal"] * 48
    assert out["certificate"]["all_certified"] and out["certificate"]["worst_residual"] < 1e-8
    assert out["times"][0] == "2026-01-20T00:00:00+11:00" and out["times"][47] == "2026-01-21T23:00:00+11:00"
    assert max(prices) == out["max_price"] and out["price_threshold"] == 0.3
    h01 = next(a for a in out["agents"] if a["name"] == "h01")
    assert len(h01["states"]) == 49 and len(h01["inputs"]) == 48
    rows = csv_path.read_text().strip().splitlines()
    assert rows[0].startswith("t,start,price_per_kwh") and len(rows) == 49
    assert float(rows[1].split(",")[2]) == prices[0]


def test_cli_simulate_table_and_price_cap_override() -> None:
    proc = run_cli("simulate", MICROGRID, "--days", "1", "--window", "6", "--price-cap", "3")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].split()[:5] == ["interval", "time", "price", "demand", "supply"]
    assert len(lines) == 1 + 24 + 1
    assert "λ† = 3, within" in lines[-1] and "24 optimal, 24 certified" in lines[-1]


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--days", "0"], "--days"),
        (["--window", "-3"], "--window"),
        (["--plot", "prices.pdf"], ".png or .svg"),
    ],
)
def test_cli_simulate_bad_input_is_one_line_and_exit_2(args: list[str], words: str) -> None:
    proc = run_cli("simulate", MICROGRID, *args)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and words in proc.stderr


def test_cli_simulate_needs_a_one_day_scenario() -> None:
    proc = run_cli("simulate", str(EXAMPLES / "paper_finite.json"), "--days", "1")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "horizon must be one day" in proc.stderr
