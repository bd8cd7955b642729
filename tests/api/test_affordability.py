"""λ† that cannot be met says why (issue 30): a run lists each interval priced above λ† with its
cause, and a δ_max that no cap can reach is a 422 ``threshold-unreachable`` naming the cause and
the first interval — before any search, never "increase steps" (real app, worker and solver)."""

from __future__ import annotations

import json
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

import solver
from service.bridge import Snapshot

from .support import AppClient, assert_problem, create_community, register

ROOT = Path(__file__).resolve().parents[2]


def _short_microgrid(client: AppClient, price_threshold: float) -> Any:
    """Three of the example's air-conditioned buildings and its night supply, with a tenth of the
    PV: holding their setpoints alone then needs more than the supply in the afternoon."""
    microgrid = json.loads((ROOT / "examples" / "microgrid.json").read_text(encoding="utf-8"))
    c = create_community(
        client, "short", horizon=24, price_threshold=price_threshold, start="2027-01-20T00:00:00+11:00"
    )
    for a in [a for a in microgrid["agents"] if "building" in a][:3]:
        spec = {k: v for k, v in a["building"].items() if k != "interval_minutes"}
        spec["supply_kwh"] = [0.1 * v for v in spec["supply_kwh"]]
        r = client.post(
            f"/communities/{c.id}/agents", json={"name": a["name"], "building": spec}, token=c.enrollment_key
        )
        assert r.status_code == 201, r.text
    night = next(a for a in microgrid["agents"] if a["name"] == "grid")
    body = {k: night[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
    register(client, c, body, forecast=[0.1 * v for v in night["supply"]])
    return c


def test_a_run_lists_every_interval_above_the_threshold_with_its_cause(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded" and run["within_threshold"] is False
    over = run["over_threshold"]
    prices = run["prices"]
    assert [o["t"] for o in over] == [t for t, p in enumerate(prices) if p > 0.01 * (1 + 1e-4) + 1e-9]
    by_t = {i["t"]: i for i in run["intervals"]}
    for o in over:
        assert o["price"] == prices[o["t"]] and o["cause"] in solver.CAUSES
        assert o["start"] == by_t[o["t"]]["start"]
    assert {o["cause"] for o in over} <= {"tracking", "supply"}  # no grid connection: the balance sets them
    assert "tracking" in {o["cause"] for o in over}


def test_a_threshold_no_cap_reaches_is_refused_with_its_cause_and_first_interval(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={})
    p = assert_problem(r, 422, "threshold-unreachable")
    assert p["cause"] == "tracking" and isinstance(p["interval"], int)
    first = p["intervals"][0]
    assert (first["t"], first["cause"]) == (p["interval"], p["cause"]) and first["start"] == p["interval_start"]
    start = datetime.fromisoformat(p["interval_start"].replace("Z", "+00:00"))
    assert start == datetime.fromisoformat("2027-01-20T00:00:00+11:00") + timedelta(hours=p["interval"])
    assert "no shaping cap reaches λ† = 0.01" in p["detail"] and "increase steps" not in p["detail"]
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"] is None  # nothing applied
    # the same community with a λ† above its price at q → 0: a cap, applied
    ok = client.patch(f"/communities/{c.id}", json={"price_threshold": 5.0})
    assert ok.status_code == 200, ok.text
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={})
    assert r.status_code == 200, r.text
    assert r.json()["applied"] is True and r.json()["delta_max"] > 0


def test_a_delta_max_may_exempt_what_no_cap_reaches_and_a_recomputed_cap_does_the_same(client: AppClient) -> None:
    """``"unreachable": "exempt"`` (issue 30): the intervals where λ† is out of reach even as q → 0
    are listed with their cause and left out; the cap keeps λ† on the others, in the run it applies
    to and in the next window's, whose stale cap the worker recomputes the same way."""
    c = _short_microgrid(client, price_threshold=0.01)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"unreachable": "exempt"})
    assert r.status_code == 200, r.text
    result = r.json()
    exempt = {o["t"] for o in result["result"]["exempt"]}
    assert exempt and {o["cause"] for o in result["result"]["exempt"]} == {"tracking"}
    assert result["applied"] is True and result["delta_max"] > 0
    assert result["result"]["options"]["unreachable"] == "exempt"
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded" and run["shaping_cap"]["recomputed"] is False
    assert run["over_threshold"] and {o["t"] for o in run["over_threshold"]} <= exempt
    # a new λ† makes the cap stale: the worker recomputes it, exempting again what is out of reach
    assert client.patch(f"/communities/{c.id}", json={"price_threshold": 0.012}).status_code == 200
    again = client.post("/clear", json={"community_id": c.id}).json()
    assert again["status"] == "succeeded" and again["shaping_cap"]["recomputed"] is True
    latest = client.get(f"/admin/communities/{c.id}/delta-max").json()
    own = {o["t"] for o in latest["result"]["exempt"]}
    assert own and latest["result"]["options"]["unreachable"] == "exempt"
    assert {o["t"] for o in again["over_threshold"]} <= own
    refused = client.post(f"/admin/communities/{c.id}/delta-max", json={"unreachable": "maybe"})
    assert_problem(refused, 422, "validation")


def test_a_cap_computed_under_another_terminal_cost_is_recomputed_before_it_is_applied(client: AppClient) -> None:
    """δ_max holds for the market it was computed on, terminal cost included: after the community's
    ``terminal`` changes from stage to cost_to_go, the next clearing recomputes the cap rather than
    applying the stage market's, and its prices keep λ†."""
    c = _short_microgrid(client, price_threshold=0.05)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"unreachable": "exempt"})
    assert r.status_code == 200, r.text
    stage_cap = r.json()["delta_max"]
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded" and run["shaping_cap"]["recomputed"] is False
    assert client.patch(f"/communities/{c.id}", json={"terminal": "cost_to_go"}).status_code == 200
    again = client.post("/clear", json={"community_id": c.id}).json()
    assert again["status"] == "succeeded", again
    assert again["terminal"]["kind"] == "cost_to_go"
    assert again["shaping_cap"]["recomputed"] is True
    latest = client.get(f"/admin/communities/{c.id}/delta-max").json()
    assert latest["delta_max"] != stage_cap
    exempt = {o["t"] for o in latest["result"]["exempt"]}
    assert {o["t"] for o in again["over_threshold"]} <= exempt


def test_a_first_windows_cap_is_computed_and_applied_at_the_windows_own_terminal_price(client: AppClient) -> None:
    """A community's first window has no run before it: its cost-to-go is priced at the window's own
    λ̄ = min(mean_t λ*_t(λ̄), λ†), found by δ_max and by the clearing alike from the submitted
    preferences, so the cap δ_max computed there applies unchanged and keeps λ†; a building that
    changes its q changes that λ̄, and the cap is recomputed before it applies."""
    c = _short_microgrid(client, price_threshold=5.0)
    assert client.patch(f"/communities/{c.id}", json={"terminal": "cost_to_go"}).status_code == 200
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={})
    assert r.status_code == 200, r.text
    assert r.json()["applied"] is True and r.json()["delta_max"] > 0
    delta_max = r.json()["delta_max"]
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded", run
    assert run["shaping_cap"]["recomputed"] is False
    terminal = run["terminal"]
    assert (terminal["source"], terminal["from_run"]) == ("own_window", None) and terminal["price"] > 0
    assert max(run["prices"]) <= 5.0 * (1 + 1e-6)
    # the stored λ̄ is a fixed point of the submitted market (no cap): cleared with the terminal at
    # λ̄, its time-mean price is λ̄ again (or above λ†, where λ̄ = λ†)
    stored = Snapshot.model_validate(client.get(f"/clearings/{run['id']}/snapshot").json())
    lam = stored.inputs.community.terminal_price
    assert lam is not None and lam == terminal["price"]
    mean = float(np.mean(solver.clear(stored.inputs.to_market()).prices))
    assert abs(mean - lam) <= 1e-5 * max(1.0, lam) or (lam == 5.0 and mean >= 5.0)
    assert client.get(f"/clearings/{run['id']}/replay").json()["same"] is True
    # the same window after a building lowered its preference: λ̄ moves, the cap is recomputed
    building = next(a for a in client.get(f"/communities/{c.id}/agents").json() if a["building"] is not None)
    lowered = client.patch(f"/communities/{c.id}/agents/{building['id']}", json={"q": delta_max / 2})
    assert lowered.status_code == 200, lowered.text
    again = client.post("/clear", json={"community_id": c.id}).json()
    assert again["status"] == "succeeded" and again["shaping_cap"]["recomputed"] is True
    assert again["terminal"]["source"] == "own_window" and again["terminal"]["price"] != terminal["price"]
    assert max(again["prices"]) <= 5.0 * (1 + 1e-6)
