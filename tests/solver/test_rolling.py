"""Receding-horizon operation: one clearing per step, the first interval committed, state carried."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import solver
from solver.microgrid import building_agent
from tests.solver.markets import random_market

TIGHT = 1e-12


def community(N: int, ambient: dict[str, Any] | None = None, supply: dict[str, Any] | None = None) -> solver.Market:
    """Two buildings (tracking agents with an ambient-driven drift) and a supplier; by default
    a constant 30 °C, 1 kWh of PV per building and 1.5 kWh from the supplier."""
    houses = [
        building_agent(
            f"h{k}",
            thermal_resistance=2.0 + k,
            thermal_capacitance=10.0,
            cop=3.0,
            setpoint=24.0,
            ambient=30.0 if ambient is None else ambient[f"h{k}"],
            pv_excess=1.0 if supply is None else supply[f"h{k}"],
            comfort_weight=0.2,
            effort_weight=0.05,
            resource_weight=1.0,  # fixed: the rolling steps change the ambient, not the building
            initial=27.0 - k,
            horizon=N,
        )
        for k in range(2)
    ]
    flat = [1.5] * N if supply is None else supply["grid"]
    grid = solver.Agent(name="grid", A=[[0.0]], B=[[1.0]], H=[[1.0]], R=[[1.0]], Q=1.0, x0=[0.0], supply=flat)  # type: ignore[arg-type]
    return solver.Market(agents=(*houses, grid), horizon=N, price_threshold=0.3)


def small_community(N: int = 6) -> solver.Market:
    return community(N)


def series(L: int, seed: int = 0) -> tuple[dict[str, Any], dict[str, Any]]:
    rng = np.random.default_rng(seed)
    t = np.arange(L)
    supply = {
        "h0": np.clip(2.0 * np.sin(np.pi * (t - 2) / 8), 0.0, None),
        "h1": np.clip(1.5 * np.sin(np.pi * (t - 3) / 8), 0.0, None),
        "grid": 0.5 + rng.uniform(0.0, 1.0, L),
    }
    ambient = {"h0": 30.0 + 5.0 * np.cos(2 * np.pi * (t - 8) / 12), "h1": 31.0 + 4.0 * np.cos(2 * np.pi * t / 12)}
    return supply, ambient


def test_rolling_first_step_equals_single_clearing_over_the_whole_period() -> None:
    """W = the whole period: step 0's clearing is the single clearing of the period."""
    T = 10
    supply, ambient = series(T)
    base = small_community(T)
    r = solver.simulate_rolling(base, window=T, steps=1, supply=supply, ambient=ambient)
    whole = solver.clear(community(T, ambient, supply))
    np.testing.assert_allclose(r.window_prices[0], whole.prices, rtol=0, atol=TIGHT)
    assert r.prices[0] == pytest.approx(whole.prices[0], abs=TIGHT)
    for out in whole.agents:
        np.testing.assert_allclose(r.inputs[out.name][0], out.inputs[0], rtol=0, atol=TIGHT)
        np.testing.assert_allclose(r.states[out.name][1], out.states[1], rtol=0, atol=TIGHT)


def test_rolling_carried_states_follow_the_dynamics_of_the_committed_inputs() -> None:
    S, W = 8, 5
    supply, ambient = series(S + W - 1, seed=3)
    base = small_community()
    r = solver.simulate_rolling(base, window=W, steps=S, supply=supply, ambient=ambient)
    for a in base.agents:
        x, u = r.states[a.name], r.inputs[a.name]
        c = (1.0 - a.A[0, 0]) * np.asarray(ambient[a.name])[:S, None] if a.name in ambient else 0.0
        predicted = np.einsum("ij,sj->si", a.A, x[:-1]) + np.einsum("ij,sj->si", a.B, u) + c
        np.testing.assert_allclose(x[1:], predicted, rtol=TIGHT, atol=TIGHT)
        np.testing.assert_array_equal(x[0], a.x0)


def test_rolling_step_is_the_clearing_from_the_carried_state() -> None:
    """Step s's run is an ordinary clearing of the window from x(s): rebuilt by hand, it agrees."""
    base = random_market(11, n=3, N=4, shapes=((2, 1), (3, 2)))
    S, W = 5, 4
    rng = np.random.default_rng(5)
    supply = {a.name: rng.uniform(0.2, 1.0, S + W - 1) for a in base.agents}
    r = solver.simulate_rolling(base, window=W, steps=S, supply=supply)
    s = 3
    again = solver.clear(
        base.with_agents(
            [
                solver.Agent(
                    name=a.name,
                    A=a.A,
                    B=a.B,
                    H=a.H,
                    R=a.R,
                    Q=a.Q,
                    x0=r.states[a.name][s],
                    supply=supply[a.name][s : s + W],
                )
                for a in base.agents
            ]
        )
    )
    np.testing.assert_allclose(r.window_prices[s], again.prices, rtol=0, atol=1e-10)
    for out in again.agents:
        np.testing.assert_allclose(r.inputs[out.name][s], out.inputs[0], rtol=0, atol=1e-10)
    # the step's verdict is its clearing's own certificate (solver.certify), not a second one
    assert r.certificates[s].certified == again.certificate.certified == bool(r.certified[s])
    assert r.certificates[s].worst_interval == again.certificate.worst_interval
    assert r.certificate_residual[s] == r.certificates[s].max_residual
    assert r.certificate_residual[s] == pytest.approx(again.certificate.max_residual, rel=1e-3, abs=1e-14)
    assert r.certificate_tol == solver.CERT_TOL


def test_rolling_every_step_passes_the_equilibrium_certificate() -> None:
    S, W = 12, 6
    supply, ambient = series(S + W - 1, seed=7)
    r = solver.simulate_rolling(small_community(), window=W, steps=S, supply=supply, ambient=ambient)
    assert r.status == ("optimal",) * S
    assert r.certified.all() and r.all_certified
    assert r.worst_residual < 1e-8
    assert np.all(r.kkt_residual < 1e-8)
    assert np.all(r.prices >= 0.0)


def test_rolling_stitched_price_is_the_first_price_of_its_step() -> None:
    S, W = 9, 4
    supply, ambient = series(S + W - 1, seed=2)
    r = solver.simulate_rolling(small_community(), window=W, steps=S, supply=supply, ambient=ambient)
    assert r.prices.shape == (S,) and r.window_prices.shape == (S, W)
    assert np.array_equal(r.prices, r.window_prices[:, 0])
    assert r.steps == S and r.window == W
    assert r.to_dict()["prices"] == r.window_prices[:, 0].tolist()


@pytest.mark.parametrize(
    ("kwargs", "field", "words"),
    [
        ({"window": 0, "steps": 3}, "window", "window must be a positive integer"),
        ({"window": 3, "steps": 0}, "steps", "steps must be a positive integer"),
        ({"window": 2.5, "steps": 3}, "window", "window"),
        ({"window": 4, "steps": 5, "short": "supply"}, "supply", "S + W − 1 = 5 + 4 − 1 = 8"),
        ({"window": 4, "steps": 5, "short": "ambient"}, "ambient", "at least"),
    ],
)
def test_rolling_bad_input_names_the_field(kwargs: dict[str, Any], field: str, words: str) -> None:
    kwargs = dict(kwargs)
    short = kwargs.pop("short", None)
    supply, ambient = series(8)
    if short == "supply":
        supply["h1"] = supply["h1"][:7]
    if short == "ambient":
        ambient["h0"] = ambient["h0"][:7]
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.simulate_rolling(small_community(), supply=supply, ambient=ambient, **kwargs)
    assert info.value.field == field
    assert words in str(info.value)
    if short is not None:
        assert info.value.agent == ("h1" if short == "supply" else "h0")


def test_rolling_unknown_agent_in_series_is_refused() -> None:
    with pytest.raises(solver.InvalidMarketError, match="not in the market: h9") as info:
        solver.simulate_rolling(small_community(), window=2, steps=2, supply={"h9": [1.0, 1.0, 1.0]})
    assert info.value.field == "supply"


def test_rolling_step_error_names_the_step() -> None:
    """Assumption 1 is checked on every window, and the message says which step failed."""
    supply, ambient = series(6)
    for name in supply:
        supply[name] = np.array([1.0, 1.0, 1.0, 0.0, 1.0, 1.0]) * (name == "grid")
    with pytest.raises(solver.InvalidMarketError, match=r"step 1 \(intervals 1\.\.3\).*Assumption 1") as info:
        solver.simulate_rolling(small_community(), window=3, steps=4, supply=supply, ambient=ambient)
    assert info.value.rule == "assumption_1"
