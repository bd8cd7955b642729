"""Seeded market classes for the engine's step-rule battery and kernel measurements (issue 15).

Every agent tracks a reference x̄ against a daily drift c(t) (so it draws resource at every
interval) from a random initial state, as in bench/markets.py; the supply is set interval by
interval as a factor of the demand at λ = 0 (the balance binds where the factor is below one).

Classes (``CLASSES``):

* ``slack`` — the slack-heavy class of issue 15: supply a small fraction (5–30 %) of the λ = 0
  demand in the first quarter of the intervals, far above it (3–10×) later;
* ``slack_stiff`` — the ``slack`` supply over agents with slow dynamics (spectral radius of A
  0.95–1) and a heavy state weight (Q 10–100): shifting demand in time is costly, so the
  intervals are strongly coupled;
* ``bind30``, ``bind80``, ``bind100`` — factor 0.6–0.95 at about 30 / 80 / 100 % of the
  intervals (random), 1.05–1.5 elsewhere (``bind80`` is the bench's class);
* ``mixed`` — the ``bind80`` supply over agents of shapes (3, 2), (2, 1), (4, 3), (1, 1), (2, 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

import solver
from solver.lq import build
from solver.riccati import best_response, resource_use

CLASSES = ("slack", "slack_stiff", "bind30", "bind80", "bind100", "mixed")

MIXED_SHAPES = ((3, 2), (2, 1), (4, 3), (1, 1), (2, 3))


def _spd(rng: np.random.Generator, k: int, lo: float, hi: float) -> NDArray[np.float64]:
    Qm: NDArray[np.float64]  # numpy types qr's factors of a float matrix as arrays of any dtype
    Qm, _ = np.linalg.qr(rng.standard_normal((k, k)))
    return (Qm * rng.uniform(lo, hi, size=k)) @ Qm.T


def _factor(rng: np.random.Generator, kind: str, N: int) -> np.ndarray:
    """Supply over λ = 0 demand, per interval, for the class ``kind``."""
    if kind in ("slack", "slack_stiff"):
        early = np.arange(N) < max(1, N // 4)
        return np.where(early, rng.uniform(0.05, 0.3, size=N), rng.uniform(3.0, 10.0, size=N))
    binding = {"bind30": 0.3, "bind80": 0.8, "mixed": 0.8, "bind100": 1.0}[kind]
    return np.where(rng.uniform(size=N) < binding, rng.uniform(0.6, 0.95, size=N), rng.uniform(1.05, 1.5, size=N))


def battery_market(
    kind: str, seed: int, *, n: int = 8, N: int = 24, price_threshold: float | None = None
) -> solver.Market:
    """A seeded market of class ``kind`` (``CLASSES``): n tracking agents over N intervals."""
    rng = np.random.default_rng(seed)
    shapes = MIXED_SHAPES if kind == "mixed" else ((3, 2),)
    radius, weight = ((0.95, 1.0), (10.0, 100.0)) if kind == "slack_stiff" else ((0.5, 1.05), (0.05, 1.0))
    day = np.sin(2.0 * np.pi * np.arange(N) / max(N, 1))
    specs = []
    for i in range(n):
        d, m = shapes[i % len(shapes)]
        A = rng.standard_normal((d, d))
        A *= rng.uniform(*radius) / max(1e-9, float(np.max(np.abs(np.linalg.eigvals(A)))))
        B = rng.standard_normal((d, m))
        xr = rng.uniform(-1.0, 1.0, size=d)
        ub = rng.uniform(0.2, 1.0, size=m) * rng.choice([-1.0, 1.0], size=m)
        c = (xr - A @ xr)[None, :] - (ub[None, :] * (1.0 + 0.4 * day[:, None])) @ B.T
        specs.append(
            {
                "A": A,
                "B": B,
                "H": _spd(rng, m, 0.5, 2.0),
                "R": _spd(rng, m, 0.1, 1.0),
                "Q": float(rng.uniform(*weight)),
                "x0": xr + rng.uniform(-2.0, 2.0, size=d),
                "x_ref": xr,
                "offset": c,
            }
        )

    def make(supply: np.ndarray) -> solver.Market:
        agents = [solver.Agent(name=f"a{i}", supply=supply[i], **s) for i, s in enumerate(specs)]
        return solver.Market(agents=tuple(agents), horizon=N, price_threshold=price_threshold)

    problem = build(make(np.ones((n, N))))
    br = best_response(problem, np.zeros(N))
    demand = np.zeros(N)
    for g in problem.groups:
        demand += resource_use(g, np.array([br[int(i)][1] for i in g.index])).sum(axis=0)
    share = rng.dirichlet(np.ones(n), size=N).T  # (n, N), columns sum to one
    return make(share * (_factor(rng, kind, N) * demand)[None, :])
