"""``microclear clear / shape / simulate`` on a scenario with a grid connection (docs/grid.md)."""

from __future__ import annotations

import copy
import csv
import json
from decimal import Decimal
from pathlib import Path
from typing import Any

import pytest

import solver
from service.cli.scenarios import main as cli_main
from tests.conftest import EXAMPLES

GRID_EXAMPLE = EXAMPLES / "microgrid_grid.json"
PAPER: dict[str, Any] = json.loads((EXAMPLES / "paper_finite.json").read_text(encoding="utf-8"))


def scenario(tmp_path: Path, grid: dict[str, Any] | None) -> Path:
    data = copy.deepcopy(PAPER)
    if grid is not None:
        data["grid"] = grid
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


def test_cli_clear_prints_payments_and_the_grid_exchange(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["clear", str(GRID_EXAMPLE)]) == 0
    out = capsys.readouterr().out
    r = solver.clear(solver.load_market(GRID_EXAMPLE))
    assert r.grid is not None
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["interval", "time", "price"]  # the price table first, unchanged
    head = next(i for i, ln in enumerate(lines) if ln.split()[:4] == ["interval", "time", "import", "export"])
    night = lines[head + 1].split()
    assert night[1] == "2026-01-20T00:00+11:00" and float(night[2]) == pytest.approx(15.0)  # at the feeder limit
    assert float(night[6]) == pytest.approx(r.grid.cost[0], abs=1e-6)
    assert float(night[7]) == pytest.approx(r.grid.merchandising_surplus[0], abs=1e-6)
    summary = next(ln for ln in lines if ln.startswith("grid: import"))
    assert f"merchandising surplus {r.grid.total_merchandising_surplus:.6g}" in summary and "extended_dual" in summary
    payments = {
        ln.split()[0]: float(ln.split()[1])
        for ln in lines[lines.index(next(ln for ln in lines if ln.startswith("agent "))) + 1 :]
    }
    assert set(payments) == {a.name for a in r.agents}
    assert payments["h01"] == pytest.approx(r.agent("h01").payment_total, abs=1e-6)


def test_cli_clear_without_a_grid_keeps_its_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = scenario(tmp_path, None)
    csv_path = tmp_path / "prices.csv"
    assert cli_main(["clear", str(path), "--csv", str(csv_path)]) == 0
    out = capsys.readouterr().out
    assert "grid:" not in out and "payment" not in out
    assert csv_path.read_text().splitlines()[0] == "t,price_per_kwh,demand_kwh,supply_kwh,binding"


def test_cli_clear_csv_writes_the_settlement_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = tmp_path / "settlement.csv"
    assert cli_main(["clear", str(GRID_EXAMPLE), "--csv", str(csv_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    agents = {a["name"]: a for a in out["agents"]}
    assert out["settlement"]["grid"]["method"] == "extended_dual" and agents["h01"]["payment_total"] < 0.0
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["t", "start", "party", "kind", "e_kwh", "price_per_kwh", "payment"]
    names = list(agents)
    assert len(rows) == 24 * (len(names) + 3)
    for t in range(24):
        mine = [r for r in rows if int(r["t"]) == t]
        assert [r["party"] for r in mine] == [*names, "grid", "grid", "community"]
        assert [r["kind"] for r in mine[-3:]] == ["import", "export", "merchandising_surplus"]
        for r in mine[:-1]:  # each payment is its price times its energy
            assert float(r["payment"]) == float(r["price_per_kwh"]) * float(r["e_kwh"])
        for name, r in zip(names, mine, strict=False):
            assert float(r["e_kwh"]) == agents[name]["trades"][t]
            assert float(r["payment"]) == agents[name]["payments"][t]
        assert float(mine[-3]["e_kwh"]) == out["intervals"][t]["import_kwh"]
        assert float(mine[-1]["payment"]) == out["intervals"][t]["merchandising_surplus"]
        # every party of the interval: the payments sum to zero (budget balance)
        total = sum((Decimal(r["payment"]) for r in mine), Decimal(0))
        size = sum((abs(Decimal(r["payment"])) for r in mine), Decimal(0))
        assert abs(total) <= Decimal("1e-9") * max(size, Decimal(1))


def test_cli_shape_says_not_needed_for_an_unbounded_cap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = scenario(tmp_path, {"import_price": 15.0, "export_price": 0.0})  # λ† = 20
    for method in solver.METHODS:
        assert cli_main(["shape", str(path), "--method", method]) == 0
        line = capsys.readouterr().out.strip()
        assert line.startswith("δ_max: not needed") and "no cap is needed" in line
    assert cli_main(["shape", str(path), "--json", "--corner-check"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["delta_max"] is None and out["needed"] is False and out["corner_check"] is None
    assert cli_main(["shape", str(path), "--plot", str(tmp_path / "s.svg")]) == 0
    captured = capsys.readouterr()
    assert "no shaping cap is needed" in captured.err and not (tmp_path / "s.svg").exists()
    # a threshold under the import price: the cap is needed again
    assert cli_main(["shape", str(path), "--price-cap", "10", "--steps", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["needed"] is True and out["delta_max"] > 0.0


def test_cli_shape_export_floor_is_a_solver_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = scenario(tmp_path, {"import_price": 30.0, "export_price": 25.0})  # ρ > λ† = 20
    assert cli_main(["shape", str(path)]) == 3
    assert "interval 0" in capsys.readouterr().err


def test_cli_clear_rejects_a_bad_grid_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = scenario(tmp_path, {"import_price": 0.3, "export_price": 0.5})
    assert cli_main(["clear", str(path)]) == 2
    assert "grid.export_price must not exceed grid.import_price" in capsys.readouterr().err


def test_cli_simulate_repeats_the_day_s_grid_tariffs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["simulate", str(GRID_EXAMPLE), "--days", "1", "--window", "12", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certificate"]["all_certified"] and out["steps"] == 24
    assert out["solver"]["status"] == ["optimal"] * 24 and min(out["prices"]) >= 0.0
    # the windows reach into day 2 (the tariffs repeated): without the grid the nights have no supply
    data = json.loads(GRID_EXAMPLE.read_text(encoding="utf-8"))
    del data["grid"]
    path = tmp_path / "no_grid.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    assert cli_main(["simulate", str(path), "--days", "1", "--window", "12", "--json"]) == 2
    assert "Assumption 1" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["theorem2", "theorem3"])
def test_cli_shape_an_unbounded_theorem_bound_is_null_in_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], method: str
) -> None:
    """A = 0 for every agent: the bound is ∞; --json wrote a traceback (JSON has no ∞), now null."""
    data = copy.deepcopy(PAPER)
    for a in data["agents"]:
        a["A"] = [[0.0 for _ in row] for row in a["A"]]
    path = tmp_path / "static.json"
    path.write_text(json.dumps(data), encoding="utf-8")
    assert cli_main(["shape", str(path), "--method", method, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["delta_max"] is None and out["unbounded"] is True and out["needed"] is False
    assert None in out["per_interval"] and "no finite cap is implied by the theorem" in out["reason"]
    assert cli_main(["shape", str(path), "--method", method]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"δ_max: unbounded by {method}") and "no finite cap" in line
