"""Results as data: prices, schedules, welfare, solver status, residuals and timings.

Sign convention of prices (written once, used everywhere): ``prices[t]`` is λ*_t ≥ 0, the
Lagrange multiplier of the balance constraint Σ_i e_i(t) = 0 in the social-welfare
maximisation (eq. ``opt_social_DLD_1``), equivalently of Σ_i h_i(u_i(t)) ≤ C(t) in
Lemma 5's form (Σ_i h_i(u_i(t)) ≤ C(t) + g_t − y_t with a grid connection), with the
Lagrangian written as  welfare − Σ_t λ_t (Σ_i h_i(t) − C(t) − g_t + y_t).
It is the marginal welfare of one more unit of supply at interval t, in currency per unit
of resource (currency/kWh in the community microgrid).

Sign convention of trades and money (written once, used everywhere):

* ``trades`` e_i(t) = a_i(t) − h_i(u_i(t)), the physical trade: > 0 agent i delivers
  (sells) e_i(t) to the community, < 0 it takes (buys) −e_i(t).  Σ_i e_i(t) + g_t − y_t ≥ 0,
  with equality where λ*_t > 0; what is left where λ*_t = 0 is free disposal (surplus
  nobody values).  (The paper's eq. ``eq_e_3`` instead spreads Σ_i h_i − C over the agents
  so that Σ_i e_i = 0; the payments λ*_t e_i(t) are the same either way, because λ*_t > 0
  only where the balance binds.)
* ``payments`` λ*_t e_i(t): > 0 agent i receives money, < 0 it pays.
* the grid: import g_t ≥ 0 costs π_t g_t, export y_t ≥ 0 earns ρ_t y_t; ``cost`` =
  π_t g_t − ρ_t y_t is what the community pays the grid (< 0: it earns).
* the community's balance per interval: the members pay −Σ_i λ*_t e_i(t) in, the grid is
  paid π_t g_t − ρ_t y_t out; the difference is the merchandising surplus
  g_t (λ*_t − π_t) + y_t (ρ_t − λ*_t), ≥ 0 and zero unless a grid limit binds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .engine import KKT_TOL
from .model import FloatArray

#: the certificate's tolerance on every per-interval residual: 1e5 × the engine's KKT_TOL
CERT_TOL = 1e5 * KKT_TOL
#: band around π_t, ρ_t; and where no demand responds, the fraction of max |λ| from which a price counts
PRICE_TOL = 1e-6

#: the rules, in the order they are reported
RULES = ("primal", "complementarity", "sign", "price_bound")
#: the rules added for a market with devices (:mod:`solver.device_certificate`)
DEVICE_RULES = ("stationarity", "dynamics", "bound", "bound_sign", "bound_complementarity")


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
    resource), ``available`` S_t = C(t) + g_t − y_t, and ``demand_at_zero`` D⁰_t, the demand with
    λ_t lowered to 0 on every interval of the exact complementarity test (Z in the module
    docstring; D⁰ = D when Z is empty, or when another residual already refused λ and the test was
    not needed).  ``tol`` and ``price_tol`` (τ) are the tolerances used.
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
    demand_at_zero: FloatArray | None = None
    #: a market with devices: the per-interval residuals of :data:`DEVICE_RULES` (the agents' KKT
    #: conditions with their bound multipliers, :mod:`solver.device_certificate`); None otherwise
    devices: dict[str, FloatArray] | None = None

    @property
    def rules(self) -> tuple[str, ...]:
        """The rules this verdict checked: :data:`RULES`, and :data:`DEVICE_RULES` for a market with devices."""
        return RULES if self.devices is None else (*RULES, *DEVICE_RULES)

    def residual(self, rule: str) -> FloatArray:
        """The per-interval residual array of one rule."""
        if rule in DEVICE_RULES and self.devices is not None:
            return self.devices[rule]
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
            "residuals": {rule: _json_list(self.residual(rule)) for rule in self.rules},
            "scale": _json_list(self.scale),
        }


@dataclass(frozen=True)
class OverThreshold:
    """One interval t priced above λ†: ``price`` λ*_t (currency/kWh) and its ``cause`` (one of
    :data:`solver.affordability.CAUSES`)."""

    t: int
    price: float
    cause: str

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "price": self.price, "cause": self.cause}


@dataclass(frozen=True)
class KKTResiduals:
    """Residuals of the KKT conditions of the social-welfare problem at (U*, λ*) (and g, y with a grid).

    The energy scale is max(max C, max Σ h_i, max g, max y) (max C without a grid, up to
    rounding).  ``stationarity``: max |∂L/∂u_i(t)| relative to the size of the gradient
    terms; ``primal``: max_t (Σ h_i(t) − C(t) − g_t + y_t)⁺ relative to the energy scale;
    ``dual``: max_t (−λ_t)⁺, and with a grid (λ_t − π_t)⁺ where G_t = ∞ and (ρ_t − λ_t)⁺
    where E_t = ∞, relative to max |λ|; ``complementarity``: max_t |λ_t (C(t) + g_t −
    y_t − Σ h_i(t))| relative to max |λ|·energy scale, and with a grid the bounds of
    g and y: g_t (π_t − λ_t)⁺, (G_t − g_t)(λ_t − π_t)⁺, y_t (λ_t − ρ_t)⁺, (E_t − y_t)(ρ_t − λ_t)⁺
    relative to max(max |λ|, max |π|, max |ρ|)·energy scale.  ``max`` is the largest of the four.
    Every scale is the quantity's own (1 only where it is 0): no residual depends on the units.
    """

    stationarity: float
    primal: float
    dual: float
    complementarity: float

    @property
    def max(self) -> float:
        return max(self.stationarity, self.primal, self.dual, self.complementarity)

    def to_dict(self) -> dict[str, float]:
        return {
            "stationarity": self.stationarity,
            "primal": self.primal,
            "dual": self.dual,
            "complementarity": self.complementarity,
            "max": self.max,
        }


@dataclass(frozen=True)
class EquilibriumCheck:
    """Diagnostics of the competitive equilibrium (Definition 1, Proposition 1); the verdict is :class:`Certificate`.

    ``best_response_gap``: max over agents and t of |u_i^BR(t) − u_i*(t)| / max|u*|,
    where u^BR is agent i's own optimum at the prices λ* (Riccati recursion);
    ``balance_residual``: the balance identity Σ_i e_i(t) + g_t − y_t ≥ 0 with equality where
    λ*_t > 0 (g = y = 0 without a grid), computed from the physical trades: max over t of
    |Σ_i e_i(t) + g_t − y_t| where λ*_t > 0 and (Σ_i e_i(t) + g_t − y_t)⁻ where λ*_t = 0,
    absolute (units of resource); ``complementarity_residual``: max over t with λ*_t > 0 of
    |C(t) + g_t − y_t − Σ_i h_i(u_i*(t))| relative to the energy scale (Proposition 2);
    ``payoff_gap``: max over agents of (cost_i(U*) − cost_i(U^BR)) / |cost_i(U*)| (floored at 1e-12 of the largest) of
    the agent's own problem at λ* — how much an agent could gain by deviating (≥ 0).
    """

    best_response_gap: float
    balance_residual: float
    complementarity_residual: float
    payoff_gap: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return {
            "best_response_gap": self.best_response_gap,
            "payoff_gap": self.payoff_gap,
            "balance_residual": self.balance_residual,
            "complementarity_residual": self.complementarity_residual,
        }


@dataclass(frozen=True)
class AgentOutcome:
    """One agent's part of a clearing, in original (not deviation) variables.

    ``inputs`` u_i(t) (N, m); ``states`` x_i(t) for t = 0..N (N+1, d); ``resource_use``
    h_i(u_i(t)) (N,); ``trades`` e_i(t) = a_i(t) − h_i(u_i(t)) (N,), the physical trade, > 0
    delivers (sells) to the community; ``payments`` λ*_t e_i(t) (N,), > 0 received by the
    agent, < 0 paid (see the module docstring); ``utility`` the sum of f_i over t < N plus
    φ_i(x_i(N)); ``payoff`` utility + Σ_t λ*_t e_i(t).
    """

    name: str
    inputs: FloatArray
    states: FloatArray
    resource_use: FloatArray
    trades: FloatArray
    supply: FloatArray
    utility: float
    payoff: float
    payments: FloatArray
    #: a device's bound multipliers ν ≥ 0 (currency per unit): ``u_lo``/``u_hi`` (N, m) of its input
    #: bounds, ``x_lo``/``x_hi`` (N, d) of its state bounds on x(1..N); None for an agent without bounds
    bound_multipliers: dict[str, FloatArray] | None = None

    @property
    def payment_total(self) -> float:
        """Σ_t λ*_t e_i(t): > 0 the agent receives money over the horizon, < 0 it pays."""
        return float(np.sum(self.payments))

    def to_dict(self) -> dict[str, Any]:
        """The agent as JSON, in the HTTP API's words (``AgentSchedule`` of a run)."""
        return {
            "name": self.name,
            "inputs": self.inputs.tolist(),
            "states": self.states.tolist(),
            "resource_use": self.resource_use.tolist(),
            "trades": self.trades.tolist(),
            "supply_kwh": self.supply.tolist(),
            "utility": self.utility,
            "payoff": self.payoff,
            "payments": self.payments.tolist(),
            "payment_total": self.payment_total,
            **(
                {}
                if self.bound_multipliers is None
                else {"bound_multipliers": {k: v.tolist() for k, v in self.bound_multipliers.items()}}
            ),
        }


@dataclass(frozen=True)
class GridExchange:
    """The community's exchange with the grid at the equilibrium (signs: see the module docstring).

    Per interval (N,): ``import_energy`` g_t ≥ 0 and ``export_energy`` y_t ≥ 0 (units of
    resource, kWh in the community microgrid); ``import_price`` π_t and ``export_price`` ρ_t
    (currency per unit); ``cost`` π_t g_t − ρ_t y_t, paid by the community to the grid (< 0:
    earned); ``merchandising_surplus`` g_t (λ*_t − π_t) + y_t (ρ_t − λ*_t), what the members'
    payments −Σ_i λ*_t e_i(t) leave after paying the grid — zero unless an import or export
    limit binds (then λ*_t leaves the band [ρ_t, π_t]).  ``method`` says how the grid was
    handled (``"price_bounds"`` or ``"reference"``, as ``SolverInfo.detail["grid_method"]``).
    """

    import_energy: FloatArray
    export_energy: FloatArray
    import_price: FloatArray
    export_price: FloatArray
    cost: FloatArray
    merchandising_surplus: FloatArray
    method: str = "price_bounds"

    @property
    def total_cost(self) -> float:
        """Σ_t (π_t g_t − ρ_t y_t), paid by the community to the grid over the horizon."""
        return float(np.sum(self.cost))

    @property
    def total_merchandising_surplus(self) -> float:
        """Σ_t of the merchandising surplus."""
        return float(np.sum(self.merchandising_surplus))

    def to_dict(self) -> dict[str, Any]:
        """The horizon's totals in the HTTP API's words (a run's ``settlement.grid``); the
        per-interval values are in :meth:`ClearingResult.to_dict`'s ``intervals``."""
        return {
            "import_kwh": float(np.sum(self.import_energy)),
            "export_kwh": float(np.sum(self.export_energy)),
            "cost": self.total_cost,
            "merchandising_surplus": self.total_merchandising_surplus,
            "method": self.method,
        }


@dataclass(frozen=True)
class SolverInfo:
    """How the numbers were obtained: engine, status, iterations and wall time."""

    engine: str
    status: str
    iterations: int
    seconds: float
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "engine": self.engine,
            "status": self.status,
            "iterations": self.iterations,
            "seconds": self.seconds,
            **self.detail,
        }


@dataclass(frozen=True)
class ClearingResult:
    """The competitive equilibrium (λ*, U*, E*) of a market over N intervals.

    ``prices``: λ*_t ≥ 0 for t = 0..N−1 (see the module docstring for the sign
    convention); ``demand`` Σ_i h_i(t); ``supply`` C(t); ``binding`` where the balance
    binds (λ*_t > 0 or demand = supply + import − export); ``grid`` the exchange with the
    grid when the market has a grid connection (None otherwise).  ``certificate`` is the
    verdict on the prices (:func:`solver.certify`, per interval, with its tolerances):
    ``certificate.certified`` is what "certified" means; ``kkt`` and ``equilibrium`` are
    diagnostics.  ``over_threshold``: every interval priced above λ† with its cause
    (:mod:`solver.affordability`: ``tariff``, ``feeder_limit``, ``tracking``, ``supply``).
    """

    prices: FloatArray
    agents: tuple[AgentOutcome, ...]
    welfare: float
    demand: FloatArray
    supply: FloatArray
    binding: NDArray[np.bool_]
    kkt: KKTResiduals
    equilibrium: EquilibriumCheck
    certificate: Certificate
    solver: SolverInfo
    price_threshold: float | None = None
    infinite: dict[str, Any] | None = None
    grid: GridExchange | None = None
    over_threshold: tuple[OverThreshold, ...] = ()

    @property
    def horizon(self) -> int:
        return int(self.prices.shape[0])

    @property
    def max_price(self) -> float:
        return float(np.max(self.prices))

    @property
    def argmax_t(self) -> int:
        return int(np.argmax(self.prices))

    @property
    def kkt_residual(self) -> float:
        return self.kkt.max

    def agent(self, name: str) -> AgentOutcome:
        for a in self.agents:
            if a.name == name:
                return a
        raise KeyError(name)

    @property
    def within_threshold(self) -> bool | None:
        """max_t λ*_t ≤ λ† up to the solver's accuracy (None without a λ†)."""
        if self.price_threshold is None:
            return None
        return self.max_price <= self.price_threshold * (1.0 + 1e-4) + 1e-9

    def to_dict(self) -> dict[str, Any]:
        """The clearing as JSON, in the HTTP API's words (``RunRead``): per interval ``t``,
        ``price``, ``demand_kwh`` Σ_i h_i, ``supply_kwh`` C(t), ``binding`` (and the grid's
        ``import_kwh``, ``export_kwh``, ``import_price``, ``export_price``, ``grid_cost``,
        ``merchandising_surplus``); ``agents`` a list; with a grid, ``settlement.grid`` its totals."""
        g = self.grid
        intervals = []
        for t in range(self.horizon):
            row: dict[str, Any] = {
                "t": t,
                "price": float(self.prices[t]),
                "demand_kwh": float(self.demand[t]),
                "supply_kwh": float(self.supply[t]),
                "binding": bool(self.binding[t]),
            }
            if g is not None:
                row.update(
                    import_kwh=float(g.import_energy[t]),
                    export_kwh=float(g.export_energy[t]),
                    import_price=float(g.import_price[t]),
                    export_price=float(g.export_price[t]),
                    grid_cost=float(g.cost[t]),
                    merchandising_surplus=float(g.merchandising_surplus[t]),
                )
            intervals.append(row)
        out: dict[str, Any] = {
            "prices": self.prices.tolist(),
            "max_price": self.max_price,
            "argmax_t": self.argmax_t,
            "price_threshold": self.price_threshold,
            "within_threshold": self.within_threshold,
            "over_threshold": [o.to_dict() for o in self.over_threshold],
            "intervals": intervals,
            "agents": [a.to_dict() for a in self.agents],
            "welfare": self.welfare,
            "equilibrium": self.equilibrium.to_dict(),
            "certificate": self.certificate.to_dict(),
            "kkt": self.kkt.to_dict(),
            "solver": self.solver.to_dict(),
        }
        if g is not None:
            out["settlement"] = {"grid": g.to_dict()}
        if self.infinite is not None:
            out.update(self.infinite)
        return out
