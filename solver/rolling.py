"""Receding-horizon (rolling) operation of a market, offline.

The community is operated interval by interval.  At step s = 0..S−1 the market is cleared
over the window of W intervals s..s+W−1 (eq. ``opt_social_DLD_1`` with horizon W, the
terminal cost φ_i of Assumption 2 at the end of the window) with

* the series sliced to the window: a_i(s..s+W−1) and, for tracking agents, c_i(s..s+W−1);
* the initial state x_i(0) of the window equal to the carried state x_i(s).

Only the first interval is committed: the price λ_s = λ*_0 of step s's clearing and the inputs
u_i(s) = u_i*(0).  The state carried to step s+1 is the state that clearing predicts for its
second interval, x_i(s+1) = x_i*(1) = A_i x_i(s) + B_i u_i(s) + c_i(s) (state carried over; with
exact series nothing else moves the state).

Prices: λ_s ≥ 0 is the multiplier of the balance constraint Σ_i e_i = 0 at interval s (the
sign convention of :mod:`solver.result`), in currency per unit of resource — currency/kWh in
the community microgrid.  A seller (e_i > 0) receives λ_s e_i(s).

Series cover the whole simulated period: index 0 is the first interval of step 0, and every
series needs at least L = S + W − 1 values (step S−1 reaches interval S+W−2).  A grid
connection (docs/grid.md) is such a series too: each step clears with the connection's
slice for its window (prices and limits of intervals s..s+W−1).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from .clearing import DEFAULT_ENGINE, aligned_prices
from .dispatch import clear
from .errors import InvalidMarketError, NumericalError
from .grid import GridConnection
from .model import Agent, FloatArray, Market
from .outcomes import RollingResult
from .result import Certificate
from .validation import as_array


def _count(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidMarketError(f"{name} must be a positive integer, got {value!r}", field=name, rule="range")
    return int(value)


def _check_names(series: Mapping[str, Any] | None, names: set[str], field: str) -> Mapping[str, Any]:
    if series is None:
        return {}
    unknown = sorted(set(series) - names)
    if unknown:
        raise InvalidMarketError(
            f"{field} names agent(s) not in the market: {', '.join(unknown)}", field=field, rule="unknown_agent"
        )
    return series


def _long_enough(values: FloatArray, L: int, *, agent: str, field: str, window: int, steps: int) -> FloatArray:
    if values.shape[0] < L:
        raise InvalidMarketError(
            f"agent '{agent}': {field} must have at least S + W − 1 = {steps} + {window} − 1 = {L} values "
            f"(one per interval of the simulated period), got {values.shape[0]}",
            agent=agent,
            field=field,
            rule="length",
        )
    return np.asarray(values[:L])


def _offsets(
    agent: Agent,
    L: int,
    *,
    offset: Mapping[str, Any],
    ambient: Mapping[str, Any],
    window: int,
    steps: int,
) -> FloatArray | None:
    """c_i(t) for t < L as an (L, d) array; a constant d-vector when the agent's own is one; None without."""
    name = agent.name
    if name in offset and name in ambient:
        raise InvalidMarketError(
            f"agent '{name}': give offset or ambient, not both", agent=name, field="ambient", rule="unknown_field"
        )
    if name in ambient:
        if agent.d != 1:
            raise InvalidMarketError(
                f"agent '{name}': ambient needs a first-order building (d = 1), got d = {agent.d}",
                agent=name,
                field="ambient",
                rule="shape",
            )
        theta = as_array(ambient[name], agent=name, name="ambient", ndim=1)
        a = float(agent.A[0, 0])
        return (1.0 - a) * _long_enough(theta, L, agent=name, field="ambient", window=window, steps=steps)[:, None]
    if name in offset:
        c = as_array(offset[name], agent=name, name="offset", ndim=int(np.ndim(offset[name])))
        if c.ndim == 1 and agent.d == 1:
            c = c[:, None]
        if c.ndim != 2 or c.shape[1] != agent.d:
            raise InvalidMarketError(
                f"agent '{name}': offset must be one d-vector (d = {agent.d}) per interval",
                agent=name,
                field="offset",
                rule="shape",
            )
        return _long_enough(c, L, agent=name, field="offset", window=window, steps=steps)
    if agent.offset is None or agent.offset.ndim == 1:
        return agent.offset
    return _long_enough(agent.offset, L, agent=name, field="offset", window=window, steps=steps)


def simulate_rolling(
    market: Market,
    *,
    window: int,
    steps: int,
    supply: Mapping[str, Any] | None = None,
    ambient: Mapping[str, Any] | None = None,
    offset: Mapping[str, Any] | None = None,
    engine: str | None = None,
    grid: GridConnection | None = None,
    warm_start: bool = True,
) -> RollingResult:
    """Operate ``market`` for S = ``steps`` intervals, clearing a window of W = ``window`` each step.

    ``market`` gives the agents (A_i, B_i, H_i, R_i, Q_i, x̄_i), their initial states x_i(0)
    and λ†; its horizon and, where a series is given, its supply and offsets are not used.
    Series (agent name → values, index 0 = the first simulated interval, ≥ S + W − 1 values):

    * ``supply``: a_i(t) (kWh per interval); an agent without one uses its own ``supply``;
    * ``ambient``: θ_i(t) (°C) for a building (:func:`solver.building_agent`, d = 1): its drift
      is c_i(t) = (1 − a_i) θ_i(t) with a_i = A_i, as in the building's model;
    * ``offset``: c_i(t) directly, one d-vector (or, for d = 1, one number) per interval.

    An agent with neither keeps its own offset (a constant one, or a per-interval one long
    enough).  ``grid``: the grid connection over the simulated period (≥ S + W − 1 values;
    default the market's own, which then must cover the period); step s clears with its
    slice s..s+W−1.  Each step's market is validated as any market (Assumption 1 on the window);
    an error names the step.  Raises :class:`InvalidMarketError` naming the field for
    ``window``/``steps`` < 1 or a series shorter than S + W − 1, and re-raises a step's
    :class:`NumericalError` with the step in the message.

    With ``warm_start`` step s ≥ 1 starts the Newton engine from step s−1's prices of the same
    intervals (:func:`solver.clearing.aligned_prices`: its window shifted by one, its last price
    held for the new interval); without, every step starts cold (λ⁰ = 0).  Either way each step
    is the same equilibrium to the engine's tolerance; ``iterations`` says what it cost.

    Each step's verdict is its clearing's own certificate (:func:`solver.certify`,
    ``ClearingResult.certificate``): ``certificates[s]``, ``certified[s]`` and
    ``certificate_residual[s]`` (its largest per-interval residual) — there is no other.
    """
    W = _count(window, "window")
    S = _count(steps, "steps")
    L = S + W - 1
    agents = market.agents
    names = {a.name for a in agents}
    supply_in = _check_names(supply, names, "supply")
    ambient_in = _check_names(ambient, names, "ambient")
    offset_in = _check_names(offset, names, "offset")
    A_supply = np.empty((len(agents), L))
    offsets: list[FloatArray | None] = []
    for i, a in enumerate(agents):
        own = supply_in.get(a.name, a.supply)
        values = np.atleast_1d(as_array(own, agent=a.name, name="supply", ndim=int(np.ndim(own))))
        A_supply[i] = _long_enough(values, L, agent=a.name, field="supply", window=W, steps=S)
        offsets.append(_offsets(a, L, offset=offset_in, ambient=ambient_in, window=W, steps=S))
    connection = market.grid if grid is None else grid
    if connection is not None and connection.horizon < L:
        raise InvalidMarketError(
            f"grid.import_price must have at least S + W − 1 = {S} + {W} − 1 = {L} values (one per interval "
            f"of the simulated period), got {connection.horizon}",
            field="grid.import_price",
            rule="length",
        )

    window_prices = np.empty((S, W))
    inputs = {a.name: np.empty((S, a.m)) for a in agents}
    states = {a.name: np.empty((S + 1, a.d)) for a in agents}
    for a in agents:
        states[a.name][0] = a.x0
    demand, supplied = np.empty(S), np.empty(S)
    status: list[str] = []
    iterations = np.empty(S, dtype=np.int64)
    kkt = np.empty(S)
    certificates: list[Certificate] = []
    t0 = time.perf_counter()
    for s in range(S):
        where = f"step {s} (intervals {s}..{s + W - 1})"
        try:
            step_market = Market(
                agents=tuple(
                    replace(
                        a,
                        x0=states[a.name][s],
                        supply=A_supply[i, s : s + W],
                        offset=c if c is None or c.ndim == 1 else c[s : s + W],
                    )
                    for i, (a, c) in enumerate(zip(agents, offsets, strict=True))
                ),
                horizon=W,
                price_threshold=market.price_threshold,
                grid=None if connection is None else connection.window(s, s + W),
            )
            hint = aligned_prices(window_prices[s - 1], 1, W) if warm_start and s > 0 else None
            r = clear(step_market, engine=engine, initial_prices=hint)
        except InvalidMarketError as exc:
            raise InvalidMarketError(f"{where}: {exc}", agent=exc.agent, field=exc.field, rule=exc.rule) from exc
        except NumericalError as exc:
            raise NumericalError(f"{where}: {exc}", status=exc.status) from exc
        window_prices[s] = r.prices
        for out in r.agents:
            inputs[out.name][s] = out.inputs[0]
            states[out.name][s + 1] = out.states[1]
        demand[s], supplied[s] = r.demand[0], r.supply[0]
        status.append(r.solver.status)
        iterations[s] = r.solver.iterations
        kkt[s] = r.kkt.max
        certificates.append(r.certificate)
    seconds = time.perf_counter() - t0
    return RollingResult(
        prices=window_prices[:, 0].copy(),
        window_prices=window_prices,
        inputs=inputs,
        states=states,
        demand=demand,
        supply=supplied,
        status=tuple(status),
        iterations=iterations,
        kkt_residual=kkt,
        certificates=tuple(certificates),
        window=W,
        engine=engine or DEFAULT_ENGINE,
        seconds=seconds,
        price_threshold=market.price_threshold,
    )
