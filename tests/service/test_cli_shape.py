"""``microclear shape``: the safe search by default, its verification line, and ``--scan`` / ``--box``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

import solver
from service.cli import main
from tests.cli import run_cli
from tests.conftest import EXAMPLES
from tests.solver.audit import audit_market

PAPER = str(EXAMPLES / "paper_finite.json")
#: λ† of the audit's tracking market (seed 3) at which Algorithm 1's cap is unaffordable (tests/solver/test_shaping.py)
THRESHOLD = 0.139


def _audit_scenario(tmp_path: Path) -> Path:
    """The audit's tracking market (tests/solver/audit.py, seed 3) as a scenario file."""
    market = audit_market("tracking", 3)
    agents = []
    for a in market.agents:
        keys = ("A", "B", "H", "R", "Q", "x0", "supply", "x_ref", "offset")
        agents.append({"name": a.name, **{k: getattr(a, k).tolist() for k in keys}})
    path = tmp_path / "tracking.json"
    path.write_text(json.dumps({"horizon": market.horizon, "price_threshold": THRESHOLD, "agents": agents}))
    return path


def _shape_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, Any]:
    assert main(["shape", *args, "--json"]) == 0
    out: dict[str, Any] = json.loads(capsys.readouterr().out)
    return out


def test_cli_shape_defaults_to_the_safe_search_and_its_cap_is_affordable(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """On the audit's tracking market the default cap clears ≤ λ†; ``--method bisection`` (the
    paper's Algorithm 1, by name) still gives its larger, unverified cap."""
    path = _audit_scenario(tmp_path)
    safe = _shape_json(capsys, str(path))
    assert safe["method"] == "safe"
    market = solver.load_market(path)
    assert solver.clear(market.with_uniform_q(safe["delta_max"])).max_price <= THRESHOLD * (1 + 1e-8)
    assert safe["verification"]["verified"] is True and safe["verification"]["assumes_monotone"] is False
    paper = _shape_json(capsys, str(path), "--method", "bisection")
    assert paper["delta_max"] > 0.024 > safe["delta_max"]
    assert paper["verification"] == {
        "verified": False,
        "assumes_monotone": True,
        "basis": "search",
        "verified_on": {"scan_points": 0, "box_points": 0, "box_steps": 0, "bracket": paper["bracket"]},
        "statement": paper["verification"]["statement"],
    }


def test_cli_shape_default_prints_one_verification_line() -> None:
    """The real command, as a user runs it: the safe cap, λ̄* and one line saying how it was verified."""
    proc = run_cli("shape", PAPER)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("δ_max = 0.0240151") and "by safe" in lines[0]
    checked = [line for line in lines if line.startswith("verification: ")]
    assert len(checked) == 1 and "scan points" in checked[0] and "not proved between" in checked[0]


def test_cli_shape_verification_line_for_each_method(capsys: pytest.CaptureFixture[str]) -> None:
    expected = {
        "bisection": "assumes λ̄*(δ) non-decreasing (Algorithm 1)",
        "regula-falsi": "assumes λ̄*(δ) non-decreasing",
        "theorem2": "a sufficient bound by Theorem 2",
        "theorem3": "a sufficient bound by Theorem 3",
        "safe": "verified max_t λ*_t ≤ λ† = 20",
    }
    for method, start in expected.items():
        assert main(["shape", PAPER, "--method", method, "--steps", "12"]) == 0
        lines = capsys.readouterr().out.splitlines()
        (line,) = [x for x in lines if x.startswith("verification: ")]
        assert line.removeprefix("verification: ").startswith(start), (method, line)


def test_cli_shape_scan_and_box_ask_for_a_denser_check(capsys: pytest.CaptureFixture[str]) -> None:
    plain = _shape_json(capsys, PAPER)
    dense = _shape_json(capsys, PAPER, "--scan", "48", "--box", "4")
    on_plain, on_dense = plain["verification"]["verified_on"], dense["verification"]["verified_on"]
    assert on_dense["scan_points"] > on_plain["scan_points"] > 0
    assert on_plain["box_points"] == 0 and on_dense["box_points"] == 2 * 3 + 4  # the paper's n = 3
    assert dense["evaluations"] > plain["evaluations"]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--scan", "1"], "--scan: must be ≥ 2"),
        (["--scan", "many"], "--scan: not an integer"),
        (["--box", "-1"], "--box: must be ≥ 0"),
        (["--method", "bisection", "--scan", "48"], "--scan applies to --method safe only"),
        (["--method", "theorem2", "--box", "2"], "--box applies to --method safe only"),
    ],
)
def test_cli_shape_bad_scan_or_box_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str], args: list[str], says: str
) -> None:
    argv = ["shape", PAPER, *args]
    assert (main(argv) if "applies" in says else _exits(argv)) == 2  # refused by the command, or by the parser
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("microclear: error: ") and says in err


def _exits(argv: list[str]) -> int:
    """The exit code of an argument the parser refuses (argparse exits)."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    return int(info.value.code or 0)


def test_cli_shape_plots_the_default_safe_search(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    svg = tmp_path / "safe.svg"
    assert main(["shape", PAPER, "--plot", str(svg)]) == 0
    assert capsys.readouterr().err == f"microclear: wrote the safe search plot (svg) to {svg}\n"
    assert b"<svg" in svg.read_bytes() and b"the safe search" in svg.read_bytes()


def test_shape_a_threshold_no_cap_reaches_is_one_line_naming_the_cause(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The example microgrid with its grid connection imports at 0.18 at night: with λ† = 0.09 no cap
    reaches it (the tariff sets the price), said in one line with the first interval, exit 3."""
    scenario = json.loads((EXAMPLES / "microgrid_grid.json").read_text(encoding="utf-8"))
    scenario["price_threshold"] = 0.09
    path = tmp_path / "low.json"
    path.write_text(json.dumps(scenario))
    assert main(["shape", str(path)]) == 3
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no shaping cap reaches λ† = 0.09" in err and "'tariff'" in err and "first t = 0" in err
