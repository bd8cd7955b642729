"""Plots of a clearing run: the price trajectory (SVG or PNG) and the schedules (SVG).

Same authorization as ``GET /clearings/{id}``: the admin, or an agent of the run's
community (which sees its own schedule only).  Sync handlers: matplotlib renders on
FastAPI's thread pool, never on the event loop.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

import service.domain.charts as plots
import service.domain.dashboards as views
from service.schemas import TimeZoneName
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
        200: {"content": {plots.media_type(fmt): {}}, "description": description},
        403: PROBLEM,
        404: PROBLEM,
        409: {**PROBLEM, "description": "the run has not succeeded (no prices yet)"},
        422: PROBLEM,
    }


_PRICES = "λ*_t (currency/kWh) over the interval start times, λ† dashed, binding intervals shaded"


@router.get(
    "/clearings/{run_id}/prices.svg",
    summary="The run's price trajectory as SVG",
    response_class=Response,
    responses=_image("svg", description=_PRICES),
)
async def prices_svg(run_id: int, caller: CallerDep, tz: TimeZone = None) -> Response:
    body = await caller.read(lambda s, p: views.prices_plot(s, p, run_id, "svg", tz))
    return Response(body, media_type=plots.media_type("svg"), headers=CACHE)


@router.get(
    "/clearings/{run_id}/prices.png",
    summary="The run's price trajectory as PNG",
    response_class=Response,
    responses=_image("png", description=_PRICES),
)
async def prices_png(run_id: int, caller: CallerDep, tz: TimeZone = None) -> Response:
    body = await caller.read(lambda s, p: views.prices_plot(s, p, run_id, "png", tz))
    return Response(body, media_type=plots.media_type("png"), headers=CACHE)


@router.get(
    "/clearings/{run_id}/schedule.svg",
    summary="Each agent's energy use and trade per interval as SVG (an agent sees only its own)",
    response_class=Response,
    responses=_image("svg", description="h_i(t) and e_i(t), kWh per interval, one line per visible agent"),
)
async def schedule_svg(run_id: int, caller: CallerDep, tz: TimeZone = None) -> Response:
    body = await caller.read(lambda s, p: views.schedule_plot(s, p, run_id, "svg", tz))
    return Response(body, media_type=plots.media_type("svg"), headers=CACHE)
