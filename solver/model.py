"""The market model: agents with linear dynamics and quadratic utilities (Assumption 2).

Agent i has dynamics x_i(t+1) = A_i x_i(t) + B_i u_i(t) (+ c_i(t) for tracking), utility
f_i = -(x - x̄)ᵀQ_i(x - x̄) - (u - ū)ᵀR_i(u - ū), resource use h_i(u) = uᵀH_i u and excess
supply a_i(t).  A market is a set of agents over a horizon N (``None`` for the infinite
horizon of Section V) with an affordability threshold λ† (``price_threshold``).

Everything is validated once, here, when the dataclasses are built; the numerical code
downstream may assume well-formed, finite, symmetric positive definite data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidMarketError

FloatArray = NDArray[np.float64]

#: relative tolerance of the symmetry check ‖M − Mᵀ‖ ≤ tol·max(1, ‖M‖)
SYMMETRY_TOL = 1e-9


def _where(agent: str | None, name: str) -> str:
    return f"agent '{agent}': {name}" if agent is not None else name


def _has_bool(value: Any) -> bool:
    """Whether ``value`` is a boolean or a (nested) list or tuple holding one."""
    if isinstance(value, (list, tuple)):
        for v in value:
            kind = type(v)
            if kind is float or kind is int:  # the common case, without a call per entry
                continue
            if _has_bool(v):
                return True
        return False
    return isinstance(value, (bool, np.bool_))


def as_array(value: Any, *, agent: str | None, name: str, ndim: int) -> FloatArray:
    """``value`` as a finite float array of dimension ``ndim``, or an InvalidMarketError."""
    if _has_bool(value):
        raise InvalidMarketError(
            f"{_where(agent, name)} must contain numbers, not booleans", agent=agent, field=name, rule="numeric"
        )
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            f"{_where(agent, name)} must be a {'matrix (list of equal-length rows)' if ndim == 2 else 'list'} "
            "of numbers",
            agent=agent,
            field=name,
            rule="shape",
        ) from None
    if arr.ndim != ndim:
        what = {0: "a number", 1: "a list of numbers", 2: "a matrix (list of equal-length rows)"}[ndim]
        raise InvalidMarketError(
            f"{_where(agent, name)} must be {what}, got an array of dimension {arr.ndim}",
            agent=agent,
            field=name,
            rule="shape",
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidMarketError(
            f"{_where(agent, name)} must be finite (no NaN or Inf)", agent=agent, field=name, rule="finite"
        )
    return arr


def check_spd(M: FloatArray, *, agent: str | None, name: str) -> None:
    """Raise unless M is symmetric positive definite; the message reports λ_min(M)."""
    _check_definite(M, agent=agent, name=name, semidefinite=False)


def check_psd(M: FloatArray, *, agent: str | None, name: str) -> None:
    """Raise unless M is symmetric positive semidefinite (λ_min ≥ −1e-12·max(1, max |M|))."""
    _check_definite(M, agent=agent, name=name, semidefinite=True)


def _check_definite(M: FloatArray, *, agent: str | None, name: str, semidefinite: bool) -> None:
    scale = max(1.0, float(np.max(np.abs(M))))
    if float(np.max(np.abs(M - M.T))) > SYMMETRY_TOL * scale:
        raise InvalidMarketError(
            f"{_where(agent, name)} must be symmetric (max |M - Mᵀ| = {float(np.max(np.abs(M - M.T))):.3g})",
            agent=agent,
            field=name,
            rule="symmetric",
        )
    lam_min = float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])
    if (lam_min < -1e-12 * scale) if semidefinite else (lam_min <= 0.0):
        kind = "semidefinite" if semidefinite else "definite"
        raise InvalidMarketError(
            f"{_where(agent, name)} must be symmetric positive {kind} (smallest eigenvalue {lam_min:.6g})",
            agent=agent,
            field=name,
            rule=f"positive_{kind}",
        )


def _bound(value: Any, size: int, *, agent: str, name: str) -> FloatArray | None:
    """A bound as a float array: a number (every entry), a ``size``-vector or one row per interval; NaN refused."""
    if value is None:
        return None
    if _has_bool(value):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must contain numbers, not booleans", agent=agent, field=name, rule="numeric"
        )
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be a number, a list of {size} numbers or one such list per interval",
            agent=agent,
            field=name,
            rule="shape",
        ) from None
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if not (arr.shape == (size,) or (arr.ndim == 2 and arr.shape[1] == size and arr.shape[0] > 0)):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be a number, a list of {size} numbers or one such list per interval, "
            f"got shape {arr.shape}",
            agent=agent,
            field=name,
            rule="shape",
        )
    if np.any(np.isnan(arr)):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be numbers or ±inf (no bound), not NaN",
            agent=agent,
            field=name,
            rule="finite",
        )
    arr.setflags(write=False)
    return arr


def _sized(value: Any, size: int, *, agent: str, name: str, dim: str) -> FloatArray:
    """``value`` as a vector of ``size`` (= ``dim``, d or m) entries, or an InvalidMarketError naming the field."""
    arr = as_array(value, agent=agent, name=name, ndim=1)
    if arr.shape != (size,):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must have {dim} = {size} entries, got {arr.shape[0]}",
            agent=agent,
            field=name,
            rule="shape",
        )
    return arr


def _square(value: Any, n: int, *, agent: str, name: str, dims: str) -> FloatArray:
    M = as_array(value, agent=agent, name=name, ndim=2)
    if M.shape != (n, n):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be {dims}×{dims} = {n}×{n}, got {M.shape[0]}×{M.shape[1]}",
            agent=agent,
            field=name,
            rule="shape",
        )
    return M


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
        H = _square(self.H, m, agent=name, name="H", dims="m")
        R = _square(self.R, m, agent=name, name="R", dims="m")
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
            Q = _square(self.Q, d, agent=name, name="Q", dims="d")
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
        cost = None if self.input_cost is None else _sized(self.input_cost, m, agent=name, name="input_cost", dim="m")
        bounds = {
            key: _bound(getattr(self, key), size, agent=name, name=key)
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
        x0 = _sized(self.x0, d, agent=name, name="x0", dim="d")
        supply = np.atleast_1d(as_array(self.supply, agent=name, name="supply", ndim=int(np.ndim(self.supply))))
        if supply.ndim != 1 or supply.size == 0:
            raise InvalidMarketError(
                f"agent '{name}': supply must be a number or a non-empty list of numbers",
                agent=name,
                field="supply",
                rule="shape",
            )
        x_ref = None if self.x_ref is None else _sized(self.x_ref, d, agent=name, name="x_ref", dim="d")
        offset = None
        if self.offset is not None:
            offset = as_array(self.offset, agent=name, name="offset", ndim=int(np.ndim(self.offset)))
            if not (offset.shape == (d,) or (offset.ndim == 2 and offset.shape[1] == d)):
                raise InvalidMarketError(
                    f"agent '{name}': offset must be a d-vector (d = {d}) or one d-vector per interval",
                    agent=name,
                    field="offset",
                    rule="shape",
                )
        for attr, val in (("A", A), ("B", B), ("H", H), ("R", R), ("Q", Q), ("x0", x0), ("supply", supply)):
            val.setflags(write=False)
            object.__setattr__(self, attr, val)
        object.__setattr__(self, "x_ref", x_ref)
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "g", lin)
        object.__setattr__(self, "input_cost", cost)
        for key, value in bounds.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "q", q)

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


def _grid_series(value: Any, name: str, *, limit: bool) -> FloatArray:
    """One of a grid connection's per-interval series as a float array (N,); errors name ``grid.<name>``.

    Prices must be finite; limits may hold ``np.inf`` (unlimited) but not NaN and are ≥ 0.
    """
    field_name = f"grid.{name}"
    if _has_bool(value):
        raise InvalidMarketError(f"{field_name} must contain numbers, not booleans", field=field_name, rule="numeric")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            f"{field_name} must be a list of numbers (one per interval)", field=field_name, rule="shape"
        ) from None
    if arr.ndim != 1 or arr.size == 0:
        raise InvalidMarketError(
            f"{field_name} must be a non-empty list of numbers (one per interval), got an array of dimension "
            f"{arr.ndim}",
            field=field_name,
            rule="shape",
        )
    if limit:
        if np.any(np.isnan(arr)):
            raise InvalidMarketError(
                f"{field_name} must be numbers or inf (unlimited), not NaN", field=field_name, rule="finite"
            )
        bad = np.flatnonzero(arr < 0.0)
        if bad.size:
            t = int(bad[0])
            raise InvalidMarketError(
                f"{field_name} must be ≥ 0 at every interval (inf = unlimited); {field_name}[{t}] = {arr[t]:.6g}",
                field=field_name,
                rule="negative",
            )
    elif not np.all(np.isfinite(arr)):
        raise InvalidMarketError(f"{field_name} must be finite (no NaN or Inf)", field=field_name, rule="finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class GridConnection:
    """The community's connection to the grid over the horizon (one value per interval t).

    ``import_price`` π_t and ``export_price`` ρ_t ≤ π_t are in the currency of the agents'
    utilities per unit of resource — the unit of the price λ_t (currency/kWh in the
    community microgrid).  ``import_limit`` G_t ≥ 0 and ``export_limit`` E_t ≥ 0 bound the
    energy imported g_t and exported y_t per interval; ``None`` or ``np.inf`` entries mean
    unlimited.  With it the welfare problem is

        minimise Σ_i J_i + Σ_t (π_t g_t − ρ_t y_t)
        s.t.     Σ_i h_i(u_i(t)) ≤ C(t) + g_t − y_t,  0 ≤ g_t ≤ G_t,  0 ≤ y_t ≤ E_t

    (docs/grid.md).  Checked here once: finite prices, ρ_t ≤ π_t, limits ≥ 0, equal lengths,
    and π_t ≥ 0 where the import is unlimited (else importing without end would pay and the
    problem would be unbounded).  The market checks the length against its horizon N.
    """

    import_price: FloatArray
    export_price: FloatArray
    import_limit: FloatArray | None = None
    export_limit: FloatArray | None = None

    def __post_init__(self) -> None:
        pi = _grid_series(self.import_price, "import_price", limit=False)
        rho = _grid_series(self.export_price, "export_price", limit=False)
        limits = {
            name: None if value is None else _grid_series(value, name, limit=True)
            for name, value in (("import_limit", self.import_limit), ("export_limit", self.export_limit))
        }
        for name, arr in (("export_price", rho), *limits.items()):
            if arr is not None and arr.size != pi.size:
                raise InvalidMarketError(
                    f"grid.{name} must have as many values as grid.import_price ({pi.size}), got {arr.size}",
                    field=f"grid.{name}",
                    rule="length",
                )
        above = np.flatnonzero(rho > pi)
        if above.size:
            t = int(above[0])
            raise InvalidMarketError(
                f"grid.export_price must not exceed grid.import_price (ρ_t ≤ π_t, else importing to export "
                f"pays without end); at t = {t}: ρ = {rho[t]:.6g} > π = {pi[t]:.6g}",
                field="grid.export_price",
                rule="export_above_import",
            )
        G = limits["import_limit"]
        unlimited = np.ones(pi.size, dtype=bool) if G is None else np.isinf(G)
        negative = np.flatnonzero(unlimited & (pi < 0.0))
        if negative.size:
            t = int(negative[0])
            raise InvalidMarketError(
                f"grid.import_price must be ≥ 0 where the import is unlimited (else importing without end "
                f"pays and the welfare problem is unbounded); at t = {t}: π = {pi[t]:.6g}",
                field="grid.import_price",
                rule="unbounded",
            )
        object.__setattr__(self, "import_price", pi)
        object.__setattr__(self, "export_price", rho)
        object.__setattr__(self, "import_limit", G)
        object.__setattr__(self, "export_limit", limits["export_limit"])

    @property
    def horizon(self) -> int:
        """The number of intervals the connection covers."""
        return int(self.import_price.size)

    @property
    def import_capacity(self) -> FloatArray:
        """G_t for every t, ``np.inf`` where unlimited."""
        return np.full(self.horizon, np.inf) if self.import_limit is None else np.asarray(self.import_limit)

    @property
    def export_capacity(self) -> FloatArray:
        """E_t for every t, ``np.inf`` where unlimited."""
        return np.full(self.horizon, np.inf) if self.export_limit is None else np.asarray(self.export_limit)

    @property
    def unlimited_import(self) -> bool:
        """True when G_t = ∞ at every interval (then λ*_t ≤ π_t everywhere)."""
        return bool(np.all(np.isinf(self.import_capacity)))

    @property
    def unlimited_export(self) -> bool:
        """True when E_t = ∞ at every interval (then λ*_t ≥ max(0, ρ_t) everywhere)."""
        return bool(np.all(np.isinf(self.export_capacity)))

    @property
    def has_limits(self) -> bool:
        """True when some G_t or E_t is finite (the dual gains piecewise-linear terms there)."""
        return not (self.unlimited_import and self.unlimited_export)

    @property
    def box_dual(self) -> bool:
        """True when every limit is 0 or ∞: the dual is then d(λ) on the box of :meth:`price_bounds`
        (a zero limit removes its term), which the Newton engine solves; a limit strictly
        between 0 and ∞ adds a non-smooth term −G_t (λ_t − π_t)⁺ or −E_t (ρ_t − λ_t)⁺."""
        limits = np.concatenate([self.import_capacity, self.export_capacity])
        return bool(np.all(np.isinf(limits) | (limits == 0.0)))

    def price_bounds(self) -> tuple[FloatArray, FloatArray]:
        """(lo, hi) of the dual box: lo_t = max(0, ρ_t) where E_t = ∞ else 0, hi_t = π_t where
        G_t = ∞ else ∞ (lo ≤ hi by the checks above); the whole dual when :attr:`box_dual`."""
        lo = np.where(np.isinf(self.export_capacity), np.maximum(self.export_price, 0.0), 0.0)
        hi = np.where(np.isinf(self.import_capacity), self.import_price, np.inf)
        return lo, hi

    def window(self, start: int, stop: int) -> GridConnection:
        """The connection over intervals start..stop−1 (a rolling window)."""
        cut = slice(start, stop)
        return GridConnection(
            import_price=self.import_price[cut],
            export_price=self.export_price[cut],
            import_limit=None if self.import_limit is None else self.import_limit[cut],
            export_limit=None if self.export_limit is None else self.export_limit[cut],
        )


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
                _check_grid(grid, N, C)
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


def _check_grid(grid: GridConnection, N: int, C: FloatArray) -> None:
    """The grid covers the N intervals, and Assumption 1 with a grid: C(t) ≥ 0 and C(t) + G_t > 0."""
    if not isinstance(grid, GridConnection):
        raise InvalidMarketError("grid must be a solver.GridConnection", field="grid", rule="type")
    if grid.horizon != N:
        raise InvalidMarketError(
            f"grid.import_price must have N = {N} values (one per interval), got {grid.horizon}",
            field="grid.import_price",
            rule="length",
        )
    negative = np.flatnonzero(C < 0.0)
    if negative.size:
        t = int(negative[0])
        raise InvalidMarketError(
            f"Assumption 1 fails: with a grid connection the total excess supply C(t) = Σ a_i(t) must be ≥ 0 "
            f"at every interval; C({t}) = {C[t]:.6g}",
            field="supply",
            rule="assumption_1",
        )
    empty = np.flatnonzero(C + grid.import_capacity <= 0.0)
    if empty.size:
        t = int(empty[0])
        raise InvalidMarketError(
            f"Assumption 1 fails: with a grid connection C(t) + G_t must be > 0 at every interval (supply or "
            f"import); at t = {t}: C = {C[t]:.6g}, import limit G = {grid.import_capacity[t]:.6g}",
            field="supply",
            rule="assumption_1",
        )
