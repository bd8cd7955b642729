"""Why a price is above λ†: each interval priced above the affordability threshold, with its cause.

The cap δ_max of Section IV lowers prices by lowering the agents' preference weights q_i; it
cannot lower a price that something other than the agents' preferences sets.  For a clearing
λ* and every interval with λ*_t > λ† (up to :data:`THRESHOLD_RTOL`), the cause is

* ``tariff``: λ*_t = π_t > λ† (or ρ_t > λ†) within the certificate's band τ: the grid's import
  tariff (or feed-in price) sets the price, and no cap on q can lower it below π_t while the
  community imports;
* ``feeder_limit``: λ*_t > π_t: the import is at its limit G_t (the feeder binds) and the
  community's own balance sets a price above the tariff;
* ``tracking``: the price is set by the community's own balance, and the agents' references
  alone need more than its supply there, Σ_i h_i(ū_i(t)) = Σ_i ū_i(t)ᵀH_iū_i(t) > C(t) (ū_i the
  steady input that holds x̄_i, :func:`solver.lq.steady_inputs`).  In deviation variables the
  effort weight R_i pulls u_i towards ū_i whatever q_i, so as q → 0 the demand tends to
  Σ_i h_i(ū_i) (not to 0): where that exceeds C(t) the price stays positive at every cap;
* ``supply``: otherwise: the community's own supply C(t) is short of what the agents want at
  that interval (their transient from x(0)), which a smaller q does lower;
* ``terminal`` (at q → 0 only, :func:`solver.shaping.require_reachable`): with a terminal
  cost-to-go (:mod:`solver.terminal`) an agent whose A is unstable is stabilised beyond the
  window whatever q — P_i(λ̄) does not vanish as Q_i → 0 — so its effort, and the price, stay.

The sign convention is the solver's (:mod:`solver.result`): λ*_t ≥ 0 in currency per unit of
resource (kWh), paid by buyers.
"""

from __future__ import annotations

import numpy as np

from .lq import LQProblem
from .model import FloatArray
from .result import PRICE_TOL, OverThreshold

#: the causes, in the order of the module docstring
CAUSES = ("tariff", "feeder_limit", "tracking", "supply", "terminal")
#: a price counts as above λ† beyond this relative margin (the accuracy of a certified price,
#: as ``ClearingResult.within_threshold`` judges it)
THRESHOLD_RTOL = 1e-4


def reference_use(problem: LQProblem) -> FloatArray:
    """Σ_i ū_i(t)ᵀH_iū_i(t) per interval (T,): the resource the agents' references alone use."""
    use = np.zeros(problem.T)
    for g in problem.groups:
        use += np.einsum("ktm,kmn,ktn->t", g.ubar, g.H, g.ubar)
    return use


def above(price: float, threshold: float) -> bool:
    """λ > λ† beyond the accuracy of a certified price (:data:`THRESHOLD_RTOL`)."""
    return price > threshold * (1.0 + THRESHOLD_RTOL) + 1e-9


def over_threshold(problem: LQProblem, prices: FloatArray, threshold: float) -> tuple[OverThreshold, ...]:
    """Every interval with λ*_t above λ† and its cause (module docstring), in time order."""
    lam = np.asarray(prices, dtype=np.float64)
    out: list[OverThreshold] = []
    hot = [t for t in range(problem.T) if above(float(lam[t]), threshold)]
    if not hot:
        return ()
    use = reference_use(problem)
    grid = problem.grid
    band = 0.0
    if grid is not None:
        pi, rho = grid.import_price, grid.export_price
        band = PRICE_TOL * max(float(np.max(np.abs(pi))), float(np.max(np.abs(rho))), float(np.max(lam)))
    for t in hot:
        cause = "tracking" if use[t] > problem.supply[t] else "supply"
        if grid is not None:
            if abs(lam[t] - grid.import_price[t]) <= band or abs(lam[t] - grid.export_price[t]) <= band:
                cause = "tariff"
            elif lam[t] > grid.import_price[t]:
                cause = "feeder_limit"
        out.append(OverThreshold(t=t, price=float(lam[t]), cause=cause))
    return tuple(out)


__all__ = ["CAUSES", "THRESHOLD_RTOL", "OverThreshold", "above", "over_threshold", "reference_use"]
