"""The community's grid connection (docs/grid.md, beyond the paper): import g_t ≤ G_t at π_t and
export y_t ≤ E_t at ρ_t ≤ π_t, one value per interval; validated when built, and checked against a
market's horizon and Assumption 1 (:func:`check_grid`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InvalidMarketError
from .validation import FloatArray, has_bool

__all__ = ["GridConnection", "check_grid", "grid_series"]


def grid_series(value: Any, name: str, *, limit: bool) -> FloatArray:
    """One of a grid connection's per-interval series as a float array (N,); errors name ``grid.<name>``.

    Prices must be finite; limits may hold ``np.inf`` (unlimited) but not NaN and are ≥ 0.
    """
    field_name = f"grid.{name}"
    if has_bool(value):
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
        pi = grid_series(self.import_price, "import_price", limit=False)
        rho = grid_series(self.export_price, "export_price", limit=False)
        limits = {
            name: None if value is None else grid_series(value, name, limit=True)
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


def check_grid(grid: GridConnection, N: int, C: FloatArray) -> None:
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
