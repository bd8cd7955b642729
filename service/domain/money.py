"""Money: amounts in the community's ISO 4217 currency, rounded once, and a run's settlement.

Sign conventions (the API's fields say the same, each on itself):

* trade e_i(t), kWh: > 0 the building sells to the community (it exports), < 0 it buys;
* payment_i(t) = λ*_t · e_i(t), currency: > 0 the community pays the building, < 0 the building pays;
* grid cost_t = π_t g_t − ρ_t y_t, currency (g import, y export, kWh ≥ 0): > 0 the community pays the grid;
* community balance_t = −Σ_i payment_i(t) − cost_t: what the community keeps (the merchandising
  surplus, zero unless a grid limit binds; without a grid only the rounding of the rows).

So Σ_i payment_i(t) + cost_t + balance_t = 0 (budget balance) holds exactly, in ``Decimal``.

Every amount is the exact product of two binary floats (a price and an energy), rounded once
to the currency's minor unit, half to even; every total is the sum of its rows, so rows sum
exactly to totals.  Pure: no session, no ORM (the stored bridge models in, decimals out).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal

import numpy as np

import service.timegrid as timegrid
from service.bridge import ClearingOutcome

ZERO = Decimal(0)


def quantum(currency: str) -> Decimal:
    """The minor unit of ``currency`` as a Decimal quantum: 0.01 for EUR, 1 for JPY, 0.001 for KWD."""
    return Decimal(1).scaleb(-timegrid.minor_unit(currency))


def amount(price: float, energy: float, unit: Decimal) -> Decimal:
    """price × energy (currency/kWh × kWh), exact, rounded once to ``unit`` (half to even)."""
    return scaled_amount(price_ratio(price), energy, -int(unit.as_tuple().exponent))


def price_ratio(price: float) -> tuple[int, int, bool]:
    """``price`` as :func:`scaled_amount` takes it: its exact ratio a / b and its sign bit."""
    a, b = price.as_integer_ratio()
    return a, b, math.copysign(1.0, price) < 0


def scaled_amount(price: tuple[int, int, bool], energy: float, digits: int) -> Decimal:
    """price × energy for the price :func:`price_ratio` gave, exact, rounded once to ``digits``
    decimals (half to even) in integers; a zero keeps the product's sign, as Decimal's does."""
    a, b, negative = price
    c, d = energy.as_integer_ratio()
    q, r = divmod(a * c * 10**digits, b * d)  # floor: the fraction r / (b d) is in [0, 1)
    twice = 2 * r
    if twice > b * d or (twice == b * d and q & 1):  # half to even
        q += 1
    out = Decimal(q).scaleb(-digits)
    if q == 0 and negative != (math.copysign(1.0, energy) < 0):
        return out.copy_negate()  # Decimal's product of a negative and a positive rounds to -0
    return out


#: x = fl(fl(e·λ)·10^d) is within 2u + u² (u = 2⁻⁵³) of e·λ·10^d relative to it (two roundings;
#: 10^d is exact): where a half of the minor unit is farther from x than twice that, x's rounding
#: is the exact product's (and past 2⁵², or near a half, :func:`scaled_amount` decides)
_MARGIN = 4.5e-16
_FLOAT_BELOW = 2.0**52


#: past this many minor units a row's sum could overflow int64: such payments are kept as Python ints
_INT64_SAFE = 2**62


@dataclass(frozen=True)
class MinorPayments:
    """payment_i(t) = λ_t · e_i(t) of each row i and interval t as :func:`scaled_amount` gives it,
    held as an integer count of the minor unit (``units[i, t]``, exact) and the sign of each zero."""

    #: the amounts in minor units (int64, or Python ints where one is past :data:`_INT64_SAFE`)
    units: np.ndarray
    #: True where the amount is a zero with Decimal's negative sign (the product of opposite signs)
    negative_zero: np.ndarray
    digits: int

    def decimal(self, units: int) -> Decimal:
        """``units`` minor units as a Decimal with the currency's exponent."""
        return Decimal(int(units)).scaleb(-self.digits)

    def row(self, i: int) -> list[Decimal]:
        """Row ``i``'s amounts, each with the currency's exponent and a zero's sign."""
        made: dict[int, Decimal] = {}
        minus_zero = Decimal(0).scaleb(-self.digits).copy_negate()
        line: list[Decimal] = []
        for q, flip in zip(self.units[i].tolist(), self.negative_zero[i].tolist(), strict=True):
            if q == 0 and flip:
                line.append(minus_zero)
                continue
            found = made.get(q)
            if found is None:
                found = made[q] = self.decimal(q)
            line.append(found)
        return line


def minor_payments(prices: Sequence[float], trades: object, digits: int) -> MinorPayments:
    """λ_t · e_i(t) for each row of ``trades`` (rows × intervals) and interval t, each the exact
    product rounded once to ``digits`` decimals (half to even, :func:`scaled_amount`): in floating
    point where the rounding cannot be in doubt, else in integers."""
    lam = np.asarray(prices, dtype=np.float64)
    e = np.asarray(trades, dtype=np.float64).reshape(-1, lam.size)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        x = e * lam * (10.0**digits)
        near = np.abs(x - np.floor(x) - 0.5) <= np.abs(x) * _MARGIN + 1e-300
        sure = (np.abs(x) < _FLOAT_BELOW) & ~near
    units: np.ndarray = np.where(sure, np.rint(x), 0.0).astype(np.int64)
    negative_zero = np.signbit(lam) != np.signbit(e)
    doubtful = np.argwhere(~sure)
    if doubtful.size:
        exact = [scaled_amount(price_ratio(float(lam[t])), float(e[i, t]), digits) for i, t in doubtful.tolist()]
        scaled = [int(d.scaleb(digits)) for d in exact]
        if any(abs(q) >= _INT64_SAFE for q in scaled):
            units = units.astype(object)
        for (i, t), q, d in zip(doubtful.tolist(), scaled, exact, strict=True):
            units[i, t] = q
            negative_zero[i, t] = d.is_zero() and d.is_signed()
    return MinorPayments(units, negative_zero & (units == 0), digits)


def payments_of(prices: Sequence[float], trades: Sequence[Sequence[float]], digits: int) -> list[list[Decimal]]:
    """λ_t · e_i(t) for each row of ``trades`` and interval t, each exactly as :func:`scaled_amount`
    gives it (the exact product rounded once to ``digits`` decimals, half to even, a zero signed
    as Decimal's product)."""
    if not trades:
        return []
    paid = minor_payments(prices, trades, digits)
    return [paid.row(i) for i in range(len(trades))]


@dataclass(frozen=True)
class GridMoney:
    """One interval's grid exchange in money: π_t g_t and ρ_t y_t, each rounded once."""

    import_cost: Decimal
    export_revenue: Decimal

    @property
    def cost(self) -> Decimal:
        """π_t g_t − ρ_t y_t: > 0 the community pays the grid."""
        return self.import_cost - self.export_revenue


@dataclass(frozen=True)
class RunMoney:
    """A run's settlement: each agent's payment per interval (in the snapshot's order, in minor
    units) and the grid's money per interval (None without a grid connection)."""

    paid: MinorPayments
    grid: list[GridMoney] | None
    #: 0 at the currency's minor unit ("0.00"), where every sum starts
    zero: Decimal
    #: the totals' intervals: the delivery (None: every interval; a lookahead's money is advisory)
    firm: int | None = None

    @property
    def width(self) -> int:
        """The run's intervals."""
        return int(self.paid.units.shape[1])

    @property
    def intervals(self) -> int:
        return self.width if self.firm is None else min(self.firm, self.width)

    def payments(self, i: int) -> list[Decimal]:
        """payment_i(t) for every interval t, each a Decimal of the currency's minor unit."""
        return self.paid.row(i)

    def agent_total(self, i: int) -> Decimal:
        return self.paid.decimal(self.paid.units[i, : self.intervals].sum())

    @functools.cached_property
    def _members(self) -> list[Decimal]:
        """Σ_i payment_i(t) for every interval, summed once (totals and balances all read them)."""
        return [self.paid.decimal(q) for q in self.paid.units.sum(axis=0).tolist()]

    def members(self, t: int) -> Decimal:
        """Σ_i payment_i(t): > 0 the community pays its members on balance."""
        return self._members[t]

    def grid_cost(self, t: int) -> Decimal:
        return self.zero if self.grid is None else self.grid[t].cost

    def balance(self, t: int) -> Decimal:
        """The community's balance at t: −Σ_i payment_i(t) − cost_t."""
        return -self.members(t) - self.grid_cost(t)

    @property
    def members_total(self) -> Decimal:
        return sum((self.members(t) for t in range(self.intervals)), self.zero)

    @property
    def grid_cost_total(self) -> Decimal:
        return sum((self.grid_cost(t) for t in range(self.intervals)), self.zero)

    @property
    def balance_total(self) -> Decimal:
        return sum((self.balance(t) for t in range(self.intervals)), self.zero)


def grid_money(outcome: ClearingOutcome, unit: Decimal) -> list[GridMoney] | None:
    """Each interval's π_t g_t and ρ_t y_t of a run cleared with a grid connection (else None)."""
    g = outcome.grid
    if g is None:
        return None
    return [
        GridMoney(amount(pi, imp, unit), amount(rho, exp, unit))
        for pi, imp, rho, exp in zip(g.import_price, g.import_kwh, g.export_price, g.export_kwh, strict=True)
    ]


def run_money(
    outcome: ClearingOutcome, currency: str, *, firm: int | None = None, trades: object | None = None
) -> RunMoney:
    """Each agent's payment λ*_t · e_i(t) per interval and the grid's money, rounded once; the
    totals over the first ``firm`` intervals (the delivery; None: all).  ``trades``: the agents'
    e_i(t) as one array (agents × intervals) where ``outcome`` is without its agents."""
    unit, digits = quantum(currency), timegrid.minor_unit(currency)
    rows = [a.trades for a in outcome.agents] if trades is None else trades
    paid = minor_payments(outcome.prices, rows, digits)
    return RunMoney(paid, grid_money(outcome, unit), ZERO.quantize(unit), firm)


__all__ = [
    "ZERO",
    "GridMoney",
    "MinorPayments",
    "RunMoney",
    "amount",
    "grid_money",
    "minor_payments",
    "payments_of",
    "price_ratio",
    "quantum",
    "run_money",
    "scaled_amount",
]
