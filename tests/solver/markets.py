"""Seeded random well-posed markets for property tests."""

from __future__ import annotations

import numpy as np

import solver


def random_spd(rng: np.random.Generator, k: int, lo: float = 0.5, hi: float = 3.0) -> np.ndarray:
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
                Q=float(rng.uniform(0.05, 1.0)),
                x0=rng.uniform(-5, 5, size=d),
                supply=supply_scale * rng.uniform(0.0, 1.0, size=N) + 0.05,
            )
        )
    return solver.Market(agents=tuple(agents), horizon=N, price_threshold=price_threshold)
