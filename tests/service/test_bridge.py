"""service.bridge: snapshots, the cap applied to preferences, replay, fingerprints (real solver)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from microclear_client.enums import ShapingMethod
from service import bridge
from service.bridge import JobInputs, ShapingCap, Snapshot
from service.bridge.arrays import ArraysError, decode_agents, encode_agents
from service.problems import ProblemError

ROOT = Path(__file__).resolve().parents[2]
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))


def inputs(**agent_changes: dict[str, Any]) -> JobInputs:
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
    return JobInputs.model_validate(
        {
            "community": {
                "id": 1,
                "name": "paper",
                "horizon": 6,
                "price_threshold": 20.0,
                "interval_minutes": 60,
                "start": "2025-01-01T00:00:00Z",
            },
            "agents": agents,
            "grid": None,
        }
    )


def test_snapshot_replays_to_the_paper_prices() -> None:
    snap = Snapshot.build(inputs(), None, engine=None)
    first = snap.solve()
    assert first.argmax_t == 3 and first.max_price == pytest.approx(20.0, abs=0.05)
    stored = json.loads(snap.canonical_json())  # through JSON, as stored
    again = Snapshot.model_validate(stored)
    assert again.sha256() == snap.sha256() == bridge.sha256_of(stored)
    np.testing.assert_allclose(again.solve().prices, first.prices, rtol=1e-9, atol=1e-9)


def test_snapshot_caps_q_and_scales_Q_to_the_cap() -> None:
    Q = (0.05 * np.diag([1.0, 0.5, 0.25])).tolist()
    cap = ShapingCap(delta_max=0.024, method=ShapingMethod.BISECTION, fingerprint="x")
    snap = Snapshot.build(inputs(b1={"q": 0.05}, b2={"q": None, "Q": Q}), cap, engine=None)
    by = {p.name: p for p in snap.preferences}
    assert by["b1"].capped_by_shaping and by["b1"].q == 0.024 and by["b1"].q_norm_submitted == 0.05
    assert by["b2"].capped_by_shaping and by["b2"].q is None
    assert by["b2"].Q is not None and np.linalg.norm(np.array(by["b2"].Q), 2) == pytest.approx(0.024)
    assert by["b2"].q_norm_solved == pytest.approx(0.024)
    assert not by["b3"].capped_by_shaping and by["b3"].q == 0.024
    market = snap.to_market()
    assert max(a.q_norm for a in market.agents) == pytest.approx(0.024)
    assert snap.solve().within_threshold


def test_fingerprint_tracks_what_the_cap_depends_on() -> None:
    base = inputs().fingerprint()
    assert inputs(b1={"q": 0.01}).fingerprint() == base  # q does not enter δ_max
    forecast = {"id": 9, "version": 2, "supply_kwh": [1.0] * 6, "created_at": "2025-01-02T00:00:00Z"}
    assert inputs(b1={"forecast": forecast}).fingerprint() != base
    assert inputs(b2={"x0": [1.0, 2.0, 3.0]}).fingerprint() != base
    full = inputs()
    fewer = full.model_copy(update={"agents": full.agents[:-1]})
    assert fewer.fingerprint() != base


def test_require_solvable_reports_missing_forecasts_and_assumption_1() -> None:
    with pytest.raises(ProblemError) as missing:
        inputs(b3={"forecast": None}).require_solvable()
    assert missing.value.status == 422 and missing.value.slug == "missing-forecast"
    zero = {"id": 1, "version": 1, "supply_kwh": [0.0] * 6, "created_at": "2025-01-01T00:00:00Z"}
    with pytest.raises(ProblemError) as bad:
        inputs(b1={"forecast": zero}, b2={"forecast": zero}).require_solvable()
    assert bad.value.status == 422 and bad.value.extra["rule"] == "assumption_1"


def test_delta_max_stops_when_asked() -> None:
    with pytest.raises(bridge.JobCancelledError):
        inputs().delta_max(ShapingMethod.BISECTION, steps=30, initial_upper=1.0, engine=None, should_stop=lambda: True)
    r = inputs().delta_max(ShapingMethod.THEOREM3, steps=30, initial_upper=1.0, engine=None)
    assert isinstance(r, solver.ShapingResult) and r.method == "theorem3"


def test_outcomes_round_trip_the_solver_results() -> None:
    snap = Snapshot.build(inputs(), None, engine=None)
    result = snap.solve()
    outcome = bridge.ClearingOutcome.from_result(result)
    again = bridge.ClearingOutcome.model_validate(json.loads(outcome.canonical_json()))
    assert again == outcome
    assert again.prices == result.prices.tolist() and again.price_threshold == 20.0 and again.within_threshold
    assert [a.payoff for a in again.agents] == [a.payoff for a in result.agents]
    shaped = inputs().delta_max(ShapingMethod.BISECTION, steps=12, initial_upper=1.0, engine=None)
    options = bridge.BisectionOptions(steps=12, initial_upper=1.0, engine=None)
    s = bridge.shaping_outcome(shaped, options)
    assert s.delta_max == shaped.delta_max and s.steps == shaped.iterations and s.options == options
    assert bridge.ShapingOutcome.model_validate(json.loads(s.canonical_json())) == s


@pytest.mark.parametrize("devices", [False, True])
def test_a_runs_agents_stored_as_arrays_read_back_as_the_outcome_built_as_models(devices: bool) -> None:
    """encode_agents → decode_agents gives every agent's AgentResult exactly (each float64 bit for
    bit, bound multipliers only where the agent has bounds), whatever the agents' shapes."""
    from tests.solver.test_devices import _market

    result = solver.clear(_market(grid=True, batteries=1, evs=1) if devices else inputs().to_market())
    whole = bridge.ClearingOutcome.from_result(result)
    blob = encode_agents(result.agents)
    read = [a.result() for a in decode_agents(blob)]
    assert read == whole.agents and json.loads(json.dumps([a.model_dump() for a in read])) == [
        json.loads(a.model_dump_json()) for a in whole.agents
    ]
    assert any(a.bound_multipliers is not None for a in read) == devices
    assert len(blob) < len(json.dumps([a.model_dump() for a in whole.agents]))
    with pytest.raises(ArraysError):
        decode_agents(b"{}" + blob)
    with pytest.raises(ArraysError):
        decode_agents(blob[:-8])


def _solver_agent(a: bridge.AgentInput) -> solver.Agent:
    """The solver's agent built anew from an input's values (lists and numbers)."""
    assert a.forecast is not None
    given: dict[str, Any] = {
        "A": a.A,
        "B": a.B,
        "H": a.H,
        "R": a.R,
        "Q": a.q,
        "x0": a.x0,
        "supply": a.forecast.supply_kwh,
    }
    return solver.Agent(name=a.name, **given)


def test_a_building_agents_next_window_is_built_from_its_last_and_is_the_agent_built_anew() -> None:
    """The bridge keeps the building agents it built: the next window's agent (new x(0) and
    forecast) takes its matrices from the last (the same arrays, checked once) and is the agent
    solver.Agent builds from the same values; another matrix, even by a zero's sign, is built anew."""
    first = inputs().to_market()
    moved = inputs(**{a["name"]: {"x0": [x + 0.25 for x in a["x0"]]} for a in PAPER["agents"]})
    again = moved.to_market()
    for old, new, a in zip(first.agents, again.agents, moved.agents, strict=True):
        assert new.A is old.A and new.R is old.R  # the validated arrays, carried
        assert a.forecast is not None
        anew = _solver_agent(a)
        for field in ("A", "B", "H", "R", "Q", "x0", "supply"):
            assert np.asarray(getattr(new, field)).tobytes() == np.asarray(getattr(anew, field)).tobytes(), field
        assert new.q == anew.q and new.x0.tolist() == a.x0
    assert (
        solver.clear(again).prices.tolist()
        == solver.clear(
            solver.Market(
                agents=tuple(_solver_agent(a) for a in moved.agents if a.forecast is not None),
                horizon=6,
                price_threshold=20.0,
            )
        ).prices.tolist()
    )
    name, A = PAPER["agents"][0]["name"], PAPER["agents"][0]["A"]
    zero = [[0.0, *row[1:]] for row in A]
    minus = [[-0.0, *row[1:]] for row in A]
    with_zero = inputs(**{name: {"A": zero}}).to_market().agents[0]
    with_minus = inputs(**{name: {"A": minus}}).to_market().agents[0]
    assert with_minus.A is not with_zero.A
    assert np.signbit(with_zero.A[:, 0]).tolist() == [False] * 3
    assert np.signbit(with_minus.A[:, 0]).tolist() == [True] * 3


def test_a_capped_matrix_preference_is_solved_at_most_at_the_cap_never_an_ulp_above() -> None:
    rng = np.random.default_rng(7)
    above = 0
    for _ in range(300):
        M = rng.normal(size=(3, 3))
        Q = (M @ M.T + 0.1 * np.eye(3)).tolist()
        norm = float(np.linalg.norm(np.asarray(Q), 2))
        delta = float(rng.uniform(0.01, 0.9)) * norm
        agent = bridge.AgentInput(
            id=1,
            name="a",
            A=[[0.5] * 3] * 3,
            B=[[1.0]] * 3,
            H=[[1.0]],
            R=[[1.0]],
            x0=[0.0] * 3,
            q=None,
            Q=Q,
            forecast=None,
        )
        cap = bridge.ShapingCap(delta_max=delta, method=ShapingMethod.BISECTION, fingerprint="f")
        solved = bridge.SolvedPreference.of(agent, cap)
        naive = float(np.linalg.norm(np.asarray(Q) * (delta / norm), 2))
        above += naive > delta
        assert solved.capped_by_shaping and solved.q_norm_solved <= delta
        assert solved.q_norm_solved == pytest.approx(delta, rel=1e-12)
    assert above > 0  # the plain rescaling does land above the cap for some of these


def test_outcome_stores_the_certificate_and_old_outcomes_still_read() -> None:
    result = Snapshot.build(inputs(), None, engine=None).solve()
    outcome = bridge.ClearingOutcome.from_result(result)
    assert outcome.certificate is not None and outcome.certificate.certified
    assert outcome.certificate.tol == solver.CERT_TOL
    assert outcome.certificate.max_residual is not None and outcome.certificate.max_residual <= solver.CERT_TOL
    stored = json.loads(outcome.canonical_json())
    del stored["certificate"]  # a run stored before the certificate existed
    assert bridge.ClearingOutcome.model_validate(stored).certificate is None


def test_uncertified_prices_are_a_problem_naming_interval_and_rule() -> None:
    snap = Snapshot.build(inputs(), None, engine=None)
    result = snap.solve()
    forged = result.prices.copy()
    forged[3] *= 0.5  # the binding peak
    cert = solver.certify(snap.to_market(), forged)
    assert not cert.certified
    body = bridge.problem_uncertified(cert).to_dict()
    assert body["status"] == 503 and body["type"].endswith("/uncertified")
    assert body["interval"] == cert.worst_interval and body["rule"] == cert.rule == "primal"
    assert f"interval {cert.worst_interval}" in body["detail"]
    verdict = bridge.CertificateVerdict.from_certificate(cert)
    assert not verdict.certified and verdict.worst_interval == cert.worst_interval


def test_a_shaping_outcome_carries_a_typed_verification_and_older_stored_values_still_read() -> None:
    """The verification is a declared field (not an extra), built from the solver's record; a
    δ_max payload, options or outcome stored before scan, box and verification existed reads
    with them None."""
    shaped = inputs().delta_max(ShapingMethod.SAFE, steps=12, initial_upper=1.0, engine=None, scan=48, box=2)
    options = bridge.BisectionOptions(steps=12, initial_upper=1.0, engine=None, scan=48, box=2)
    s = bridge.shaping_outcome(shaped, options)
    assert "verification" in bridge.ShapingOutcome.model_fields and isinstance(
        s.verification, bridge.ShapingVerification
    )
    assert shaped.verification is not None and s.verification.model_dump() == shaped.verification.to_dict()
    assert s.verification.verified_on.box_points == 2 * 3 + 2 and s.verification.verified_on.scan_points > 7
    assert bridge.ShapingOutcome.model_validate(json.loads(s.canonical_json())) == s
    # what was stored before (schema_version 3 without the new fields)
    old = json.loads(s.canonical_json())
    del old["verification"], old["options"]["scan"], old["options"]["box"]
    read = bridge.ShapingOutcome.model_validate(old)
    assert read.verification is None and read.options is not None and read.options.scan is None
    payload = bridge.DeltaMaxPayload(inputs=inputs(), method=ShapingMethod.SAFE, apply=True, steps=None, scan=48)
    stored = payload.model_dump(mode="json")
    del stored["scan"], stored["box"]
    assert bridge.DeltaMaxPayload.model_validate(stored).scan is None
    # the plan counts a given scan and box: 2n + 2 box points on top of 48 scan points
    plain = inputs().planned_clearings(ShapingMethod.SAFE, 12)
    assert inputs().planned_clearings(ShapingMethod.SAFE, 12, scan=48, box=2) == plain + (48 - 24) + 2 * 3 + 2


def test_what_the_next_window_carries_is_the_stored_snapshots_json_values() -> None:
    """The solve process hands the worker each agent's A, B, tracking terms and device as the
    stored snapshot's JSON holds them (service.domain.solved), a tracking building's included."""
    from service.domain.compute import CARRIED, _carried

    tracked = inputs(b1={"tracking": {"x_ref": [20.0, 21.0, 22.0], "offset": [[0.1, -0.2, 0.3]] * 6}})
    assert any(a.tracking is not None for a in tracked.agents)
    for a in tracked.agents:
        assert _carried(a) == a.model_dump(mode="json", include=CARRIED)
