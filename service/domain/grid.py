"""A community's grid connection: its constants, its tariff series, and its values over a window.

The connection (``community.grid``) has an import price π_t and an export price ρ_t ≤ π_t
(currency/kWh) and optional import / export limits G_t, E_t (kWh per interval).  Each is a
constant on the community (create / PATCH) and may be uploaded as a time series like a forecast
(``PUT /communities/{id}/grid/series/{quantity}``, JSON or CSV, recorded with its belief time).
For each interval of a window the latest upload recorded by the clearing's ``as_of`` wins, else
the constant; a price with neither is missing (422 ``missing-tariff`` naming the first interval),
a limit with neither is unlimited.  ρ_t ≤ π_t is checked at each boundary: the constants, every
upload against the other price as known then, and every window that is frozen.
"""

from __future__ import annotations

from datetime import timedelta
from typing import get_args

from pydantic import ValidationError
from sqlalchemy.orm import Session

import service.domain.series as series
import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.models import TariffPut, TariffQuantity, TariffRead
from service.domain.auth import Principal, require_admin, require_member
from service.domain.communities import community_or_404
from service.domain.inputs import PRICES, export_above_import, first_export_above_import, tariff_over
from service.problems import ProblemError
from service.store.models import Tariff, utcnow

QUANTITIES: tuple[str, ...] = get_args(TariffQuantity)


def price_factor(unit: str, currency: str) -> float:
    """The factor from ``unit`` to currency/kWh: ``<CUR>/kWh`` 1, ``<CUR>/MWh`` 1/1000 (422 otherwise)."""
    factors = {f"{currency}/kWh": 1.0, f"{currency}/MWh": 1e-3}
    if unit not in factors:
        raise ProblemError(
            422,
            "validation",
            f"unit {unit!r} is not a price in the community's currency; give {currency}/kWh or {currency}/MWh",
            field="unit",
        )
    return factors[unit]


def _quantity(quantity: str) -> str:
    if quantity not in QUANTITIES:
        raise ProblemError(
            404,
            "not-found",
            f"a grid connection has no series {quantity!r}; it has {', '.join(QUANTITIES)}",
            resource="grid series",
        )
    return quantity


def tariff_read(t: Tariff) -> TariffRead:
    return TariffRead(
        community_id=t.community_id,
        quantity=t.quantity,
        version=t.version,
        start=t.start_at,
        end=t.end_at,
        resolution=timegrid.format_resolution(timedelta(minutes=t.resolution_minutes)),
        unit=t.unit,
        values=[float(v) for v in t.values],
        recorded_at=t.recorded_at,
    )


def put_tariff(session: Session, p: Principal, community_id: int, quantity: str, body: TariffPut | bytes) -> TariffRead:
    """A new upload of one of the grid connection's series (admin): on the grid, converted to
    currency/kWh or kWh per interval, limits ≥ 0, and ρ_t ≤ π_t against the other price as known now."""
    require_admin(p)
    c = community_or_404(session, community_id)
    quantity = _quantity(quantity)
    if c.grid is None:
        raise ProblemError(
            422,
            "validation",
            f"community {c.id} has no grid connection; set one first (PATCH /communities/{c.id} with grid)",
            field="grid",
            rule="no-grid",
        )
    step = timedelta(minutes=c.interval_minutes)
    if isinstance(body, bytes):
        units = [f"{c.currency}/kWh", f"{c.currency}/MWh"] if quantity in PRICES else ["kWh", "Wh", "kW", "W"]
        data = series.parse_csv(body, quantity=quantity, step=step, units=units)
        try:
            body = TariffPut.model_validate(data)
        except ValidationError as exc:
            raise series.validation_problem(exc) from None
    start, _ = series.check_series(c, start=body.start, resolution=body.resolution)
    if quantity in PRICES:
        factor = price_factor(body.unit, c.currency)
        values = [v * factor for v in body.values]
        series.require_within(values, series.MAX_PRICE, what="a price", unit=f"{c.currency}/kWh")
    else:
        values = series.to_kwh(body.values, body.unit, step)
        series.require_within(values, series.MAX_LIMIT_KWH, what="a grid limit per interval", unit="kWh")
        negative = next((k for k, v in enumerate(values) if v < 0), None)
        if negative is not None:
            raise ProblemError(
                422,
                "validation",
                f"values[{negative}]: a limit is ≥ 0 kWh per interval (omit it for unlimited)",
                field=f"values[{negative}]",
                rule="negative",
            )
    if quantity in PRICES:  # ρ_t ≤ π_t against the other price as known now (its uploads, else its constant)
        other = "export_price" if quantity == "import_price" else "import_price"
        end = start + step * len(values)
        known = repo.tariffs_overlapping(session, c.id, start=start, end=end, as_of=utcnow()).get(other, [])
        counterpart, _ = tariff_over(c, known, other, start=start, intervals=len(values))
        mine: list[float | None] = list(values)
        pi, rho = (mine, counterpart) if quantity == "import_price" else (counterpart, mine)
        k = first_export_above_import(pi, rho)
        if k is not None:
            raise export_above_import(start + k * step, pi[k], rho[k])
    t = repo.add_tariff(
        session, c.id, quantity, values, start_at=start, resolution_minutes=c.interval_minutes, unit=body.unit
    )
    return tariff_read(t)


def list_tariffs(session: Session, p: Principal, community_id: int, quantity: str) -> list[TariffRead]:
    """Every upload of one of the grid connection's series, oldest first (admin or a member)."""
    require_member(p, community_id)
    community_or_404(session, community_id)
    return [tariff_read(t) for t in repo.list_tariffs(session, community_id, _quantity(quantity))]


__all__ = ["QUANTITIES", "list_tariffs", "price_factor", "put_tariff", "tariff_read"]
