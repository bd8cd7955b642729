"""Communities, their agents (buildings) and the agents' PV forecasts.

Creating a community and registering an agent are rate-limited; agent registration and
forecast uploads are idempotent (declared on :data:`idempotent`, whose routes are
:class:`~service.web.idempotency.IdempotentRoute`).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Annotated, Any, Literal, TypeVar
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import AwareDatetime, BaseModel, ValidationError

import microclear_client.models as api
import service.domain.agents as agents
import service.domain.communities as communities
import service.domain.grid as grid
import service.domain.oauth as oauth
import service.domain.pv as pv
import service.domain.runs as runs
import service.domain.settlement as settlement
import service.domain.uploads as uploads
from service.store.repository import RunQuery
from service.web.deps import CallerDep
from service.web.idempotency import IdempotentRoute
from service.web.ratelimit import RATE_LIMITED

M = TypeVar("M", bound=BaseModel)

#: the period of a price curve or a statement, and its format
PeriodFrom = Annotated[AwareDatetime, Query(alias="from", description="first interval, ISO 8601 with offset")]
PeriodTo = Annotated[AwareDatetime, Query(alias="to", description="end (exclusive), ISO 8601 with offset")]
Format = Annotated[Literal["json", "csv"], Query(alias="format", description="json (default) or csv")]
JSON_OR_CSV: dict[int | str, dict[str, Any]] = {
    200: {"content": {"text/csv": {"schema": {"type": "string"}}}, "description": "JSON, or CSV rows (format=csv)"}
}

router = APIRouter(prefix="/communities", tags=["communities"])
#: routes on which a repeated Idempotency-Key gets the first answer (included in :data:`router`)
idempotent = APIRouter(route_class=IdempotentRoute)


@router.post("", status_code=201, summary="Create a community (admin)", dependencies=[RATE_LIMITED])
async def create_community(body: api.CommunityCreate, caller: CallerDep) -> api.CommunityCreated:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: communities.create_community(s, p, body, limits=limits))


COMMUNITIES_PAGE, COMMUNITIES_PAGE_MAX = 100, 500


@router.get(
    "",
    summary="List communities (admin), oldest first, a page at a time",
    responses={200: {"description": 'a page of communities; `Link: <…>; rel="next"` when more remain'}},
)
async def list_communities(
    caller: CallerDep,
    response: Response,
    limit: Annotated[
        int, Query(ge=1, le=COMMUNITIES_PAGE_MAX, description="communities per page", examples=[20])
    ] = COMMUNITIES_PAGE,
    after: Annotated[
        int | None, Query(ge=0, description="only communities with an id above this (the next page's cursor)")
    ] = None,
) -> list[api.CommunityRead]:
    """The communities by id; follow the ``Link`` header (``rel="next"``) for the rest."""
    page = await caller.read(lambda s, p: communities.list_communities(s, p, limit=limit + 1, after=after))
    if len(page) > limit:  # one more than asked for says whether a next page exists
        page = page[:limit]
        response.headers["Link"] = f'</communities?{urlencode({"limit": limit, "after": page[-1].id})}>; rel="next"'
    return page


@router.get("/{community_id}", summary="A community (admin or its agents)")
async def get_community(community_id: int, caller: CallerDep) -> api.CommunityRead:
    return await caller.read(lambda s, p: communities.get_community(s, p, community_id))


@router.patch(
    "/{community_id}",
    summary="Change λ†, the default window, the name, the time zone, the missing-data policy, the imbalance "
    "prices or the grid connection (admin); kept in the history",
    dependencies=[RATE_LIMITED],
)
async def update_community(community_id: int, body: api.CommunityUpdate, caller: CallerDep) -> api.CommunityRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: communities.update_community(s, p, community_id, body, limits=limits))


@router.post(
    "/{community_id}/archive",
    summary="Archive a community (admin): its data kept, its tokens revoked, its schedules stopped, no more clearing",
)
async def archive_community(community_id: int, caller: CallerDep) -> api.CommunityRead:
    return await caller.write(lambda s, p: communities.archive_community(s, p, community_id))


@router.get("/{community_id}/history", summary="Every change of the community's settings, oldest first (admin)")
async def community_history(community_id: int, caller: CallerDep) -> list[api.CommunityChangeRead]:
    return await caller.read(lambda s, p: communities.community_history(s, p, community_id))


@idempotent.post(
    "/{community_id}/agents",
    status_code=201,
    summary="Register an agent (enrollment key or admin)",
    dependencies=[RATE_LIMITED],
)
async def register_agent(community_id: int, body: api.AgentCreate, caller: CallerDep) -> api.AgentCreated:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: agents.register_agent(s, p, community_id, body, limits=limits))


@router.get("/{community_id}/agents", summary="List agents (admin)")
async def list_agents(community_id: int, caller: CallerDep) -> list[api.AgentRead]:
    return await caller.read(lambda s, p: agents.list_agents(s, p, community_id))


@router.get("/{community_id}/agents/{agent_id}", summary="An agent (itself or admin)")
async def get_agent(community_id: int, agent_id: int, caller: CallerDep) -> api.AgentRead:
    return await caller.read(lambda s, p: agents.get_agent(s, p, community_id, agent_id))


@router.patch("/{community_id}/agents/{agent_id}", summary="Update an agent; q above the cap is rejected")
async def update_agent(community_id: int, agent_id: int, body: api.AgentUpdate, caller: CallerDep) -> api.AgentRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: agents.update_agent(s, p, community_id, agent_id, body, limits=limits))


@router.get(
    "/{community_id}/agents/{agent_id}/history",
    summary="Every change of an agent's description (a building's physical parameters), oldest first",
)
async def agent_history(community_id: int, agent_id: int, caller: CallerDep) -> list[api.AgentChangeRead]:
    return await caller.read(lambda s, p: agents.agent_history(s, p, community_id, agent_id))


@router.post(
    "/{community_id}/agents/{agent_id}/token",
    summary="Issue an agent a new bearer token (admin); the old one stops working. Tokens are stored hashed, "
    "so a lost one can only be replaced",
    dependencies=[RATE_LIMITED],
)
async def rotate_agent_token(community_id: int, agent_id: int, caller: CallerDep) -> api.TokenIssued:
    return await caller.write(lambda s, p: agents.rotate_agent_token(s, p, community_id, agent_id))


@router.post(
    "/{community_id}/agents/{agent_id}/ven-client",
    status_code=201,
    summary="Issue an agent OpenADR 3 VEN client credentials (itself or admin): a client id and a secret, shown "
    "once, for the OAuth 2.0 token endpoint; a previous client stops working",
    dependencies=[RATE_LIMITED],
)
async def issue_ven_client(
    community_id: int, agent_id: int, caller: CallerDep, request: Request
) -> api.VenClientIssued:
    token_url = str(request.url_for("openadr_token"))
    return await caller.write(lambda s, p: oauth.issue_ven_client(s, p, community_id, agent_id, token_url))


@router.delete(
    "/{community_id}/agents/{agent_id}/ven-client",
    status_code=204,
    summary="Remove an agent's OpenADR 3 VEN client (itself or admin): its access tokens stop working at once",
)
async def revoke_ven_client(community_id: int, agent_id: int, caller: CallerDep) -> Response:
    await caller.write(lambda s, p: oauth.revoke_ven_client(s, p, community_id, agent_id))
    return Response(status_code=204)


@router.post(
    "/{community_id}/enrollment-key",
    summary="Issue the community a new enrollment key (admin); the old one stops working, agents keep their tokens",
    dependencies=[RATE_LIMITED],
)
async def rotate_enrollment_key(community_id: int, caller: CallerDep) -> api.EnrollmentKeyIssued:
    return await caller.write(lambda s, p: communities.rotate_enrollment_key(s, p, community_id))


@router.delete("/{community_id}/agents/{agent_id}", status_code=204, summary="Remove an agent (itself or admin)")
async def delete_agent(community_id: int, agent_id: int, caller: CallerDep) -> Response:
    def delete(s: Any, p: Any) -> None:
        settlement.settle_community(s, p, community_id)  # a final day keeps the lines it had
        agents.delete_agent(s, p, community_id, agent_id)

    await caller.write(delete)
    return Response(status_code=204)


def _series_body(model: type[M]) -> Callable[[Request], Awaitable[M | bytes]]:
    """A series upload's body: a JSON ``model``, or the raw ``text/csv`` (parsed by the domain
    layer against the community's resolution)."""

    async def parse(request: Request) -> M | bytes:
        raw = await request.body()
        if request.headers.get("content-type", "").split(";")[0].strip().lower() == "text/csv":
            return raw
        try:
            return model.model_validate_json(raw)
        except ValidationError as exc:
            raise RequestValidationError(
                [{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False)]
            ) from None

    return parse


def _series_doc(model: type[BaseModel], unit: str) -> dict[str, Any]:
    csv_example = f"start,{unit}\n2026-10-25T00:00:00+02:00,0.0\n2026-10-25T00:15:00+02:00,0.1\n"
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}},
                "text/csv": {"schema": {"type": "string"}, "example": csv_example},
            },
        }
    }


ForecastBody = Annotated[api.ForecastPut | bytes, Depends(_series_body(api.ForecastPut))]
AmbientBody = Annotated[api.AmbientPut | bytes, Depends(_series_body(api.AmbientPut))]
MeteredBody = Annotated[api.MeteredPut | bytes, Depends(_series_body(api.MeteredPut))]
BaseLoadBody = Annotated[api.BaseLoadPut | bytes, Depends(_series_body(api.BaseLoadPut))]


@idempotent.put(
    "/{community_id}/agents/{agent_id}/forecast",
    summary="Upload a PV forecast: a time series (JSON or text/csv), or N values for the default window",
    openapi_extra=_series_doc(api.ForecastPut, "kWh"),
    dependencies=[RATE_LIMITED],
)
async def put_forecast(community_id: int, agent_id: int, body: ForecastBody, caller: CallerDep) -> api.ForecastRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: uploads.put_forecast(s, p, community_id, agent_id, body, limits=limits))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/forecast/pv",
    summary="Build a PV forecast from the array (kWp, tilt, azimuth, site, losses) and a weather series "
    "(irradiance; pvlib, PVWatts) and store it as the agent's PV upload (the optional extra microclear[pv])",
    dependencies=[RATE_LIMITED],
    responses={501: {"description": "pvlib is not installed on the server"}},
)
async def build_pv_forecast(
    community_id: int, agent_id: int, body: api.PVForecastBuild, caller: CallerDep
) -> api.ForecastRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: pv.build_forecast(s, p, community_id, agent_id, body, limits=limits))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/ambient",
    summary="Upload a building's ambient-temperature forecast (°C): a time series, JSON or text/csv",
    openapi_extra=_series_doc(api.AmbientPut, "°C"),
    dependencies=[RATE_LIMITED],
)
async def put_ambient(community_id: int, agent_id: int, body: AmbientBody, caller: CallerDep) -> api.AmbientRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: uploads.put_ambient(s, p, community_id, agent_id, body, limits=limits))


@router.get("/{community_id}/agents/{agent_id}/ambient", summary="Every ambient-temperature upload of a building")
async def list_ambient(community_id: int, agent_id: int, caller: CallerDep) -> list[api.AmbientRead]:
    return await caller.read(lambda s, p: uploads.list_ambient(s, p, community_id, agent_id))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/metered",
    summary="Upload a building's metered net energy (> 0 exported), intervals that have ended: JSON or text/csv",
    openapi_extra=_series_doc(api.MeteredPut, "kWh"),
    dependencies=[RATE_LIMITED],
)
async def put_metered(community_id: int, agent_id: int, body: MeteredBody, caller: CallerDep) -> api.MeteredRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: uploads.put_metered(s, p, community_id, agent_id, body, limits=limits))


@router.get("/{community_id}/agents/{agent_id}/metered", summary="Every metered upload of a building, oldest first")
async def list_metered(community_id: int, agent_id: int, caller: CallerDep) -> list[api.MeteredRead]:
    return await caller.read(lambda s, p: uploads.list_metered(s, p, community_id, agent_id))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/base-load",
    summary="Upload an agent's base load (kWh per interval, taken from its PV): a time series, JSON or text/csv",
    openapi_extra=_series_doc(api.BaseLoadPut, "kWh"),
    dependencies=[RATE_LIMITED],
)
async def put_base_load(community_id: int, agent_id: int, body: BaseLoadBody, caller: CallerDep) -> api.BaseLoadRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: uploads.put_base_load(s, p, community_id, agent_id, body, limits=limits))


@router.get("/{community_id}/agents/{agent_id}/base-load", summary="Every base-load upload of an agent, oldest first")
async def list_base_load(community_id: int, agent_id: int, caller: CallerDep) -> list[api.BaseLoadRead]:
    return await caller.read(lambda s, p: uploads.list_base_load(s, p, community_id, agent_id))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/state",
    summary="Report a measured state: x at a time (a building: its indoor temperature)",
    dependencies=[RATE_LIMITED],
)
async def put_state(community_id: int, agent_id: int, body: api.StatePut, caller: CallerDep) -> api.StateRead:
    return await caller.write(lambda s, p: uploads.put_state(s, p, community_id, agent_id, body))


@idempotent.put(
    "/{community_id}/agents/{agent_id}/sessions",
    summary="Upload an EV's charging sessions over a span (replacing the ones known there)",
    dependencies=[RATE_LIMITED],
)
async def put_sessions(
    community_id: int, agent_id: int, body: api.EvSessionsPut, caller: CallerDep
) -> api.EvSessionsRead:
    return await caller.write(lambda s, p: uploads.put_sessions(s, p, community_id, agent_id, body))


@router.get("/{community_id}/agents/{agent_id}/sessions", summary="An EV's charging sessions not yet ended")
async def list_sessions(community_id: int, agent_id: int, caller: CallerDep) -> api.EvSessionsRead:
    return await caller.read(lambda s, p: uploads.list_sessions(s, p, community_id, agent_id))


@router.get("/{community_id}/agents/{agent_id}/state", summary="The latest measured state")
async def get_state(community_id: int, agent_id: int, caller: CallerDep) -> api.StateRead:
    return await caller.read(lambda s, p: uploads.get_state(s, p, community_id, agent_id))


@router.get("/{community_id}/agents/{agent_id}/forecast", summary="The latest forecast")
async def get_forecast(community_id: int, agent_id: int, caller: CallerDep) -> api.ForecastRead:
    return await caller.read(lambda s, p: uploads.get_forecast(s, p, community_id, agent_id))


@router.get("/{community_id}/agents/{agent_id}/forecasts", summary="Every forecast version")
async def list_forecasts(community_id: int, agent_id: int, caller: CallerDep) -> list[api.ForecastRead]:
    return await caller.read(lambda s, p: uploads.list_forecasts(s, p, community_id, agent_id))


TariffBody = Annotated[api.TariffPut | bytes, Depends(_series_body(api.TariffPut))]


@idempotent.put(
    "/{community_id}/grid/series/{quantity}",
    summary="Upload a series of the grid connection (admin): a price (EUR/kWh, EUR/MWh) or a limit (kWh per "
    "interval), JSON or text/csv",
    openapi_extra=_series_doc(api.TariffPut, "EUR/kWh"),
    dependencies=[RATE_LIMITED],
)
async def put_tariff(
    community_id: int, quantity: api.TariffQuantity, body: TariffBody, caller: CallerDep
) -> api.TariffRead:
    return await caller.write(lambda s, p: grid.put_tariff(s, p, community_id, quantity, body))


@router.get(
    "/{community_id}/grid/series/{quantity}",
    summary="Every upload of one of the grid connection's series, oldest first (admin or its agents)",
)
async def list_tariffs(community_id: int, quantity: api.TariffQuantity, caller: CallerDep) -> list[api.TariffRead]:
    return await caller.read(lambda s, p: grid.list_tariffs(s, p, community_id, quantity))


RUNS_PAGE = 50
RUNS_PAGE_MAX = 500


@router.get(
    "/{community_id}/clearings",
    summary="The community's clearing runs, newest first, a page at a time: summaries, or with the schedules "
    "(include=schedules)",
    responses={200: {"description": 'a page of runs; `Link: <…>; rel="next"` when older runs remain'}},
)
async def list_clearings(
    community_id: int,
    caller: CallerDep,
    response: Response,
    limit: Annotated[int, Query(ge=1, le=RUNS_PAGE_MAX, description="runs per page", examples=[20])] = RUNS_PAGE,
    before: Annotated[
        int | None, Query(ge=1, description="only runs with an id below this (the next page's cursor)", examples=[120])
    ] = None,
    window_from: Annotated[
        AwareDatetime | None,
        Query(alias="from", description="only runs whose window ends after this (ISO 8601 with offset)"),
    ] = None,
    window_to: Annotated[
        AwareDatetime | None,
        Query(alias="to", description="only runs whose window starts before this (ISO 8601 with offset)"),
    ] = None,
    include: Annotated[
        Literal["schedules"] | None,
        Query(
            description="`schedules`: every run with the agents' schedules the caller may see (as GET "
            "/clearings/{id}); without it each run is a summary, `agents` null"
        ),
    ] = None,
) -> list[api.RunRead]:
    """The runs, newest first, as summaries (prices, intervals, money, the cap; ``agents`` null)
    unless ``include=schedules``; follow the ``Link`` header (``rel="next"``) for older ones."""
    # one run more than asked for says whether an older page exists
    query = RunQuery(limit=limit + 1, before=before, window_from=window_from, window_to=window_to)
    with_schedules = include == "schedules"
    page = await caller.read(lambda s, p: runs.list_runs(s, p, community_id, query, schedules=with_schedules))
    if len(page) > limit:
        page = page[:limit]
        params: dict[str, str | int] = {"limit": limit, "before": page[-1].id}
        if include is not None:
            params["include"] = include
        if window_from is not None:
            params["from"] = window_from.isoformat()
        if window_to is not None:
            params["to"] = window_to.isoformat()
        nxt = f"/communities/{community_id}/clearings?{urlencode(params)}"
        response.headers["Link"] = f'<{nxt}>; rel="next"'
    return page


@router.get(
    "/{community_id}/prices",
    summary="The community's price curve: each interval's price from the latest run that cleared it before it began",
    response_model=api.PriceCurveRead,
    responses=JSON_OR_CSV,
)
async def price_curve(
    community_id: int,
    caller: CallerDep,
    window_from: PeriodFrom,
    window_to: PeriodTo,
    fmt: Format = "json",
) -> Any:
    limit = caller.runtime.settings.max_horizon
    curve = await caller.read(
        lambda s, p: runs.price_curve(s, p, community_id, start=window_from, end=window_to, max_intervals=limit)
    )
    return curve if fmt == "json" else Response(runs.price_curve_csv(curve), media_type="text/csv")


@router.get(
    "/{community_id}/statements",
    summary="What each member is paid or pays over a period at the firm prices (admin: all; an agent: its own)",
    response_model=api.StatementRead,
    responses=JSON_OR_CSV,
)
async def statements(
    community_id: int,
    caller: CallerDep,
    window_from: PeriodFrom,
    window_to: PeriodTo,
    fmt: Format = "json",
) -> Any:
    limit = caller.runtime.settings.max_horizon
    await caller.write(lambda ses, p: settlement.settle_community(ses, p, community_id))  # days now final: stored
    s = await caller.read(
        lambda ses, p: settlement.statement(ses, p, community_id, start=window_from, end=window_to, max_intervals=limit)
    )
    return s if fmt == "json" else Response(settlement.statement_csv(s), media_type="text/csv")


router.include_router(idempotent)
