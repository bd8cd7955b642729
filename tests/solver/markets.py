"""Seeded random well-posed markets for property tests."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

import solver
from tests.solver.fields import as_field


def random_spd(rng: np.random.Generator, k: int, lo: float = 0.5, hi: float = 3.0) -> NDArray[np.float64]:
    Qm: NDArray[np.float64]  # numpy types qr's factors of a float matrix as arrays of any dtype
    Qm, _ = np.linalg.qr(rng.standard_normal((k, k)))
    return (Qm * rng.uniform(lo, hi, size=k)) @ Qm.T


def random_market(
    seed: int,
    *,
    n: int = 4,
    N: int = 8,
    shapes: tuple[tuple[int, int], ...] = ((3, 2),),
    supply_scale: float = 1.0,
    price_threshold: float | None = 20.0,
) -> solver.Market:
    """n agents with random stable-ish dynamics, SPD weights and positive total supply."""
    rng = np.random.default_rng(seed)
    agents = []
    for i in range(n):
        d, m = shapes[i % len(shapes)]
        A = rng.standard_normal((d, d))
        A *= rng.uniform(0.5, 1.1) / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
        agents.append(
            solver.Agent(
                name=f"a{i}",
                A=A,
                B=rng.standard_normal((d, m)),
                H=random_spd(rng, m),
                R=random_spd(rng, m, 0.1, 1.0),
                Q=as_field(float(rng.uniform(0.05, 1.0))),
                x0=rng.uniform(-5, 5, size=d),
                supply=supply_scale * rng.uniform(0.0, 1.0, size=N) + 0.05,
            )
        )
    return solver.Market(agents=tuple(agents), horizon=N, price_threshold=price_threshold)


#: the grid connections of :func:`random_grid`: which side, and its limits
GRID_KINDS = (
    "import",  # unlimited import, no export
    "export",  # unlimited export, no import
    "both",  # unlimited both ways
    "import_limited",  # finite positive import limits, no export
    "export_limited",  # finite positive export limits, no import
    "both_limited",  # finite positive limits both ways
    "mixed",  # per interval: 0, finite or unlimited, each way
)


def random_grid(seed: int, N: int, price_scale: float, kind: str) -> solver.GridConnection:
    """A seeded grid connection over N intervals of the given kind (GRID_KINDS).

    π_t ~ U(0.1, 1.5)·price_scale (so the import caps some prices and not others), ρ_t a
    random fraction of π_t (negative at a few intervals), limits ~ U(0, 1.2) energy units.
    """
    rng = np.random.default_rng(10_000 + seed)
    pi = rng.uniform(0.1, 1.5, N) * price_scale
    rho = pi * rng.uniform(0.0, 0.9, N)
    rho[rng.random(N) < 0.2] -= 0.05 * price_scale
    zeros, unlimited = np.zeros(N), np.full(N, np.inf)
    finite = rng.uniform(0.02, 1.2, size=(2, N))
    G, E = {
        "import": (unlimited, zeros),
        "export": (zeros, unlimited),
        "both": (unlimited, unlimited),
        "import_limited": (finite[0], zeros),
        "export_limited": (zeros, finite[1]),
        "both_limited": (finite[0], finite[1]),
        "mixed": tuple(np.choose(rng.integers(0, 3, N), [zeros, f, unlimited]) for f in finite),
    }[kind]
    return solver.GridConnection(import_price=pi, export_price=rho, import_limit=G, export_limit=E)


def ill_conditioned_agent(
    seed: int, *, N: int = 18, d: int = 3, m: int = 3, cond: float = 8e7, supply_scale: float = 1.0
) -> solver.Market:
    """One agent whose H has eigenvalues geometric from 1 to ``cond`` in a random orthogonal basis.

    The audit's class (issue 13, point 3): d(λ) is accurate only to ~1e-10 of its terms while
    the gradient Σh − C still is, so an Armijo test on d rejects correct Newton steps.
    """
    rng = np.random.default_rng(seed)
    V, _ = np.linalg.qr(rng.standard_normal((m, m)))
    H = (V * np.geomspace(1.0, cond, m)) @ V.T
    W, _ = np.linalg.qr(rng.standard_normal((m, m)))
    R = (W * rng.uniform(0.1, 1.0, m)) @ W.T
    A = rng.standard_normal((d, d))
    A *= rng.uniform(0.5, 1.1) / np.max(np.abs(np.linalg.eigvals(A)))
    agent = solver.Agent(
        name="ill",
        A=A,
        B=rng.standard_normal((d, m)),
        H=0.5 * (H + H.T),
        R=0.5 * (R + R.T),
        Q=as_field(float(rng.uniform(0.05, 1))),
        x0=rng.uniform(-5, 5, d),
        supply=supply_scale * (rng.uniform(0, 1, N) + 0.05),
    )
    return solver.Market(agents=(agent,), horizon=N)


def agent_json(agent: solver.Agent) -> dict[str, object]:
    """An agent with Q = q·I as the JSON of a scenario file or an API registration: name, A, B, H, R,
    q, x0 and its supply (the API takes the supply as a forecast instead)."""
    return {
        "name": agent.name,
        "A": agent.A.tolist(),
        "B": agent.B.tolist(),
        "H": agent.H.tolist(),
        "R": agent.R.tolist(),
        "q": float(agent.Q[0, 0]),
        "x0": agent.x0.tolist(),
        "supply": agent.supply.tolist(),
    }


def tracking_market(seed: int, *, n: int = 6, N: int = 8, price_threshold: float = 1.0) -> solver.Market:
    """n tracking agents (x̄ ≠ 0, offsets making x̄ an equilibrium) on a tight supply: λ̄*(δ) need not be monotone."""
    rng = np.random.default_rng(seed)
    agents = []
    for i in range(n):
        d, m = 2, 2
        A = rng.standard_normal((d, d))
        A *= rng.uniform(0.5, 1.0) / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
        B = rng.standard_normal((d, m))
        x_ref = rng.uniform(-2, 2, d)
        u0 = rng.uniform(-1.0, 1.0, m) * 0.4
        agents.append(
            solver.Agent(
                name=f"a{i}",
                A=A,
                B=B,
                H=random_spd(rng, m),
                R=random_spd(rng, m, 0.1, 1.0),
                Q=as_field(0.1),
                x0=rng.uniform(-5, 5, d),
                supply=rng.uniform(0, 1, N) * 0.3 + 0.1,
                x_ref=x_ref,
                offset=(np.eye(d) - A) @ x_ref - B @ u0,
            )
        )
    return solver.Market(agents=tuple(agents), horizon=N, price_threshold=price_threshold)
