"""The audit's market classes (issue 13): seeded generators for the battery of tests/solver/test_audit.py.

Each class stresses one thing the audit found: sizes (n 1–50, N 1–48), mixed shapes (d ≤ 6,
m ≤ 4), unstable and non-normal A, ill-conditioned H and R (cond to 1e8), supply from 1e-3 to
1e6, an interval with almost no supply, slack-heavy and all-binding supply, tracking, and a
grid connection.  The supply is set against each market's own demand at λ = 0, so the share of
binding intervals is what the class says, whatever the agents.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

import solver
from solver.lq import build
from solver.riccati import best_response, resource_use
from tests.solver.fields import as_field
from tests.solver.markets import random_grid, random_spd

CLASSES = (
    "single",
    "many",
    "long",
    "one_interval",
    "mixed_shapes",
    "unstable",
    "non_normal",
    "cond_h",
    "cond_r",
    "supply_tiny",
    "supply_huge",
    "tiny_interval",
    "slack_heavy",
    "all_binding",
    "tracking",
    "money_small",
    "grid",
)


def _spd_cond(rng: np.random.Generator, k: int, cond: float) -> NDArray[np.float64]:
    V: NDArray[np.float64]  # numpy types qr's factors of a float matrix as arrays of any dtype
    V, _ = np.linalg.qr(rng.standard_normal((k, k)))
    M = (V * np.geomspace(1.0, cond, k)) @ V.T
    return 0.5 * (M + M.T)


def _agent(
    rng: np.random.Generator,
    i: int,
    d: int,
    m: int,
    N: int,
    *,
    radius: tuple[float, float] = (0.5, 1.05),
    non_normal: bool = False,
    cond_h: float | None = None,
    cond_r: float | None = None,
    tracking: bool = False,
) -> solver.Agent:
    if non_normal:  # a Jordan-like block: eigenvalues inside the unit circle, a large off-diagonal
        A = np.diag(rng.uniform(0.3, 0.9, d)) + np.diag(rng.uniform(2.0, 8.0, d - 1), 1) if d > 1 else np.eye(1) * 0.8
    else:
        A = rng.standard_normal((d, d))
        A *= rng.uniform(*radius) / max(1e-9, float(np.max(np.abs(np.linalg.eigvals(A)))))
    B = rng.standard_normal((d, m))
    H = _spd_cond(rng, m, cond_h) if cond_h else random_spd(rng, m)
    R = _spd_cond(rng, m, cond_r) * 0.1 if cond_r else random_spd(rng, m, 0.1, 1.0)
    extra: dict[str, np.ndarray] = {}
    if tracking:
        x_ref = rng.uniform(-2, 2, d)
        extra = {"x_ref": x_ref, "offset": (np.eye(d) - A) @ x_ref - B @ (rng.uniform(-1, 1, m) * 0.4)}
    return solver.Agent(
        name=f"a{i}",
        A=A,
        B=B,
        H=H,
        R=R,
        Q=as_field(float(rng.uniform(0.05, 1.0))),
        x0=rng.uniform(-5, 5, d),
        supply=np.ones(N),
        **extra,
    )


def _demand_at_zero(market: solver.Market) -> np.ndarray:
    problem = build(market)
    demand = np.zeros(problem.T)
    responses = best_response(problem, np.zeros(problem.T))
    for g in problem.groups:
        U = np.array([responses[int(i)][1] for i in g.index])
        demand += resource_use(g, U).sum(axis=0)
    return demand


def _with_supply(market: solver.Market, total: np.ndarray) -> solver.Market:
    """The market with total supply C(t) = ``total``, split evenly over the agents."""
    n = market.n
    agents = tuple(replace(a, supply=np.asarray(total, dtype=float) / n) for a in market.agents)
    return replace(market, agents=agents)


def audit_market(kind: str, seed: int) -> solver.Market:
    """A seeded market of class ``kind`` (:data:`CLASSES`)."""
    rng = np.random.default_rng(hash((kind, seed)) % 2**32 if False else 7919 * seed + CLASSES.index(kind))
    shapes: tuple[tuple[int, int], ...]
    n, N, shapes = 4, 12, ((3, 2),)
    opts: dict[str, object] = {}
    share = rng.uniform(0.4, 0.9, N)  # supply as a share of the λ = 0 demand
    if kind == "single":
        n, N = 1, int(rng.integers(2, 49))
        share = rng.uniform(0.4, 0.9, N)
    elif kind == "many":
        n, N = 50, 12
    elif kind == "long":
        n, N = 5, 48
        share = rng.uniform(0.4, 1.4, N)
    elif kind == "one_interval":
        N = 1
        share = rng.uniform(0.3, 0.9, 1)
    elif kind == "mixed_shapes":
        shapes = tuple((int(rng.integers(1, 7)), int(rng.integers(1, 5))) for _ in range(4))
        n = 6
    elif kind == "unstable":
        opts["radius"] = (1.2, 1.8)
    elif kind == "non_normal":
        opts["non_normal"] = True
    elif kind == "cond_h":
        opts["cond_h"] = 10.0 ** rng.uniform(6, 8)
        n = 2
    elif kind == "cond_r":
        opts["cond_r"] = 10.0 ** rng.uniform(6, 8)
        n = 2
    elif kind == "tiny_interval":
        share[int(rng.integers(0, N))] = 1e-11
    elif kind == "slack_heavy":
        share = np.where(np.arange(N) < N // 4, rng.uniform(0.05, 0.3, N), rng.uniform(3.0, 10.0, N))
    elif kind == "all_binding":
        share = rng.uniform(0.2, 0.6, N)
    elif kind == "tracking":
        opts["tracking"] = True
        shapes = ((2, 2),)
    agents = tuple(
        _agent(rng, i, *shapes[i % len(shapes)], N, **opts)  # type: ignore[arg-type]
        for i in range(n)
    )
    market = solver.Market(agents=agents, horizon=N, price_threshold=None)
    demand = _demand_at_zero(market)
    market = _with_supply(market, share * np.maximum(demand, 1e-9 * max(float(np.max(demand)), 1e-300)))
    if kind in ("supply_tiny", "supply_huge"):  # the same market in another unit of energy (H, C scaled)
        f = 1e-3 if kind == "supply_tiny" else 1e6
        market = replace(market, agents=tuple(replace(a, H=a.H * f, supply=a.supply * f) for a in market.agents))
    if kind == "money_small":  # Q, R in a unit of money 1e-7 the size: prices scale, nothing else may change
        market = replace(market, agents=tuple(replace(a, Q=a.Q * 1e-7, R=a.R * 1e-7) for a in market.agents))
    if kind == "grid":
        scale = max(solver.clear(market).max_price, 1e-9)
        market = market.with_grid(random_grid(seed, N, scale, ("both_limited", "mixed", "import")[seed % 3]))
    return market
