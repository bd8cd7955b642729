"""The infinite horizon of Section V: DARE, invariant sets and the exact constrained LQR.

For an infinite-horizon market (``Market.horizon is None``) the social-welfare problem is
the constrained LQR (CLQR) problem ``opt_social_infinite_2`` (in the deviation variables
of :mod:`solver.lq` when agents track a reference):

    minimise  Σ_{t≥0} x(t)ᵀQ x(t) + u(t)ᵀR u(t)
    s.t.      x(t+1) = A x(t) + B u(t),     Σ_i h_i(u_i(t)) ≤ C(t),   t ≥ 0.

Everything is block diagonal over agents, so the discrete algebraic Riccati equation
(DARE) is solved once per agent: P = blockdiag(P_i) and K = blockdiag(K_i) with
K_i = −(R_i + B_iᵀP_iB_i)⁻¹B_iᵀP_iA_i (eq. ``eq_u``).

Invariant sets (both are forward invariant under u = Kx because xᵀPx is a Lyapunov
function of A + BK):

* the paper's ball X_0 of eq. ``set_ROA``, ‖x‖² ≤ C σ_min(P) / (σ_max(P) σ_max(KᵀHK)),
  computed exactly as written;
* the largest sublevel set {x : xᵀPx ≤ β*} of eq. ``set_invariant`` on which u = Kx keeps
  Σ_i h_i(u_i) ≤ C:  β* = C / λ_max(P^{-1/2} KᵀHK P^{-1/2}).  X_0 is contained in it.

With tracking, h_i(u) = (u_e + ū_i)ᵀH_i(u_e + ū_i) has a constant and a linear part.  By
the triangle inequality ‖H^{1/2}(Kx + ū)‖ ≤ ‖H^{1/2}Kx‖ + ‖H^{1/2}ū‖, so both sets are
computed with the effective bound C_e = (√C − √(Σ ūᵀHū))² in place of C.  This is
sufficient (conservative), not the exact largest level; it needs C > Σ ūᵀHū, the
paper's Σ a_{i,e} > 0, which is checked.

The exact infinite-horizon optimum: solve the finite problem over T intervals with terminal
cost x(T)ᵀP x(T) (any engine, through :func:`solver.clearing.solve_lq`).  Its value is a
lower bound of the infinite one (the unconstrained tail costs x(T)ᵀPx(T) at best); when
x(T) lies in the β* ellipsoid for the supply floor of t ≥ T, continuing with u = Kx is
feasible and attains that bound, so the finite solution followed by u = Kx is the
infinite-horizon optimum and λ*_t = 0 for t ≥ T (``certified``).  Otherwise T is doubled
up to ``max_horizon``; past it an :class:`~solver.errors.InfeasibleError` says that x(0)
was not shown to be feasible.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from .clearing import solve_lq
from .equilibrium import POSITIVE_PRICE_TOL
from .errors import InfeasibleError, InvalidMarketError, NumericalError
from .lq import LQProblem, build, steady_input
from .model import Agent, FloatArray, Market
from .result import ClearingResult
from .riccati import DARE_TOL, PBH_TOL, LQRGain, check_stabilisable, lqr_gain

#: first horizon tried (raised to the length of the longest supply list)
INITIAL_HORIZON = 20
#: horizon beyond which the doubling stops with an InfeasibleError
MAX_HORIZON = 1280


@dataclass(frozen=True)
class InvariantSets:
    """The two invariant sets of Section V for one market and its x(0) (deviation variables).

    ``supply_floor`` is C of Assumption 4; ``resource_offset`` Σ_i ū_iᵀH_iū_i (0 without
    tracking); ``effective_supply`` C_e = (√C − √offset)², the bound actually used.
    ``paper_radius`` is √(C_e σ_min(P) / (σ_max(P) σ_max(KᵀHK))) (eq. ``set_ROA``);
    ``ellipsoid_level`` β* = C_e / λ_max(P^{-1/2}KᵀHKP^{-1/2}); ``x0_level`` x(0)ᵀP x(0).
    """

    supply_floor: float
    resource_offset: float
    effective_supply: float
    paper_radius: float
    ellipsoid_level: float
    x0_norm: float
    x0_level: float

    @property
    def x0_in_paper_ball(self) -> bool:
        return bool(self.x0_norm <= self.paper_radius)

    @property
    def x0_in_ellipsoid(self) -> bool:
        return bool(self.x0_level <= self.ellipsoid_level)

    def to_dict(self) -> dict[str, Any]:
        return {
            "paper_radius": self.paper_radius,
            "ellipsoid_level": self.ellipsoid_level,
            "x0_level": self.x0_level,
            "x0_norm": self.x0_norm,
            "x0_in_paper_ball": self.x0_in_paper_ball,
            "x0_in_ellipsoid": self.x0_in_ellipsoid,
            "supply_floor": self.supply_floor,
            "resource_offset": self.resource_offset,
            "effective_supply": self.effective_supply,
        }


def _steady(agent: Agent) -> FloatArray:
    """ū_i, constant over an infinite horizon (the model requires a constant offset)."""
    return np.asarray(steady_input(agent, 1)[0])


def _offset(market: Market) -> float:
    """Σ_i ū_iᵀH_iū_i, the resource the agents use at their references."""
    total = 0.0
    for a in market.agents:
        u = _steady(a)
        total += float(u @ a.H @ u)
    return total


def _effective_supply(market: Market, floor: float) -> tuple[float, float]:
    """(Σ ūᵀHū, C_e) for supply floor C; InvalidMarketError when C ≤ Σ ūᵀHū."""
    off = _offset(market)
    if floor <= off:
        raise InvalidMarketError(
            "tracking over the infinite horizon needs Σ a_i > Σ ū_iᵀH_iū_i (the supply must cover the "
            f"steady-state inputs): C = {floor:.6g} ≤ Σ ūᵀHū = {off:.6g}",
            field="supply",
            rule="tracking_supply",
        )
    return off, (np.sqrt(floor) - np.sqrt(off)) ** 2


def _levels(gains: list[LQRGain], market: Market) -> tuple[FloatArray, FloatArray, FloatArray]:
    P = sla.block_diag(*[g.P for g in gains])
    K = sla.block_diag(*[g.K for g in gains])
    H = sla.block_diag(*[a.H for a in market.agents])
    return P, K, K.T @ H @ K


def ellipsoid_level(gains: list[LQRGain], market: Market, supply: float) -> float:
    """β* = C_e / λ_max(P^{-1/2}KᵀHKP^{-1/2}) for supply bound C = ``supply``."""
    _, Ce = _effective_supply(market, supply)
    P, _, KHK = _levels(gains, market)
    # λ_max(P^{-1/2} M P^{-1/2}) is the largest generalised eigenvalue of (M, P)
    mu = float(sla.eigh(KHK, P, eigvals_only=True)[-1])
    return float("inf") if mu <= 0.0 else float(Ce / mu)


def invariant_sets(market: Market, gains: list[LQRGain] | None = None) -> InvariantSets:
    """Both invariant sets of Section V and where x(0) (deviation x(0) − x̄) lies."""
    gains = gains if gains is not None else [lqr_gain(a) for a in market.agents]
    floor = market.supply_floor()
    off, Ce = _effective_supply(market, floor)
    P, _, KHK = _levels(gains, market)
    sP = np.linalg.svd(P, compute_uv=False)
    sK = float(np.linalg.svd(KHK, compute_uv=False)[0])
    radius = float(np.sqrt(Ce * sP[-1] / (sP[0] * sK))) if sK > 0 else float("inf")
    x0 = np.concatenate([a.x0 - (a.x_ref if a.x_ref is not None else 0.0) for a in market.agents])
    return InvariantSets(
        supply_floor=floor,
        resource_offset=off,
        effective_supply=float(Ce),
        paper_radius=radius,
        ellipsoid_level=ellipsoid_level(gains, market, floor),
        x0_norm=float(np.linalg.norm(x0)),
        x0_level=float(x0 @ P @ x0),
    )


def _tail_floor(market: Market, T: int) -> float:
    """min_{t ≥ T} C(t): supply lists hold their last value for ever."""
    L = max(a.supply.size for a in market.agents)
    return float(np.min(market.total_supply(max(L, T + 1))[T:]))


def _deviation(problem: LQProblem, result: ClearingResult) -> list[tuple[FloatArray, FloatArray]]:
    """(x_e, u_e) per agent in market order from a result in original variables."""
    out: list[tuple[FloatArray, FloatArray]] = [(np.zeros(0), np.zeros(0))] * problem.n
    for g in problem.groups:
        for j, i in enumerate(g.index):
            a = result.agents[int(i)]
            out[int(i)] = (a.states - g.xref[j], a.inputs - g.ubar[j])
    return out


def zero_after(prices: FloatArray) -> int:
    """Theorem 8's N̄(x(0)): the last t with λ*_t > ``POSITIVE_PRICE_TOL``·max_t |λ*_t|, −1 if none.

    Purely relative (no floor of 1), so it does not depend on the unit of money.
    """
    lam = np.asarray(prices)
    top = float(np.max(np.abs(lam))) if lam.size else 0.0
    pos = np.flatnonzero(lam > POSITIVE_PRICE_TOL * top) if top > 0.0 else np.zeros(0, dtype=np.int64)
    return int(pos[-1]) if pos.size else -1


def clear_infinite(
    market: Market,
    *,
    engine: str | None = None,
    initial_horizon: int = INITIAL_HORIZON,
    max_horizon: int = MAX_HORIZON,
    time_limit: float | None = None,
) -> ClearingResult:
    """The exact infinite-horizon competitive equilibrium of ``market`` (CLQR, Theorems 5-9).

    Returns the ClearingResult of the certified finite problem over ``horizon_used``
    intervals with terminal cost P (its equilibrium check is each agent's best response with
    that terminal cost); λ*_t = 0 and u = Kx for t ≥ horizon_used.  ``infinite`` holds
    ``horizon_used``, ``certified``, ``zero_after``, ``terminal_level``, ``feedback_gap``
    (max |u_e(t) − K x_e(t)| over t > zero_after), the horizons tried and ``invariant_set``.
    """
    started = time.perf_counter()
    if not market.infinite:
        raise InvalidMarketError(
            "clear_infinite needs an infinite-horizon market (horizon 'infinite')", field="horizon", rule="infinite"
        )
    if initial_horizon < 1 or max_horizon < initial_horizon:
        raise InvalidMarketError(
            f"need 1 ≤ initial_horizon ≤ max_horizon, got {initial_horizon} and {max_horizon}",
            field="horizon",
            rule="range",
        )
    gains = [lqr_gain(a) for a in market.agents]
    sets = invariant_sets(market, gains)
    terminal = [g.P for g in gains]
    L = max(a.supply.size for a in market.agents)
    T = max(initial_horizon, L)
    tried: list[dict[str, float]] = []
    while True:
        problem = build(market, T, terminal=terminal)
        try:
            left = None if time_limit is None else max(time_limit - (time.perf_counter() - started), 1e-3)
            result = solve_lq(problem, engine=engine, price_threshold=market.price_threshold, time_limit=left)
        except NumericalError as exc:
            if not tried:
                raise
            raise InfeasibleError(
                f"x(0) is not shown to be feasible for the infinite horizon: up to T = {tried[-1]['horizon']:g} "
                f"intervals the terminal state stays outside the invariant ellipsoid (x(T)ᵀPx(T) = "
                f"{tried[-1]['terminal_level']:.6g} > β* = {tried[-1]['ellipsoid_level']:.6g}) and the problem "
                f"over T = {T} intervals could not be solved ({exc})",
                status="not_certified",
            ) from exc
        dev = _deviation(problem, result)
        level = float(sum(float(x[-1] @ g.P @ x[-1]) for (x, _), g in zip(dev, gains, strict=True)))
        beta = ellipsoid_level(gains, market, _tail_floor(market, T))
        tried.append({"horizon": T, "terminal_level": level, "ellipsoid_level": beta})
        if level <= beta:
            break
        if max_horizon < 2 * T:
            raise InfeasibleError(
                f"x(0) is not shown to be feasible for the infinite horizon: up to T = {T} intervals the "
                f"terminal state stays outside the invariant ellipsoid (x(T)ᵀPx(T) = {level:.6g} > "
                f"β* = {beta:.6g}); the initial state may be too far from the reference for the supply",
                status="not_certified",
            )
        T *= 2
    k = zero_after(result.prices)
    gap = 0.0
    for (x, u), g in zip(dev, gains, strict=True):
        if k + 1 < T:
            gap = max(gap, float(np.max(np.abs(u[k + 1 :] - x[k + 1 : T] @ g.K.T))))
    info: dict[str, Any] = {
        "horizon": "infinite",
        "horizon_used": T,
        "certified": True,
        "zero_after": k,
        "terminal_level": level,
        "feedback_gap": gap,
        "horizons_tried": tried,
        "invariant_set": sets.to_dict(),
        "closed_loop_spectral_radius": {g.name: g.spectral_radius for g in gains},
    }
    return dataclasses.replace(result, infinite=info)


#: the per-agent DARE lives in solver.riccati; its names stay importable from here
__all__ = [
    "DARE_TOL",
    "INITIAL_HORIZON",
    "MAX_HORIZON",
    "PBH_TOL",
    "InvariantSets",
    "LQRGain",
    "check_stabilisable",
    "clear_infinite",
    "ellipsoid_level",
    "invariant_sets",
    "lqr_gain",
    "zero_after",
]
