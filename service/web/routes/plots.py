"""Plots of a clearing run: the price trajectory (SVG or PNG), the schedules and the payments (SVG).

Same authorization as ``GET /clearings/{id}``: the admin, or an agent of the run's
community (which sees its own schedule only).  Rendering runs in the caller's read unit
of work on the thread pool, never on the event loop.  One endpoint factory,
:func:`_add_plot`, registers each ``<plot>.<format>`` route.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from sqlalchemy.orm import Session

import service.domain.dashboards as dashboards
import service.domain.plot_formats as plot_formats
from microclear_client.models import TimeZoneName
from service.domain.auth import Principal
from service.web.deps import CallerDep
from service.web.errors import PROBLEM

router = APIRouter(tags=["plots"])
#: a succeeded run never changes: let the browser keep its plot (private: it depends on the token)
CACHE = {"Cache-Control": "private, max-age=3600"}

TimeZone = Annotated[
    TimeZoneName | None,
    Query(
        description="IANA time zone of the time axis, e.g. `Europe/Berlin` (default: the community's time zone)",
        examples=["Europe/Berlin"],
    ),
]


def _image(fmt: str, *, description: str) -> dict[int | str, dict[str, Any]]:
    return {
        200: {"content": {plot_formats.media_type(fmt): {}}, "description": description},
        403: PROBLEM,
        404: PROBLEM,
        409: {**PROBLEM, "description": "the run has not succeeded (no prices yet)"},
        422: PROBLEM,
    }


Plot = Callable[[Session, Principal, int, str, str | None], bytes]


def _add_plot(name: str, fmt: str, plot: Plot, *, summary: str, description: str) -> None:
    """``GET /clearings/{run_id}/<name>.<fmt>``: ``plot`` of the run as ``fmt`` (svg or png)."""

    async def endpoint(run_id: int, caller: CallerDep, tz: TimeZone = None) -> Response:
        body = await caller.read(lambda s, p: plot(s, p, run_id, fmt, tz))
        return Response(body, media_type=plot_formats.media_type(fmt), headers=CACHE)

    router.add_api_route(
        f"/clearings/{{run_id}}/{name}.{fmt}",
        endpoint,
        methods=["GET"],
        name=f"{name}_{fmt}",
        summary=summary,
        response_class=Response,
        responses=_image(fmt, description=description),
    )


_PRICES = (
    "λ*_t (currency/kWh) over the interval start times; λ† dashed (or named in a note when it is off the scale "
    "of the prices), intervals priced above λ† drawn red, binding intervals shaded (a note when all bind)"
)
for _fmt in ("svg", "png"):
    _add_plot(
        "prices",
        _fmt,
        dashboards.prices_plot,
        summary=f"The run's price trajectory as {_fmt.upper()}",
        description=_PRICES,
    )
_add_plot(
    "schedule",
    "svg",
    dashboards.schedule_plot,
    summary="Each agent's energy use and trade per interval as SVG (an agent sees only its own)",
    description="h_i(t) and e_i(t), kWh per interval, one line per visible agent; a battery's and an EV's state of "
    "charge x_i(t), kWh at each interval edge, in a third panel (an EV's line has gaps while it is away)",
)
_add_plot(
    "payments",
    "svg",
    dashboards.payments_plot,
    summary="Each building's payment per interval and its total as SVG (an agent sees only its own)",
    description="λ*_t·e_i(t) in the community's currency (> 0 paid to the building), one colour per building",
)

__all__ = ["router"]
