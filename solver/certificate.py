"""``certify(market, prices)``: is a price vector a competitive equilibrium?  A verdict that can fail.

The check is of the prices, not of the engine that produced them.  Given any λ (length T),
each agent's own optimum at λ is recomputed from scratch (Definition 1 (i): the backward
Riccati recursion of :func:`solver.riccati.best_response`, a different code from the
engine's), giving the demand D_t = Σ_i h_i(u_i^BR(t)).  With a grid connection the import
g_t and export y_t are those the prices imply (:func:`solver.equilibrium.grid_flows`:
g_t = G_t above π_t, 0 below, the deficit left (clipped to [0, G_t]) at π_t; y_t likewise at
ρ_t), so the available supply is S_t = C(t) + g_t − y_t (S_t = C(t) without a grid).  Then,
at every interval t and relative to that interval's own scale

    s_t = max(C(t), D_t, g_t, y_t)           (never max_t C(t): a tiny C(t) is its own scale)

the certificate computes (Proposition 1, Lemma 5, Proposition 2):

* ``primal``          (D_t − S_t)⁺ / s_t — the balance Σ_i h_i(t) ≤ C(t) + g_t − y_t;
* ``complementarity`` min((S_t − D_t)⁺, λ_t |∂D_t/∂λ_t|) / s_t — the complementarity of
  Proposition 2 in the units of the balance: unused supply is allowed only where the price
  is zero to first order, i.e. where setting λ_t to 0 would move the demand D_t by at most
  the tolerance (|∂D_t/∂λ_t| = 2 Σ_i M_i,tt, the diagonal of the dual Hessian, recomputed
  here).  This is relative to the interval and free of the unit of money: a market whose
  prices are all 1e-7 is checked like one whose prices are 1 (no absolute floor), and a
  rounding-level price on a slack interval is not mistaken for a positive one.  Where no
  demand responds at all (∂D_t/∂λ_t = 0, e.g. every agent at rest) the price counts as
  positive from τ = :data:`PRICE_TOL` of the largest |λ_s| on;
* ``sign``            min(1, λ_t⁻ |∂D_t/∂λ_t| / s_t) (the same first-order effect; λ_t⁻/(τ max|λ|)
  where nothing responds) — λ ≥ 0;
* ``price_bound``     with unlimited import (G_t = ∞) (λ_t − π_t)⁺ / max(|π_t|, |λ_t|), with
  unlimited export (E_t = ∞) (ρ_t − λ_t)⁺ / max(|ρ_t|, |λ_t|) — the box of the dual.

λ_t is "at" π_t (or ρ_t) within τ · max(|π_t|, |ρ_t|, max_s λ_s).  ``certified`` holds when
every residual at every interval is at most ``tol`` (default :data:`CERT_TOL`) and λ is
finite.  The tolerance comes from the engine's stopping rule: the Newton engine stops when
its projected-gradient residual is at most KKT_TOL = 1e-10 of its energy scale
(:mod:`solver.engine`), so its prices certify with residuals of order 1e-10 (reported in
``max_residual``); the certificate accepts up to CERT_TOL = 1e5 · KKT_TOL = 1e-5, which
admits the reference engine (:mod:`solver.welfare`: Clarabel's interior-point duals are
accurate to about 1e-6 relative, measured on the test battery) and the rounding difference
between two Riccati codes on ill-conditioned agents, and nothing coarser.  A forged λ — zero
on a binding market, scaled, or moved at one interval — moves the demand by O(1) of its
own interval's scale and is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .engine import KKT_TOL
from .errors import InvalidMarketError
from .lq import LQProblem, build
from .model import FloatArray, Market
from .riccati import backward, resource_use, rollout

#: the certificate's tolerance on every per-interval residual: 1e5 × the engine's KKT_TOL
CERT_TOL = 1e5 * KKT_TOL
#: band around π_t, ρ_t; and where no demand responds, the fraction of max |λ| from which a price counts
PRICE_TOL = 1e-6

#: the rules, in the order they are reported
RULES = ("primal", "complementarity", "sign", "price_bound")


def _json_list(a: FloatArray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in a]


@dataclass(frozen=True, eq=False)
class Certificate:
    """The verdict of :func:`certify` on prices λ (see the module docstring for each residual).

    ``certified``: every residual ≤ ``tol`` at every interval (and λ finite).
    ``worst_interval`` t and ``rule`` (one of ``"primal"``, ``"complementarity"``, ``"sign"``,
    ``"price_bound"``, or ``"non_finite"``) where the largest residual is, ``max_residual``
    its value — reported whether or not certified (``rule`` names the largest even when it
    passes; None for an empty horizon).  Per interval (T,): ``primal``, ``complementarity``,
    ``sign``, ``price_bound`` (dimensionless), ``scale`` s_t and ``demand`` D_t (units of
    resource), ``available`` S_t = C(t) + g_t − y_t.  ``tol`` and ``price_tol`` (τ) are the
    tolerances used.
    """

    certified: bool
    worst_interval: int | None
    rule: str | None
    max_residual: float
    primal: FloatArray
    complementarity: FloatArray
    sign: FloatArray
    price_bound: FloatArray
    scale: FloatArray
    demand: FloatArray
    available: FloatArray
    tol: float = CERT_TOL
    price_tol: float = PRICE_TOL

    def residual(self, rule: str) -> FloatArray:
        """The per-interval residual array of one rule."""
        if rule not in RULES:
            raise KeyError(rule)
        out: FloatArray = getattr(self, rule)
        return out

    def summary(self) -> str:
        """One line: certified, or which interval broke which rule by how much."""
        if self.certified:
            return f"certified (largest residual {self.max_residual:.3g} ≤ {self.tol:g})"
        return (
            f"not certified: interval {self.worst_interval} breaks '{self.rule}' "
            f"(residual {self.max_residual:.3g} > {self.tol:g})"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "certified": self.certified,
            "worst_interval": self.worst_interval,
            "rule": self.rule,
            "max_residual": float(self.max_residual) if np.isfinite(self.max_residual) else None,
            "tol": self.tol,
            "price_tol": self.price_tol,
            "residuals": {rule: _json_list(self.residual(rule)) for rule in RULES},
            "scale": _json_list(self.scale),
        }


def _respond(problem: LQProblem, lam: FloatArray) -> tuple[list[tuple[FloatArray, FloatArray]], FloatArray, FloatArray]:
    """Each agent's best response at λ ≥ 0, the demand D_t and its sensitivity |∂D_t/∂λ_t|.

    The best response is the backward Riccati recursion and rollout of :mod:`solver.riccati`
    (gains K_t, S_t = R + λ_t H + BᵀP_{t+1}B).  With w_t = H(u(t) + ū(t)) and c_t = K_tᵀw_t,
    ∂D_t/∂λ_t = −2 Σ_i (c_tᵀN_t c_t + w_tᵀS_t⁻¹w_t) where N_0 = 0,
    N_{t+1} = (A + BK_t) N_t (A + BK_t)ᵀ + B S_t⁻¹ Bᵀ (the diagonal of the dual Hessian,
    module docstring of :mod:`solver.engine`, computed here by one forward sweep).
    """
    T = problem.T
    out: list[tuple[FloatArray, FloatArray] | None] = [None] * problem.n
    demand = np.zeros(T)
    sens = np.zeros(T)
    for grp in problem.groups:
        gains = backward(grp, lam)
        X, U = rollout(grp, gains)
        for j, i in enumerate(grp.index):
            out[int(i)] = (X[j], U[j])
        demand += resource_use(grp, U).sum(axis=0)
        W = np.einsum("kij,ktj->kti", grp.H, U + grp.ubar)  # (k, T, m)
        N = np.zeros((grp.k, grp.d, grp.d))
        Bt = np.swapaxes(grp.B, 1, 2)
        for t in range(T):
            S = gains.S[:, t]
            Sw = np.linalg.solve(S, W[:, t, :, None])[..., 0]
            c = np.einsum("kmd,km->kd", gains.K[:, t], W[:, t])
            sens[t] += 2.0 * float(np.sum(np.einsum("ki,kij,kj->k", c, N, c) + np.einsum("ki,ki->k", W[:, t], Sw)))
            Acl = grp.A + grp.B @ gains.K[:, t]
            N = Acl @ N @ np.swapaxes(Acl, 1, 2) + grp.B @ np.linalg.solve(S, Bt)
    return [o for o in out if o is not None], demand, sens


def certify_problem(
    problem: LQProblem,
    prices: FloatArray,
    *,
    tol: float = CERT_TOL,
    price_tol: float = PRICE_TOL,
) -> tuple[Certificate, list[tuple[FloatArray, FloatArray]]]:
    """:func:`certify` on a canonical LQ problem (the finite truncation of an infinite market).

    Also returns the agents' best responses at max(λ, 0) (market order, deviation
    variables) that the verdict was computed from — never the engine's schedules.
    """
    from .equilibrium import grid_flows  # equilibrium builds its results with this module

    T = problem.T
    lam = np.asarray(prices, dtype=np.float64).reshape(-1)
    if lam.shape != (T,):
        raise InvalidMarketError(
            f"prices must have one value per interval ({T}), got {lam.size}", field="prices", rule="shape"
        )
    zeros = np.zeros(T)
    C = np.asarray(problem.supply, dtype=np.float64)
    if not np.all(np.isfinite(lam)):
        bad = int(np.flatnonzero(~np.isfinite(lam))[0])
        cert = Certificate(
            certified=False,
            worst_interval=bad,
            rule="non_finite",
            max_residual=float("inf"),
            primal=zeros,
            complementarity=zeros,
            sign=np.where(np.isfinite(lam), 0.0, np.inf),
            price_bound=zeros,
            scale=zeros,
            demand=zeros,
            available=C,
            tol=tol,
            price_tol=price_tol,
        )
        return cert, [(np.zeros(0), np.zeros(0))] * problem.n
    lam_pos = np.maximum(lam, 0.0)
    br, demand, sens = _respond(problem, lam_pos)
    lam_max = float(np.max(lam_pos)) if T else 0.0
    grid = problem.grid
    gin = np.zeros(T)
    yout = np.zeros(T)
    bound = np.zeros(T)
    if grid is not None:
        pi, rho = grid.import_price, grid.export_price
        band = price_tol * np.maximum.reduce([np.abs(pi), np.abs(rho), np.full(T, lam_max)])
        gin, yout = grid_flows(grid, lam_pos, demand - C, tol=band)
        unlimited_g = np.isinf(grid.import_capacity)
        unlimited_y = np.isinf(grid.export_capacity)
        over = np.maximum(lam_pos - pi, 0.0) / np.maximum(np.maximum(np.abs(pi), lam_pos), 1e-300)
        under = np.maximum(rho - lam_pos, 0.0) / np.maximum(np.maximum(np.abs(rho), lam_pos), 1e-300)
        bound = np.maximum(np.where(unlimited_g, over, 0.0), np.where(unlimited_y, under, 0.0))
    available = C + gin - yout
    scale = np.maximum.reduce([np.abs(C), demand, gin, yout])
    scale = np.where(scale > 0.0, scale, 1.0)  # nothing supplied, imported or demanded: no residual
    primal = np.maximum(demand - available, 0.0) / scale
    lam_abs = float(np.max(np.abs(lam))) if T else 0.0

    def effect(price: FloatArray) -> FloatArray:
        """A price's first-order effect on its own interval's demand, relative to s_t (see above)."""
        moved = price * sens / scale
        if lam_abs == 0.0:
            return moved
        return np.asarray(np.where(sens > 0.0, moved, price / (price_tol * lam_abs)))

    complementarity = np.minimum(np.maximum(available - demand, 0.0) / scale, effect(lam_pos))
    sign = np.minimum(1.0, effect(np.maximum(-lam, 0.0)))
    table = np.vstack([primal, complementarity, sign, bound])
    worst: int | None = None
    rule: str | None = None
    largest = 0.0
    if T:
        r, worst = divmod(int(np.argmax(table)), T)
        rule, largest = RULES[r], float(table[r, worst])
    cert = Certificate(
        certified=bool(largest <= tol),
        worst_interval=worst,
        rule=rule,
        max_residual=largest,
        primal=primal,
        complementarity=complementarity,
        sign=sign,
        price_bound=bound,
        scale=scale,
        demand=demand,
        available=available,
        tol=tol,
        price_tol=price_tol,
    )
    return cert, br


def certify(market: Market, prices: FloatArray, *, tol: float = CERT_TOL) -> Certificate:
    """Certify prices λ for ``market``: Definition 1 checked per interval (module docstring).

    ``prices`` has one value per interval: N for a finite market; for an infinite-horizon
    market any length T, checked on the truncation over T intervals with terminal cost
    x(T)ᵀP x(T) (P the DARE solution, as :func:`solver.infinite.clear_infinite` clears it),
    so the ``horizon_used`` prices of an infinite result certify.  Returns a
    :class:`Certificate`; never raises for wrong prices, only for a wrong length.
    """
    lam = np.asarray(prices, dtype=np.float64).reshape(-1)
    if market.infinite:
        from .infinite import lqr_gain

        problem = build(market, lam.size, terminal=[lqr_gain(a).P for a in market.agents])
    else:
        problem = build(market)
    return certify_problem(problem, lam, tol=tol)[0]
