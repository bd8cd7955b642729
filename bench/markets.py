"""Seeded random well-posed markets for the benchmarks, in three classes (:data:`CLASSES`).

Each agent tracks a reference x̄ against a daily drift c(t) (so it needs resource at every
interval) from a random initial state.  The supply is set, interval by interval, to a
multiple of the unconstrained demand (the demand at λ = 0):

* ``binding``: d = 3, m = 2; 0.6–0.95 of it at about 80 % of the intervals (the balance binds
  there), 1.05–1.5 elsewhere — λ = 0 is near the answer (issue 5's class);
* ``slack-heavy``: d = 3, m = 2; 0.01–0.05 of it in the first quarter of the horizon and 10–50×
  it afterwards, so only about a quarter of the intervals bind (issue 15's class: the first
  Newton step from λ = 0 prices every interval);
* ``mixed-shape``: agents of mixed shapes (d, m) with d ≤ 6, m ≤ 4, supplied as ``binding``.
"""

from __future__ import annotations

import numpy as np

import solver
from solver.lq import build
from solver.riccati import best_response, resource_use

#: every bench script (and each child process of bench_scaling) imports this module first: the
#: compiled kernels, when numba is installed, are compiled or loaded from its cache here, and
#: malloc keeps freed memory for reuse (solver.allocator), as a worker's solve process does
#: when it starts, so no timing includes the compilation; the cvxpy reference runs in the same
#: process, under the same allocator
ALLOCATOR = "freed memory retained" if solver.retain_freed_memory() else "system default"
KERNELS = "compiled (numba)" if solver.warm_kernels() else "numpy"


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
    shapes: tuple[tuple[int, int], ...] | None = None,
    profile: str = "binding",
) -> solver.Market:
    """n agents of shape (d, m) (or cycling through ``shapes``) over N intervals.

    ``profile`` ``"binding"``: the balance binds at about ``binding`` of the intervals;
    ``"slack"``: the slack-heavy supply of the module docstring.
    """
    rng = np.random.default_rng(seed)
    day = np.sin(2.0 * np.pi * np.arange(N) / max(N, 1))
    specs = []
    for i in range(n):
        if shapes is not None:
            d, m = shapes[i % len(shapes)]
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
    if profile == "slack":
        early = np.arange(N) < max(1, N // 4)
        factor = np.where(early, rng.uniform(0.01, 0.05, size=N), rng.uniform(10.0, 50.0, size=N))
    else:
        factor = np.where(rng.uniform(size=N) < binding, rng.uniform(0.6, 0.95, size=N), rng.uniform(1.05, 1.5, size=N))
    share = rng.dirichlet(np.ones(n), size=N).T  # (n, N), columns sum to one
    return make(share * (factor * demand)[None, :])


#: the mixed-shape class's agent shapes (d, m), d ≤ 6, m ≤ 4
MIXED_SHAPES = ((3, 2), (2, 1), (6, 4), (4, 3), (1, 1), (5, 2), (3, 3), (6, 1))


def market_of(kind: str, n: int, N: int, *, seed: int = 0, price_threshold: float | None = 20.0) -> solver.Market:
    """A market of class ``kind`` (one of :data:`CLASSES`)."""
    if kind == "binding":
        return random_market(n, N, seed=seed, price_threshold=price_threshold)
    if kind == "slack-heavy":
        return random_market(n, N, seed=seed, price_threshold=price_threshold, profile="slack")
    if kind == "mixed-shape":
        return random_market(n, N, seed=seed, price_threshold=price_threshold, shapes=MIXED_SHAPES)
    raise ValueError(f"unknown market class {kind!r}; choose one of {', '.join(CLASSES)}")


#: the market classes every benchmark reports
CLASSES = ("binding", "slack-heavy", "mixed-shape")
