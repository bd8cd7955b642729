"""The OpenADR 3 VTN subset, read-only, under :data:`BASE` (the specification's ``/programs`` and
``/events``): each community a program, its price curve PRICE events (``docs/openadr.md``).

The bearer token is the service's own (admin, or an agent's: it sees its community only), or an
access token of the specification's OAuth 2.0 token endpoint (``/auth/token``), issued to an
agent's VEN client with scope ``read_all`` (:mod:`service.domain.oauth`).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse

import service.clock as clock
import service.domain.oauth as oauth
import service.domain.openadr as openadr
import service.domain.reports as reports
import service.domain.subscriptions as subscriptions
from microclear_client.models import (
    NotificationRead,
    OAuthToken,
    OAuthTokenError,
    OpenADRAuthServer,
    OpenADREvent,
    OpenADRProgram,
    OpenADRReport,
    OpenADRReportWrite,
    OpenADRSubscription,
    OpenADRSubscriptionWrite,
)
from microclear_client.models.openadr import OpenADRObject
from service.web.deps import OpenADRCallerDep, ReporterDep, RuntimeDep, SubscriberDep
from service.web.errors import PROBLEM
from service.web.ratelimit import RATE_LIMITED

#: the VTN's base URL on this service (the specification's servers are ``…/openadr3/3.0.1``)
BASE = "/openadr3/3.0.1"

router = APIRouter(prefix=BASE, tags=["openadr3"])

Skip = Annotated[int, Query(ge=0, description="records to skip (pagination)")]
Limit = Annotated[
    int, Query(ge=0, le=openadr.MAX_LIMIT, description=f"at most this many records (≤ {openadr.MAX_LIMIT})")
]
ProgramID = Annotated[
    str | None,
    Query(alias="programID", max_length=128, description="only this program's events (a community's id)"),
]


@router.get(
    "/programs",
    summary="OpenADR 3: the communities as programs (admin: all; an agent: its own)",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_all_programs(
    caller: OpenADRCallerDep, skip: Skip = 0, limit: Limit = openadr.MAX_LIMIT
) -> list[OpenADRProgram]:
    return await caller.read(lambda s, p: openadr.list_programs(s, p, skip=skip, limit=limit))


@router.get(
    "/programs/{programID}",
    summary="OpenADR 3: one community as a program",
    response_model_exclude_none=True,
    responses={404: PROBLEM},
)
async def search_program_by_program_id(
    program_id: Annotated[str, Path(alias="programID", max_length=128)], caller: OpenADRCallerDep
) -> OpenADRProgram:
    return await caller.read(lambda s, p: openadr.get_program(s, p, program_id))


@router.get(
    "/events",
    summary="OpenADR 3: the cleared prices as PRICE events, one per run's share of the price curve",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_all_events(
    caller: OpenADRCallerDep, program_id: ProgramID = None, skip: Skip = 0, limit: Limit = openadr.MAX_LIMIT
) -> list[OpenADREvent]:
    """The events of ``programID`` (or of every program the caller may see), by program and run;
    their intervals are the firm prices of ``GET /communities/{id}/prices``."""
    return await caller.read(lambda s, p: openadr.list_events(s, p, program_id=program_id, skip=skip, limit=limit))


@router.get(
    "/events/{eventID}",
    summary="OpenADR 3: one PRICE event (a run's share of its community's price curve)",
    response_model_exclude_none=True,
    responses={404: PROBLEM},
)
async def search_events_by_id(
    event_id: Annotated[str, Path(alias="eventID", max_length=128)], caller: OpenADRCallerDep
) -> OpenADREvent:
    return await caller.read(lambda s, p: openadr.get_event(s, p, event_id))


#: RFC 6749 §5.1: a token answer, and its refusals, are never cached
NO_STORE = {"Cache-Control": "no-store", "Pragma": "no-cache"}
_OAUTH_ERROR: dict[str, Any] = {
    "model": OAuthTokenError,
    "description": "RFC 6749 §5.2 (`application/json`): `error` and `error_description`, with the RFC 9457 members",
}


@router.get("/auth/server", summary="OpenADR 3: where a VEN fetches access tokens (no token needed)")
async def get_auth_server(request: Request) -> OpenADRAuthServer:
    return OpenADRAuthServer(token_url=str(request.url_for("openadr_token")))


@router.post(
    "/auth/token",
    name="openadr_token",
    response_model=OAuthToken,
    summary="OpenADR 3 / OAuth 2.0: an access token for a VEN client's credentials (client_credentials grant)",
    dependencies=[RATE_LIMITED],
    responses={200: {"headers": {"Cache-Control": {"description": "no-store"}}}, 400: _OAUTH_ERROR, 401: _OAUTH_ERROR},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/x-www-form-urlencoded": {
                    "schema": {
                        "type": "object",
                        "required": ["grant_type"],
                        "properties": {
                            "grant_type": {"type": "string", "enum": ["client_credentials"]},
                            "client_id": {"type": "string", "description": "or in HTTP Basic credentials"},
                            "client_secret": {"type": "string", "description": "or in HTTP Basic credentials"},
                            "scope": {"type": "string", "description": "space-separated; default read_all"},
                        },
                    }
                }
            },
        }
    },
)
async def openadr_token(request: Request, runtime: RuntimeDep) -> JSONResponse:
    """RFC 6749 §4.4: the client authenticates with HTTP Basic (``client_secret_basic``) or with
    ``client_id`` and ``client_secret`` in the form (``client_secret_post``); the answer is a
    bearer token valid on the OpenADR 3 routes for ``expires_in`` seconds."""
    try:
        form = oauth.token_request(
            request.headers.get("content-type"), await request.body(), request.headers.get("authorization")
        )
        lifetime = runtime.settings.ven_token_seconds
        token: OAuthToken = await runtime.run(
            lambda s: oauth.grant(s, form, now=clock.now(), lifetime_seconds=lifetime)
        )
    except oauth.OAuthError as exc:
        headers = dict(NO_STORE)
        if exc.status == 401:
            headers["WWW-Authenticate"] = 'Basic realm="openadr3"'  # the scheme a client authenticates with
        return JSONResponse(exc.body(), status_code=exc.status, headers=headers)
    return JSONResponse(token.model_dump(mode="json"), headers=NO_STORE)


SubscriptionID = Annotated[str, Path(alias="subscriptionID", max_length=128)]


@router.get(
    "/subscriptions",
    summary="OpenADR 3: the caller's subscriptions (admin: all)",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_subscriptions(
    caller: OpenADRCallerDep,
    program_id: ProgramID = None,
    client_name: Annotated[str | None, Query(alias="clientName", max_length=128)] = None,
    objects: Annotated[list[OpenADRObject] | None, Query(description="only those notifying of these objects")] = None,
    skip: Skip = 0,
    limit: Limit = openadr.MAX_LIMIT,
) -> list[OpenADRSubscription]:
    return await caller.read(
        lambda s, p: subscriptions.list_subscriptions(
            s, p, program_id=program_id, client_name=client_name, objects=objects or [], skip=skip, limit=limit
        )
    )


@router.post(
    "/subscriptions",
    status_code=201,
    summary="OpenADR 3: subscribe to a program's events (callbacks POSTed when an event is new or changed)",
    response_model_exclude_none=True,
    dependencies=[RATE_LIMITED],
    responses={403: PROBLEM, 404: PROBLEM, 422: PROBLEM},
)
async def create_subscription(body: OpenADRSubscriptionWrite, caller: SubscriberDep) -> OpenADRSubscription:
    hosts = caller.runtime.settings.webhook_hosts
    return await caller.write(lambda s, p: subscriptions.create_subscription(s, p, body, hosts=hosts))


@router.get(
    "/subscriptions/{subscriptionID}",
    summary="OpenADR 3: one subscription",
    response_model_exclude_none=True,
    responses={403: PROBLEM, 404: PROBLEM},
)
async def search_subscription_by_id(subscription_id: SubscriptionID, caller: OpenADRCallerDep) -> OpenADRSubscription:
    return await caller.read(lambda s, p: subscriptions.get_subscription(s, p, subscription_id))


@router.put(
    "/subscriptions/{subscriptionID}",
    summary="OpenADR 3: replace a subscription",
    response_model_exclude_none=True,
    dependencies=[RATE_LIMITED],
    responses={403: PROBLEM, 404: PROBLEM, 422: PROBLEM},
)
async def update_subscription(
    subscription_id: SubscriptionID, body: OpenADRSubscriptionWrite, caller: SubscriberDep
) -> OpenADRSubscription:
    hosts = caller.runtime.settings.webhook_hosts
    return await caller.write(lambda s, p: subscriptions.replace_subscription(s, p, subscription_id, body, hosts=hosts))


@router.get(
    "/subscriptions/{subscriptionID}/notifications",
    summary="microclear's extension: what was sent to a subscription's callbacks and how it went, newest first",
    responses={403: PROBLEM, 404: PROBLEM},
)
async def list_subscription_notifications(
    subscription_id: SubscriptionID, caller: OpenADRCallerDep
) -> list[NotificationRead]:
    return await caller.read(lambda s, p: subscriptions.list_notifications(s, p, subscription_id))


@router.delete(
    "/subscriptions/{subscriptionID}",
    summary="OpenADR 3: delete a subscription (the answer is the subscription as it was)",
    response_model_exclude_none=True,
    responses={403: PROBLEM, 404: PROBLEM},
)
async def delete_subscription(subscription_id: SubscriptionID, caller: SubscriberDep) -> OpenADRSubscription:
    return await caller.write(lambda s, p: subscriptions.delete_subscription(s, p, subscription_id))


ReportID = Annotated[str, Path(alias="reportID", max_length=128)]


@router.get(
    "/reports",
    summary="OpenADR 3: the caller's usage reports (admin: all)",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_all_reports(
    caller: OpenADRCallerDep,
    program_id: ProgramID = None,
    event_id: Annotated[str | None, Query(alias="eventID", max_length=128)] = None,
    client_name: Annotated[str | None, Query(alias="clientName", max_length=128)] = None,
    skip: Skip = 0,
    limit: Limit = openadr.MAX_LIMIT,
) -> list[OpenADRReport]:
    return await caller.read(
        lambda s, p: reports.list_reports(
            s, p, program_id=program_id, event_id=event_id, client_name=client_name, skip=skip, limit=limit
        )
    )


@router.post(
    "/reports",
    status_code=201,
    summary="OpenADR 3: report a building's usage (its USAGE per interval becomes the building's metered energy)",
    response_model_exclude_none=True,
    dependencies=[RATE_LIMITED],
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
async def create_report(body: OpenADRReportWrite, caller: ReporterDep) -> OpenADRReport:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: reports.create_report(s, p, body, limits=limits))


@router.get(
    "/reports/{reportID}",
    summary="OpenADR 3: one usage report",
    response_model_exclude_none=True,
    responses={403: PROBLEM, 404: PROBLEM},
)
async def search_reports_by_report_id(report_id: ReportID, caller: OpenADRCallerDep) -> OpenADRReport:
    return await caller.read(lambda s, p: reports.get_report(s, p, report_id))


@router.put(
    "/reports/{reportID}",
    summary="OpenADR 3: correct a usage report (its usage is uploaded again; the latest upload wins)",
    response_model_exclude_none=True,
    dependencies=[RATE_LIMITED],
    responses={403: PROBLEM, 404: PROBLEM, 409: PROBLEM, 422: PROBLEM},
)
async def update_report(report_id: ReportID, body: OpenADRReportWrite, caller: ReporterDep) -> OpenADRReport:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: reports.replace_report(s, p, report_id, body, limits=limits))
