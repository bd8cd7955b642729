"""``microclear clear`` without --json: the table with interval start times when the scenario has a ``start``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from tests.cli import run_cli
from tests.conftest import EXAMPLES


def _scenario(tmp_path: Path, **extra: object) -> Path:
    data = json.loads((EXAMPLES / "paper_finite.json").read_text(encoding="utf-8"))
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps({**data, **extra}), encoding="utf-8")
    return path


def test_clear_table_has_the_time_column_in_the_scenario_offset(tmp_path: Path) -> None:
    path = _scenario(tmp_path, start="2025-06-01T00:00:00+02:00", interval_minutes=30)
    proc = run_cli("clear", str(path), "--csv", str(tmp_path / "p.csv"))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].split() == ["interval", "time", "price", "demand", "supply", "binding"]
    rows = [ln.split() for ln in lines[1:7]]
    assert [r[1] for r in rows] == [f"2025-06-01T0{h // 60}:{h % 60:02d}+02:00" for h in range(0, 180, 30)]
    assert rows[3][-1] == "yes" and lines[7].startswith("max price 19.98")  # the one-line summary
    with (tmp_path / "p.csv").open() as fh:
        got = list(csv.DictReader(fh))
    assert got[1]["start"] == "2025-06-01T00:30:00+02:00"


def test_clear_table_without_start_has_no_time_column(tmp_path: Path) -> None:
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0].split() == ["interval", "price", "demand", "supply", "binding"]


def test_clear_rejects_a_start_without_offset(tmp_path: Path) -> None:
    proc = run_cli("clear", str(_scenario(tmp_path, start="2025-06-01T00:00:00")))
    assert proc.returncode == 2 and "UTC offset" in proc.stderr
