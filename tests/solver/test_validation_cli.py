"""One test per validation rule, met the way a user meets it: through ``microclear clear``.

Each bad scenario must exit with code 2 and print exactly one line on stderr that names
the agent, the field and the rule; no traceback, nothing on stdout.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from tests.cli import run_cli
from tests.conftest import EXAMPLES

BASE: dict[str, Any] = json.loads((EXAMPLES / "paper_finite.json").read_text())


def scenario(tmp_path: Path, mutate: Any, raw: str | None = None) -> Path:
    data = copy.deepcopy(BASE)
    mutate(data)
    p = tmp_path / "scenario.json"
    p.write_text(raw if raw is not None else json.dumps(data))
    return p


def _set(path: list[Any], value: Any) -> Any:
    def f(d: Any) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return f


def _delete(path: list[Any]) -> Any:
    def f(d: Any) -> None:
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]

    return f


CASES = [
    ("A not square", _set(["agents", 0, "A"], [[1, 2, 3], [4, 5, 6]]), ["agent 'b1'", "A", "square"]),
    ("B wrong rows", _set(["agents", 1, "B"], [[1, 2], [3, 4]]), ["agent 'b2'", "B", "d = 3"]),
    ("ragged H", _set(["agents", 0, "H"], [[2, 3], [3]]), ["agent 'b1'", "H", "matrix"]),
    ("H wrong size", _set(["agents", 0, "H"], [[2.0]]), ["agent 'b1'", "H", "2×2"]),
    ("H not symmetric", _set(["agents", 0, "H"], [[2, 3], [1, 6]]), ["agent 'b1'", "H", "symmetric"]),
    ("H not PD", _set(["agents", 2, "H"], [[1, 2], [2, 1]]), ["agent 'b3'", "H", "positive definite", "-1"]),
    ("R not PD", _set(["agents", 0, "R"], [[0.3, 0], [0, -0.1]]), ["agent 'b1'", "R", "smallest eigenvalue -0.1"]),
    ("Q not PD", _set(["agents", 0, "q"], -0.5), ["agent 'b1'", "q", "positive"]),
    (
        "Q matrix not sym",
        lambda d: (d["agents"][0].pop("q"), d["agents"][0].update(Q=[[1, 0, 0], [1, 1, 0], [0, 0, 1]])),
        ["agent 'b1'", "Q", "symmetric"],
    ),
    ("both q and Q", _set(["agents", 0, "Q"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), ["agent 'b1'", "exactly one of q"]),
    ("no q", _delete(["agents", 0, "q"]), ["agent 'b1'", "exactly one of q"]),
    ("x0 wrong length", _set(["agents", 1, "x0"], [1, 2]), ["agent 'b2'", "x0", "3 entries"]),
    ("supply wrong length", _set(["agents", 1, "supply"], [1, 2, 3]), ["agent 'b2'", "supply", "N = 6"]),
    ("string in matrix", _set(["agents", 0, "A"], [["a", 0, 0], [0, 1, 0], [0, 0, 1]]), ["agent 'b1'", "A"]),
    ("boolean as number", _set(["agents", 0, "x0"], [True, 1, 2]), ["agent 'b1'", "x0", "booleans"]),
    ("huge number is Inf", None, ["agent 'b1'", "x0", "finite"]),
    ("assumption 1", lambda d: [a.update(supply=[1, 1, 1, -5, 1, 1]) for a in d["agents"]], ["Assumption 1", "C(3)"]),
    ("missing field", _delete(["agents", 0, "R"]), ["agent 'b1'", "missing field R"]),
    ("unknown agent field", _set(["agents", 0, "colour"], "red"), ["agent 'b1'", "unknown field", "colour"]),
    ("bad horizon", _set(["horizon"], 0), ["horizon", "positive integer"]),
    ("bad price threshold", _set(["price_threshold"], -1), ["price_threshold", "positive"]),
    ("duplicate names", _set(["agents", 1, "name"], "b1"), ["unique", "b1"]),
]


@pytest.mark.parametrize(("label", "mutate", "needles"), CASES, ids=[c[0] for c in CASES])
def test_cli_rejects_invalid_scenario(tmp_path: Path, label: str, mutate: Any, needles: list[str]) -> None:
    if mutate is None:  # 1e400 overflows to inf when parsed as a float
        text = json.dumps(BASE).replace('"x0": [25, 35, 75]', '"x0": [1e400, 35, 75]')
        assert "1e400" in text
        path = scenario(tmp_path, lambda d: None, raw=text)
    else:
        path = scenario(tmp_path, mutate)
    proc = run_cli("clear", str(path), "--json")
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_cli_rejects_nan_literal(tmp_path: Path) -> None:
    text = json.dumps(BASE).replace('"x0": [25, 35, 75]', '"x0": [NaN, 35, 75]')
    proc = run_cli("clear", str(scenario(tmp_path, lambda d: None, raw=text)))
    assert proc.returncode == 2
    assert "NaN" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_cli_rejects_invalid_json(tmp_path: Path) -> None:
    proc = run_cli("clear", str(scenario(tmp_path, lambda d: None, raw='{"horizon": 6,')))
    assert proc.returncode == 2
    assert "invalid JSON at line 1" in proc.stderr


def test_cli_rejects_missing_file(tmp_path: Path) -> None:
    proc = run_cli("clear", str(tmp_path / "nope.json"))
    assert proc.returncode == 2
    assert "not found" in proc.stderr


def test_cli_rejects_bad_option() -> None:
    proc = run_cli("shape", str(EXAMPLES / "paper_finite.json"), "--method", "magic")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "magic" in proc.stderr


def test_cli_clear_json_has_documented_fields() -> None:
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("prices", "max_price", "argmax_t", "agents", "welfare", "equilibrium", "solver"):
        assert key in out
    assert len(out["prices"]) == 6 and out["argmax_t"] == 3
    assert [a["name"] for a in out["agents"]] == ["b1", "b2", "b3"]
    b1 = out["agents"][0]
    assert len(b1["inputs"]) == 6 and len(b1["states"]) == 7 and len(b1["trades"]) == 6
    assert {"best_response_gap", "balance_residual", "complementarity_residual"} <= set(out["equilibrium"])
    assert {"status", "iterations", "seconds"} <= set(out["solver"])
    assert out["solver"]["status"] == "optimal"


def test_cli_clear_table_is_readable() -> None:
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].split()[:4] == ["interval", "price", "demand", "supply"]
    assert len(lines) == 1 + 6 + 1
    assert "max price" in lines[-1] and "t = 3" in lines[-1]


@pytest.mark.parametrize(("method", "expected"), [("theorem2", 0.00017), ("theorem3", 0.00018)])
def test_cli_shape_closed_form(method: str, expected: float) -> None:
    proc = run_cli("shape", str(EXAMPLES / "paper_finite.json"), "--method", method, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["method"] == method
    assert out["delta_max"] == pytest.approx(expected, abs=5e-6)


def test_cli_shape_bisection_json() -> None:
    proc = run_cli("shape", str(EXAMPLES / "paper_finite.json"), "--method", "bisection", "--json", "--steps", "20")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["delta_max"] == pytest.approx(0.024, abs=1e-4)
    assert len(out["trace"]) == 20 and out["lambda_bar"] <= 20.0


def test_cli_clear_price_cap_overrides_the_threshold() -> None:
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"), "--price-cap", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["price_threshold"] == 5.0 and out["within_threshold"] is False
