"""Seeded random well-posed markets for the benchmarks (d = 3, m = 2 by default).

Each agent tracks a reference x̄ against a daily drift c(t) (so it needs resource at every
interval) from a random initial state.  The supply is set, interval by interval, to a
fraction of the unconstrained demand (the demand at λ = 0): below one at most intervals so
that the balance binds there, above one at the others.
"""

from __future__ import annotations

import numpy as np

import solver
from solver.lq import build
from solver.riccati import best_response, resource_use


def _spd(rng: np.random.Generator, k: int, lo: float, hi: float) -> np.ndarray:
    Qm, _ = np.linalg.qr(rng.standard_normal((k, k)))
    return (Qm * rng.uniform(lo, hi, size=k)) @ Qm.T


def random_market(
    n: int,
    N: int,
    *,
    seed: int = 0,
    d: int = 3,
    m: int = 2,
    binding: float = 0.8,
    price_threshold: float | None = 20.0,
) -> solver.Market:
    """n agents of shape (d, m) over N intervals; the balance binds at about ``binding`` of them."""
    rng = np.random.default_rng(seed)
    day = np.sin(2.0 * np.pi * np.arange(N) / max(N, 1))
    specs = []
    for _ in range(n):
        A = rng.standard_normal((d, d))
        A *= rng.uniform(0.5, 1.05) / max(1e-9, float(np.max(np.abs(np.linalg.eigvals(A)))))
        B = rng.standard_normal((d, m))
        xr = rng.uniform(-1.0, 1.0, size=d)
        ub = rng.uniform(0.2, 1.0, size=m) * rng.choice([-1.0, 1.0], size=m)
        # drift c(t) such that x̄ = A x̄ + B ū(t) + c(t) with ū(t) = ū (1 + 0.4 sin(2πt/N))
        c = (xr - A @ xr)[None, :] - (ub[None, :] * (1.0 + 0.4 * day[:, None])) @ B.T
        specs.append(
            {
                "A": A,
                "B": B,
                "H": _spd(rng, m, 0.5, 2.0),
                "R": _spd(rng, m, 0.1, 1.0),
                "Q": float(rng.uniform(0.05, 1.0)),
                "x0": xr + rng.uniform(-2.0, 2.0, size=d),
                "x_ref": xr,
                "offset": c,
            }
        )

    def make(supply: np.ndarray) -> solver.Market:
        agents = [solver.Agent(name=f"a{i}", supply=supply[i], **s) for i, s in enumerate(specs)]
        return solver.Market(agents=tuple(agents), horizon=N, price_threshold=price_threshold)

    probe = make(np.ones((n, N)))
    problem = build(probe)
    br = best_response(problem, np.zeros(N))
    demand = np.zeros(N)
    for g in problem.groups:
        demand += resource_use(g, np.array([br[int(i)][1] for i in g.index])).sum(axis=0)
    factor = np.where(rng.uniform(size=N) < binding, rng.uniform(0.6, 0.95, size=N), rng.uniform(1.05, 1.5, size=N))
    share = rng.dirichlet(np.ones(n), size=N).T  # (n, N), columns sum to one
    return make(share * (factor * demand)[None, :])
