"""The market model: agents with linear dynamics and quadratic utilities (Assumption 2).

Agent i has dynamics x_i(t+1) = A_i x_i(t) + B_i u_i(t) (+ c_i(t) for tracking), utility
f_i = -(x - x̄)ᵀQ_i(x - x̄) - (u - ū)ᵀR_i(u - ū), resource use h_i(u) = uᵀH_i u and excess
supply a_i(t).  A market is a set of agents over a horizon N (``None`` for the infinite
horizon of Section V) with an affordability threshold λ† (``price_threshold``).

Everything is validated once, when the dataclasses are built (the checks in
:mod:`solver.validation`, the grid connection in :mod:`solver.grid`); the numerical code
downstream may assume well-formed, finite, symmetric positive definite data.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import InvalidMarketError
from .grid import GridConnection, check_grid
from .validation import FloatArray, as_array, bound_vector, check_psd, check_spd, sized, square

# FloatArray, GridConnection and the checks keep their old home here for the modules that import them from it
__all__ = ["Agent", "FloatArray", "GridConnection", "Market", "as_array", "check_psd", "check_spd"]


@dataclass(frozen=True, eq=False)
class Agent:
    """One agent (a building) of the market.

    ``Q`` may be a d×d SPD matrix or a positive number q meaning Q = q·I (then ``q`` holds
    it).  ``supply`` is a_i(t): one value per interval for a finite horizon; for the
    infinite horizon a single value or a list whose last value holds for ever.
    ``x_ref`` (x̄_i) and ``offset`` (c_i, a d-vector or one d-vector per interval) make the
    agent a tracking agent (Section V, "Tracking Problem").
    """

    name: str
    A: FloatArray
    B: FloatArray
    H: FloatArray
    R: FloatArray
    Q: FloatArray
    x0: FloatArray
    supply: FloatArray
    x_ref: FloatArray | None = None
    offset: FloatArray | None = None
    #: g_i of the resource use h_i(u) = uᵀH_i u + g_i(t)ᵀu (an m-vector or one per interval, N rows;
    #: None: 0), docs/devices.md
    g: FloatArray | None = None
    #: r_i, a linear cost of the input: f_i gains −r_iᵀu(t) (an m-vector, currency per unit; None: 0),
    #: e.g. a battery's wear per kWh cycled
    input_cost: FloatArray | None = None
    #: bounds u_min ≤ u_i(t) ≤ u_max and x_min ≤ x_i(t+1) ≤ x_max: each an m- (d-) vector or one
    #: row per interval (N rows; row t bounds u(t) and x(t+1)); ±inf: no bound; None: none at all
    u_min: FloatArray | None = None
    u_max: FloatArray | None = None
    x_min: FloatArray | None = None
    x_max: FloatArray | None = None
    q: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        name = self.name
        if not isinstance(name, str) or not name.strip():
            raise InvalidMarketError("agent name must be a non-empty string", field="name", rule="required")
        A = as_array(self.A, agent=name, name="A", ndim=2)
        if A.shape[0] != A.shape[1] or A.shape[0] == 0:
            raise InvalidMarketError(
                f"agent '{name}': A must be square d×d, got {A.shape[0]}×{A.shape[1]}",
                agent=name,
                field="A",
                rule="shape",
            )
        d = A.shape[0]
        B = as_array(self.B, agent=name, name="B", ndim=2)
        if B.shape[0] != d or B.shape[1] == 0:
            raise InvalidMarketError(
                f"agent '{name}': B must be d×m with d = {d} rows, got {B.shape[0]}×{B.shape[1]}",
                agent=name,
                field="B",
                rule="shape",
            )
        m = B.shape[1]
        H = square(self.H, m, agent=name, name="H", dims="m")
        R = square(self.R, m, agent=name, name="R", dims="m")
        q: float | None = None
        if np.ndim(self.Q) == 0 and not isinstance(self.Q, (list, tuple)):
            qv = float(as_array(self.Q, agent=name, name="q", ndim=0))
            if qv <= 0.0:
                raise InvalidMarketError(
                    f"agent '{name}': q must be positive (Q = q·I must be positive definite), got {qv:g}",
                    agent=name,
                    field="q",
                    rule="positive_definite",
                )
            q = qv
            Q = qv * np.eye(d)
        else:
            Q = square(self.Q, d, agent=name, name="Q", dims="d")
            check_spd(Q, agent=name, name="Q")
        device = (
            self.g is not None
            or self.input_cost is not None
            or any(b is not None for b in (self.u_min, self.u_max, self.x_min, self.x_max))
        )
        if device:  # a device's electricity may be linear in its input: H ⪰ 0 (docs/devices.md)
            check_psd(H, agent=name, name="H")
        else:
            check_spd(H, agent=name, name="H")
        check_spd(R, agent=name, name="R")
        lin = None
        if self.g is not None:
            lin = as_array(self.g, agent=name, name="g", ndim=int(np.ndim(self.g)))
            if not (lin.shape == (m,) or (lin.ndim == 2 and lin.shape[1] == m and lin.shape[0] > 0)):
                raise InvalidMarketError(
                    f"agent '{name}': g must be an m-vector (m = {m}) or one per interval, got shape {lin.shape}",
                    agent=name,
                    field="g",
                    rule="shape",
                )
        cost = None if self.input_cost is None else sized(self.input_cost, m, agent=name, name="input_cost", dim="m")
        bounds = {
            key: bound_vector(getattr(self, key), size, agent=name, name=key)
            for key, size in (("u_min", m), ("u_max", m), ("x_min", d), ("x_max", d))
        }
        for lo_key, hi_key in (("u_min", "u_max"), ("x_min", "x_max")):
            lo, hi = bounds[lo_key], bounds[hi_key]
            if lo is not None and np.any(lo == np.inf):
                raise InvalidMarketError(
                    f"agent '{name}': {lo_key} must not be +inf", agent=name, field=lo_key, rule="range"
                )
            if hi is not None and np.any(hi == -np.inf):
                raise InvalidMarketError(
                    f"agent '{name}': {hi_key} must not be -inf", agent=name, field=hi_key, rule="range"
                )
            if lo is not None and hi is not None and lo.ndim == 1 and hi.ndim == 1:  # series: the market checks
                crossed = np.flatnonzero(lo > hi)
                if crossed.size:
                    j = int(crossed[0])
                    raise InvalidMarketError(
                        f"agent '{name}': {lo_key} must not exceed {hi_key}; entry {j}: {lo[j]:.6g} > {hi[j]:.6g}",
                        agent=name,
                        field=lo_key,
                        rule="bounds_crossed",
                    )
        for attr, val in (("A", A), ("B", B), ("H", H), ("R", R), ("Q", Q)):
            val.setflags(write=False)
            object.__setattr__(self, attr, val)
        self._set_window(self.x0, self.supply, self.x_ref, self.offset)
        object.__setattr__(self, "g", lin)
        object.__setattr__(self, "input_cost", cost)
        for key, value in bounds.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "q", q)

    def _set_window(self, x0: Any, supply: Any, x_ref: Any, offset: Any) -> None:
        """Validate and set the window's data: x_i(0), a_i(t), x̄_i and c_i(t) (A already set)."""
        name, d = self.name, int(self.A.shape[0])
        x0_ = sized(x0, d, agent=name, name="x0", dim="d")
        supply_ = np.atleast_1d(as_array(supply, agent=name, name="supply", ndim=int(np.ndim(supply))))
        if supply_.ndim != 1 or supply_.size == 0:
            raise InvalidMarketError(
                f"agent '{name}': supply must be a number or a non-empty list of numbers",
                agent=name,
                field="supply",
                rule="shape",
            )
        x_ref_ = None if x_ref is None else sized(x_ref, d, agent=name, name="x_ref", dim="d")
        offset_ = None
        if offset is not None:
            offset_ = as_array(offset, agent=name, name="offset", ndim=int(np.ndim(offset)))
            if not (offset_.shape == (d,) or (offset_.ndim == 2 and offset_.shape[1] == d)):
                raise InvalidMarketError(
                    f"agent '{name}': offset must be a d-vector (d = {d}) or one d-vector per interval",
                    agent=name,
                    field="offset",
                    rule="shape",
                )
        x0_.setflags(write=False)
        supply_.setflags(write=False)
        object.__setattr__(self, "x0", x0_)
        object.__setattr__(self, "supply", supply_)
        object.__setattr__(self, "x_ref", x_ref_)
        object.__setattr__(self, "offset", offset_)

    def over_window(self, *, x0: Any, supply: Any, x_ref: Any = None, offset: Any = None) -> Agent:
        """This agent with another window's data — x_i(0), a_i(t) and the tracking terms x̄_i and
        c_i(t), each validated as :class:`Agent` validates it — and this agent's dynamics, weights
        and preference, already validated: an operated community's agent from one window to the next.
        A device agent (bounds, g_i or r_i, which may vary by interval) is built anew instead
        (``InvalidMarketError``, rule ``device``)."""
        if self.device:
            raise InvalidMarketError(
                f"agent '{self.name}': a device agent's bounds are its window's: build it anew",
                agent=self.name,
                field="device",
                rule="device",
            )
        new = copy.copy(self)  # the validated fields as they are; no __post_init__
        new._set_window(x0, supply, x_ref, offset)
        return new

    @property
    def d(self) -> int:
        """State dimension d_i."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Input dimension m_i."""
        return int(self.B.shape[1])

    @property
    def bounded(self) -> bool:
        """True when the agent has a bound on its input or its state."""
        return any(b is not None for b in (self.u_min, self.u_max, self.x_min, self.x_max))

    @property
    def device(self) -> bool:
        """True for a device agent (docs/devices.md): bounds or a linear resource term g_i, cleared
        by the interior-point engine."""
        return self.bounded or self.g is not None or self.input_cost is not None

    def resource_over(self, horizon: int) -> FloatArray:
        """g_i(t) for t = 0..horizon−1 as a (horizon, m) array (zeros without one)."""
        if self.g is None:
            return np.zeros((horizon, self.m))
        return np.array(np.broadcast_to(self.g, (horizon, self.m)) if self.g.ndim == 1 else self.g[:horizon])

    def bounds_over(self, horizon: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(u_min, u_max) as (horizon, m) and (x_min, x_max) as (horizon, d) arrays, ±inf where unbounded."""

        def rows(value: FloatArray | None, size: int, fill: float) -> FloatArray:
            if value is None:
                return np.full((horizon, size), fill)
            return np.array(np.broadcast_to(value, (horizon, size)) if value.ndim == 1 else value[:horizon])

        return (
            rows(self.u_min, self.m, -np.inf),
            rows(self.u_max, self.m, np.inf),
            rows(self.x_min, self.d, -np.inf),
            rows(self.x_max, self.d, np.inf),
        )

    @property
    def tracking(self) -> bool:
        """True when the agent tracks a reference x̄ or has a known drift c(t)."""
        return self.x_ref is not None or self.offset is not None

    @property
    def q_norm(self) -> float:
        """‖Q_i‖₂, the quantity the shaping cap δ_max bounds."""
        return float(self.q) if self.q is not None else float(np.linalg.eigvalsh(self.Q)[-1])

    def with_q(self, q: float) -> Agent:
        """The same agent with Q_i = q·I."""
        return replace(self, Q=float(q))  # type: ignore[arg-type]

    def supply_over(self, horizon: int) -> FloatArray:
        """a_i(t) for t = 0..horizon−1, the last value held for ever (infinite horizon)."""
        s = self.supply
        if s.size >= horizon:
            return np.asarray(s[:horizon])
        return np.concatenate([s, np.full(horizon - s.size, s[-1])])

    def offset_over(self, horizon: int) -> FloatArray:
        """c_i(t) for t = 0..horizon−1 as a (horizon, d) array (zeros without an offset)."""
        if self.offset is None:
            return np.zeros((horizon, self.d))
        if self.offset.ndim == 1:
            return np.broadcast_to(self.offset, (horizon, self.d)).copy()
        c = self.offset
        if c.shape[0] >= horizon:
            return np.asarray(c[:horizon])
        return np.vstack([c, np.repeat(c[-1:], horizon - c.shape[0], axis=0)])


@dataclass(frozen=True, eq=False)
class Market:
    """A community market: agents, horizon N (``None`` = infinite), threshold λ†, grid connection and
    the price λ̄ of its terminal cost-to-go (``terminal_price``; None: the stage weight).

    Checks Assumption 1 (C(t) = Σ_i a_i(t) > 0 for every t) for a finite horizon and
    Assumption 4 (C(t) ≥ C > 0) for the infinite one.  With a ``grid`` (finite horizons
    only: an infinite-horizon market with a grid is refused, rule ``finite_horizon``)
    Assumption 1 becomes C(t) ≥ 0 and C(t) + G_t > 0: an interval without local supply is
    valid when the community can import.
    """

    agents: tuple[Agent, ...]
    horizon: int | None
    price_threshold: float | None = None
    grid: GridConnection | None = None
    #: λ̄ ≥ 0: every agent's terminal weight is its cost-to-go P_i(λ̄) (:mod:`solver.terminal`);
    #: None: the stage weight Q_i (φ_i of Assumption 2)
    terminal_price: float | None = None

    def __post_init__(self) -> None:
        agents = tuple(self.agents)
        if not agents:
            raise InvalidMarketError("a market needs at least one agent", field="agents", rule="required")
        for a in agents:
            if not isinstance(a, Agent):
                raise InvalidMarketError("agents must be solver.Agent instances", field="agents", rule="type")
        names = [a.name for a in agents]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InvalidMarketError(
                f"agent names must be unique; repeated: {', '.join(dup)}", field="agents", rule="unique"
            )
        N = self.horizon
        if N is not None:
            if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
                raise InvalidMarketError(
                    f"horizon must be a positive integer or 'infinite', got {N!r}", field="horizon", rule="range"
                )
            N = int(N)
            for a in agents:
                if a.supply.size != N:
                    raise InvalidMarketError(
                        f"agent '{a.name}': supply must have N = {N} values (one per interval), got {a.supply.size}",
                        agent=a.name,
                        field="supply",
                        rule="length",
                    )
                if a.offset is not None and a.offset.ndim == 2 and a.offset.shape[0] != N:
                    raise InvalidMarketError(
                        f"agent '{a.name}': offset must have N = {N} rows (one d-vector per interval), "
                        f"got {a.offset.shape[0]}",
                        agent=a.name,
                        field="offset",
                        rule="length",
                    )
                for key in ("u_min", "u_max", "x_min", "x_max", "g"):
                    bound = getattr(a, key)
                    if bound is not None and bound.ndim == 2 and bound.shape[0] != N:
                        raise InvalidMarketError(
                            f"agent '{a.name}': {key} must have N = {N} rows (one per interval), got {bound.shape[0]}",
                            agent=a.name,
                            field=key,
                            rule="length",
                        )
                if a.bounded:
                    u_lo, u_hi, x_lo, x_hi = a.bounds_over(N)
                    for lo_key, hi_key, lo, hi in (("u_min", "u_max", u_lo, u_hi), ("x_min", "x_max", x_lo, x_hi)):
                        crossed = np.argwhere(lo > hi)
                        if crossed.size:
                            t, j = (int(v) for v in crossed[0])
                            raise InvalidMarketError(
                                f"agent '{a.name}': {lo_key} must not exceed {hi_key}; at interval {t}, entry {j}: "
                                f"{lo[t, j]:.6g} > {hi[t, j]:.6g}",
                                agent=a.name,
                                field=lo_key,
                                rule="bounds_crossed",
                            )
            C = np.sum([a.supply for a in agents], axis=0)
            grid = self.grid
            if grid is None:
                bad = np.flatnonzero(C <= 0.0)
                if bad.size:
                    t = int(bad[0])
                    raise InvalidMarketError(
                        f"Assumption 1 fails: total excess supply C(t) = Σ a_i(t) must be > 0 at every "
                        f"interval; C({t}) = {C[t]:.6g}",
                        field="supply",
                        rule="assumption_1",
                    )
            else:
                check_grid(grid, N, C)
        else:
            if self.grid is not None:
                raise InvalidMarketError(
                    "a grid connection needs a finite horizon (its prices are given per interval); this market "
                    "is infinite",
                    field="grid",
                    rule="finite_horizon",
                )
            for a in agents:
                if a.device:
                    raise InvalidMarketError(
                        f"agent '{a.name}': bounds and a linear resource term g need a finite horizon (the "
                        "infinite horizon's DARE does not model them, docs/devices.md)",
                        agent=a.name,
                        field="horizon",
                        rule="finite_horizon",
                    )
                if a.offset is not None and a.offset.ndim != 1:
                    raise InvalidMarketError(
                        f"agent '{a.name}': an infinite-horizon offset must be one constant d-vector",
                        agent=a.name,
                        field="offset",
                        rule="shape",
                    )
            L = max(a.supply.size for a in agents)
            C = np.sum([a.supply_over(L) for a in agents], axis=0)
            bad = np.flatnonzero(C <= 0.0)
            if bad.size:
                t = int(bad[0])
                raise InvalidMarketError(
                    f"Assumption 4 fails: total excess supply must satisfy C(t) ≥ C > 0 for every t; "
                    f"C({t}) = {C[t]:.6g}",
                    field="supply",
                    rule="assumption_4",
                )
        threshold = self.price_threshold
        if threshold is not None:
            threshold_value = float(threshold)
            if not np.isfinite(threshold_value) or threshold_value <= 0.0:
                raise InvalidMarketError(
                    f"price_threshold (λ†) must be a positive finite number, got {threshold!r}",
                    field="price_threshold",
                    rule="range",
                )
            object.__setattr__(self, "price_threshold", threshold_value)
        if self.terminal_price is not None:
            lam_bar = float(self.terminal_price)
            if not np.isfinite(lam_bar) or lam_bar < 0.0:
                raise InvalidMarketError(
                    f"terminal_price (λ̄) must be a finite number ≥ 0, got {self.terminal_price!r}",
                    field="terminal_price",
                    rule="range",
                )
            if N is None:
                raise InvalidMarketError(
                    "terminal_price is for a finite horizon; an infinite-horizon market's tail is its DARE already",
                    field="terminal_price",
                    rule="finite_horizon",
                )
            object.__setattr__(self, "terminal_price", lam_bar)
        object.__setattr__(self, "agents", agents)
        object.__setattr__(self, "horizon", N)

    @property
    def n(self) -> int:
        """Number of agents n."""
        return len(self.agents)

    @property
    def infinite(self) -> bool:
        """True for the infinite-horizon market of Section V."""
        return self.horizon is None

    @property
    def has_devices(self) -> bool:
        """True when some agent has bounds or a linear resource term (docs/devices.md)."""
        return any(a.device for a in self.agents)

    def supply_matrix(self, horizon: int | None = None) -> FloatArray:
        """a_i(t) as an (n, T) array; T = N, or ``horizon`` for an infinite market."""
        T = self.horizon if horizon is None else horizon
        if T is None:
            raise ValueError("an infinite-horizon market needs an explicit horizon here")
        return np.array([a.supply_over(T) for a in self.agents])

    def total_supply(self, horizon: int | None = None) -> FloatArray:
        """C(t) = Σ_i a_i(t) for t = 0..T−1."""
        return np.asarray(self.supply_matrix(horizon).sum(axis=0))

    def supply_floor(self) -> float:
        """C of Assumption 4: the infimum of C(t) over all t (infinite horizon)."""
        L = max(a.supply.size for a in self.agents)
        return float(np.min(np.sum([a.supply_over(L) for a in self.agents], axis=0)))

    def with_agents(self, agents: Sequence[Agent]) -> Market:
        """The same market with other agents."""
        return replace(self, agents=tuple(agents))

    def with_uniform_q(self, q: float) -> Market:
        """The market with every Q_i = q·I (the corner of (0, δ]ⁿ used by Algorithm 1)."""
        return self.with_agents([a.with_q(q) for a in self.agents])

    def with_q(self, qs: Sequence[float]) -> Market:
        """The market with Q_i = q_i·I for the given q_i."""
        if len(qs) != self.n:
            raise ValueError("one q per agent")
        return self.with_agents([a.with_q(q) for a, q in zip(self.agents, qs, strict=True)])

    def with_price_threshold(self, price_threshold: float | None) -> Market:
        """The same market with another λ†."""
        return replace(self, price_threshold=price_threshold)

    def with_grid(self, grid: GridConnection | None) -> Market:
        """The same market with another grid connection (``None``: none)."""
        return replace(self, grid=grid)

    def with_terminal_price(self, price: float | None) -> Market:
        """The same market with every terminal weight the cost-to-go at λ̄ = ``price`` (None: Q_i)."""
        return replace(self, terminal_price=price)
