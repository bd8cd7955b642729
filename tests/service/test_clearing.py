"""service.bridge: snapshots, the cap applied to preferences, replay, fingerprints (real solver)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from service import bridge as clearing

ROOT = Path(__file__).resolve().parents[2]
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))


def inputs(**agent_changes: dict[str, Any]) -> dict[str, Any]:
    agents = []
    for i, a in enumerate(PAPER["agents"], start=1):
        row = {
            "id": i,
            "name": a["name"],
            "A": a["A"],
            "B": a["B"],
            "H": a["H"],
            "R": a["R"],
            "x0": a["x0"],
            "q": a["q"],
            "Q": None,
            "forecast": {"id": i, "version": 1, "supply_kwh": a["supply"], "created_at": "2025-01-01T00:00:00Z"},
        }
        row.update(agent_changes.get(a["name"], {}))
        agents.append(row)
    out: dict[str, Any] = {
        "community": {
            "id": 1,
            "name": "paper",
            "horizon": 6,
            "price_cap": 20.0,
            "interval_minutes": 60,
            "start": "2025-01-01T00:00:00Z",
        },
        "agents": agents,
    }
    out["fingerprint"] = clearing.cap_fingerprint(out)
    return out


def test_snapshot_replays_to_the_paper_prices() -> None:
    snap = clearing.build_snapshot(inputs(), None, engine=None)
    first = clearing.solve_snapshot(snap)
    assert first.argmax_t == 3 and first.max_price == pytest.approx(20.0, abs=0.05)
    again = clearing.replay(json.loads(clearing.canonical_json(snap)))  # through JSON, as stored
    np.testing.assert_allclose(again.prices, first.prices, rtol=1e-9, atol=1e-9)


def test_snapshot_caps_q_and_scales_Q_to_the_cap() -> None:
    Q = (0.05 * np.diag([1.0, 0.5, 0.25])).tolist()
    snap = clearing.build_snapshot(
        inputs(b1={"q": 0.05}, b2={"q": None, "Q": Q}),
        {"delta_max": 0.024, "method": "bisection", "fingerprint": "x", "recomputed": False},
        engine=None,
    )
    by = {a["name"]: a for a in snap["agents"]}
    assert by["b1"]["capped"] and by["b1"]["q_used"] == 0.024 and by["b1"]["q_submitted"] == 0.05
    assert by["b2"]["capped"] and by["b2"]["q_used"] is None
    assert np.linalg.norm(np.array(by["b2"]["Q_used"]), 2) == pytest.approx(0.024)
    assert not by["b3"]["capped"] and by["b3"]["q_used"] == 0.024
    market = clearing.market_from_snapshot(snap)
    assert max(a.q_norm for a in market.agents) == pytest.approx(0.024)
    result = clearing.solve_snapshot(snap)
    assert result.within_cap


def test_fingerprint_tracks_what_the_cap_depends_on() -> None:
    base = inputs()["fingerprint"]
    assert inputs(b1={"q": 0.01})["fingerprint"] == base  # q does not enter δ_max
    forecast = {"id": 9, "version": 2, "supply_kwh": [1.0] * 6, "created_at": "2025-01-02T00:00:00Z"}
    assert inputs(b1={"forecast": forecast})["fingerprint"] != base
    assert inputs(b2={"x0": [1.0, 2.0, 3.0]})["fingerprint"] != base
    fewer = copy.deepcopy(inputs())
    fewer["agents"].pop()
    assert clearing.cap_fingerprint(fewer) != base


def test_require_solvable_reports_missing_forecasts_and_assumption_1() -> None:
    with pytest.raises(clearing.ProblemError) as missing:
        clearing.require_solvable(inputs(b3={"forecast": None}))
    assert missing.value.status == 409 and missing.value.slug == "missing-forecast"
    zero = {"id": 1, "version": 1, "supply_kwh": [0.0] * 6, "created_at": "2025-01-01T00:00:00Z"}
    with pytest.raises(clearing.ProblemError) as bad:
        clearing.require_solvable(inputs(b1={"forecast": zero}, b2={"forecast": zero}))
    assert bad.value.status == 422 and bad.value.extra["rule"] == "assumption_1"


def test_compute_delta_max_stops_when_asked() -> None:
    with pytest.raises(clearing.JobCancelledError):
        clearing.compute_delta_max(
            inputs(), "bisection", steps=30, initial_upper=1.0, engine=None, should_stop=lambda: True
        )
    r = clearing.compute_delta_max(inputs(), "theorem3", steps=30, initial_upper=1.0, engine=None)
    assert isinstance(r, solver.ShapingResult) and r.method == "theorem3"
