"""The request of every call of the API, built once for the sync and the async client.

Each method returns the :class:`~microclear_client._core.Call` its namesake on
:class:`~microclear_client.Client` and :class:`~microclear_client.AsyncClient` sends; the route
is looked up in :data:`~microclear_client._core.ROUTES`, so a call whose route is not in the
table fails at once.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace
from datetime import date, datetime
from typing import Any, Literal
from urllib.parse import urlencode

from pydantic import BaseModel

import microclear_client.models as api
from microclear_client._core import (
    Body,
    Call,
    QueryValue,
    SeriesBody,
    answer,
    build,
    content,
    json_object,
    model,
    model_list,
    nothing,
    text,
)
from microclear_client.models.results import RunSnapshot

Plot = Literal["svg", "png"]
A = "/communities/{community_id}/agents/{agent_id}"
OPENADR = "/openadr3/3.0.1"


class Calls:
    """Request builders; ``key`` makes a fresh ``Idempotency-Key`` (None: the client sends none)."""

    def __init__(self, key: Callable[[], str] | None) -> None:
        self.key = key

    def generic(
        self,
        method: str,
        template: str,
        path: Mapping[str, str | int] | None,
        params: Mapping[str, QueryValue | None] | None,
        body: SeriesBody | None,
        returns: Any,
    ) -> Call[Any]:
        """Any route of :data:`~microclear_client._core.ROUTES` by its method and OpenAPI path."""
        return build(method, template, answer(returns), key=self.key, path=path, params=params, body=body)

    # --- the service ------------------------------------------------------------------

    def front_page(self) -> Call[str]:
        return build("GET", "/", text, key=None)

    def health(self) -> Call[api.Health]:
        return build("GET", "/healthz", model(api.Health), key=None)

    def ready(self) -> Call[dict[str, Any]]:
        return build("GET", "/readyz", json_object, key=None)

    def metrics(self) -> Call[str]:
        return build("GET", "/metrics", text, key=None)

    # --- communities ------------------------------------------------------------------

    def create_community(self, body: Body) -> Call[api.CommunityCreated]:
        return build("POST", "/communities", model(api.CommunityCreated), key=self.key, body=body)

    def list_communities(self, limit: int | None, after: int | None) -> Call[list[api.CommunityRead]]:
        params = {"limit": limit, "after": after}
        return build("GET", "/communities", model_list(api.CommunityRead), key=None, params=params)

    def get_community(self, community_id: int) -> Call[api.CommunityRead]:
        c = {"community_id": community_id}
        return build("GET", "/communities/{community_id}", model(api.CommunityRead), key=None, path=c)

    def update_community(self, community_id: int, body: Body) -> Call[api.CommunityRead]:
        c = {"community_id": community_id}
        return build("PATCH", "/communities/{community_id}", model(api.CommunityRead), key=self.key, path=c, body=body)

    def community_history(self, community_id: int) -> Call[list[api.CommunityChangeRead]]:
        c = {"community_id": community_id}
        parse = model_list(api.CommunityChangeRead)
        return build("GET", "/communities/{community_id}/history", parse, key=None, path=c)

    def archive_community(self, community_id: int) -> Call[api.CommunityRead]:
        c = {"community_id": community_id}
        return build("POST", "/communities/{community_id}/archive", model(api.CommunityRead), key=self.key, path=c)

    # --- agents -----------------------------------------------------------------------

    def register_agent(self, community_id: int, body: Body) -> Call[api.AgentCreated]:
        c = {"community_id": community_id}
        parse = model(api.AgentCreated)
        return build("POST", "/communities/{community_id}/agents", parse, key=self.key, path=c, body=body)

    def list_agents(self, community_id: int) -> Call[list[api.AgentRead]]:
        c = {"community_id": community_id}
        return build("GET", "/communities/{community_id}/agents", model_list(api.AgentRead), key=None, path=c)

    def get_agent(self, community_id: int, agent_id: int) -> Call[api.AgentRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A, model(api.AgentRead), key=None, path=p)

    def update_agent(self, community_id: int, agent_id: int, body: Body) -> Call[api.AgentRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PATCH", A, model(api.AgentRead), key=self.key, path=p, body=body)

    def delete_agent(self, community_id: int, agent_id: int) -> Call[None]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("DELETE", A, nothing, key=self.key, path=p)

    def agent_history(self, community_id: int, agent_id: int) -> Call[list[api.AgentChangeRead]]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/history", model_list(api.AgentChangeRead), key=None, path=p)

    def rotate_agent_token(self, community_id: int, agent_id: int) -> Call[api.TokenIssued]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("POST", A + "/token", model(api.TokenIssued), key=self.key, path=p)

    def issue_ven_client(self, community_id: int, agent_id: int) -> Call[api.VenClientIssued]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("POST", A + "/ven-client", model(api.VenClientIssued), key=self.key, path=p)

    def revoke_ven_client(self, community_id: int, agent_id: int) -> Call[None]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("DELETE", A + "/ven-client", nothing, key=self.key, path=p)

    def rotate_enrollment_key(self, community_id: int) -> Call[api.EnrollmentKeyIssued]:
        p = {"community_id": community_id}
        path = "/communities/{community_id}/enrollment-key"
        return build("POST", path, model(api.EnrollmentKeyIssued), key=self.key, path=p)

    def put_forecast(self, community_id: int, agent_id: int, body: SeriesBody) -> Call[api.ForecastRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/forecast", model(api.ForecastRead), key=self.key, path=p, body=body)

    def build_pv_forecast(self, community_id: int, agent_id: int, body: Body) -> Call[api.ForecastRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/forecast/pv", model(api.ForecastRead), key=self.key, path=p, body=body)

    def get_forecast(self, community_id: int, agent_id: int) -> Call[api.ForecastRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/forecast", model(api.ForecastRead), key=None, path=p)

    def list_forecasts(self, community_id: int, agent_id: int) -> Call[list[api.ForecastRead]]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/forecasts", model_list(api.ForecastRead), key=None, path=p)

    def put_ambient(self, community_id: int, agent_id: int, body: SeriesBody) -> Call[api.AmbientRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/ambient", model(api.AmbientRead), key=self.key, path=p, body=body)

    def list_ambient(self, community_id: int, agent_id: int) -> Call[list[api.AmbientRead]]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/ambient", model_list(api.AmbientRead), key=None, path=p)

    def put_metered(self, community_id: int, agent_id: int, body: SeriesBody) -> Call[api.MeteredRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/metered", model(api.MeteredRead), key=self.key, path=p, body=body)

    def list_metered(self, community_id: int, agent_id: int) -> Call[list[api.MeteredRead]]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/metered", model_list(api.MeteredRead), key=None, path=p)

    def put_base_load(self, community_id: int, agent_id: int, body: SeriesBody) -> Call[api.BaseLoadRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/base-load", model(api.BaseLoadRead), key=self.key, path=p, body=body)

    def list_base_load(self, community_id: int, agent_id: int) -> Call[list[api.BaseLoadRead]]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/base-load", model_list(api.BaseLoadRead), key=None, path=p)

    def put_sessions(self, community_id: int, agent_id: int, body: Body) -> Call[api.EvSessionsRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/sessions", model(api.EvSessionsRead), key=self.key, path=p, body=body)

    def list_sessions(self, community_id: int, agent_id: int) -> Call[api.EvSessionsRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/sessions", model(api.EvSessionsRead), key=None, path=p)

    def put_state(self, community_id: int, agent_id: int, body: Body) -> Call[api.StateRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("PUT", A + "/state", model(api.StateRead), key=self.key, path=p, body=body)

    def get_state(self, community_id: int, agent_id: int) -> Call[api.StateRead]:
        p = {"community_id": community_id, "agent_id": agent_id}
        return build("GET", A + "/state", model(api.StateRead), key=None, path=p)

    # --- the grid connection's series ---------------------------------------------------

    def put_tariff(self, community_id: int, quantity: api.TariffQuantity, body: SeriesBody) -> Call[api.TariffRead]:
        p: dict[str, str | int] = {"community_id": community_id, "quantity": quantity}
        template = "/communities/{community_id}/grid/series/{quantity}"
        return build("PUT", template, model(api.TariffRead), key=self.key, path=p, body=body)

    def list_tariffs(self, community_id: int, quantity: api.TariffQuantity) -> Call[list[api.TariffRead]]:
        p: dict[str, str | int] = {"community_id": community_id, "quantity": quantity}
        template = "/communities/{community_id}/grid/series/{quantity}"
        return build("GET", template, model_list(api.TariffRead), key=None, path=p)

    # --- runs, prices and statements ----------------------------------------------------

    def clear(self, body: Body, *, schedules: bool = False) -> Call[api.RunRead]:
        params = {"include": "schedules" if schedules else None}
        return build("POST", "/clear", model(api.RunRead), key=self.key, body=body, params=params)

    def get_run(self, run_id: int, *, schedules: bool = False) -> Call[api.RunRead]:
        params = {"include": "schedules" if schedules else None}
        return build("GET", "/clearings/{run_id}", model(api.RunRead), key=None, path={"run_id": run_id}, params=params)

    def get_run_at(self, location: str, *, schedules: bool = False) -> Call[api.RunRead]:
        """``GET`` a run's ``Location`` (as a 202 named it)."""
        call = self.get_run(0, schedules=schedules)
        return Call(method="GET", path=location, parse=call.parse, params=call.params)

    def list_runs(
        self,
        community_id: int,
        *,
        limit: int | None,
        before: int | None,
        start: datetime | None,
        end: datetime | None,
        schedules: bool = False,
    ) -> Call[list[api.RunRead]]:
        params: dict[str, int | datetime | str | None] = {"limit": limit, "before": before, "from": start, "to": end}
        if schedules:
            params["include"] = "schedules"
        c = {"community_id": community_id}
        parse = model_list(api.RunRead)
        return build("GET", "/communities/{community_id}/clearings", parse, key=None, path=c, params=params)

    def snapshot(self, run_id: int) -> Call[RunSnapshot]:
        return build("GET", "/clearings/{run_id}/snapshot", model(RunSnapshot), key=None, path={"run_id": run_id})

    def replay(self, run_id: int) -> Call[api.ReplayRead]:
        return build("GET", "/clearings/{run_id}/replay", model(api.ReplayRead), key=None, path={"run_id": run_id})

    def price_curve(self, community_id: int, start: datetime, end: datetime) -> Call[api.PriceCurveRead]:
        c, q = {"community_id": community_id}, {"from": start, "to": end}
        parse = model(api.PriceCurveRead)
        return build("GET", "/communities/{community_id}/prices", parse, key=None, path=c, params=q)

    def price_curve_csv(self, community_id: int, start: datetime, end: datetime) -> Call[str]:
        c = {"community_id": community_id}
        q: dict[str, QueryValue | None] = {"from": start, "to": end, "format": "csv"}
        return build("GET", "/communities/{community_id}/prices", text, key=None, path=c, params=q)

    def statement(self, community_id: int, start: datetime, end: datetime) -> Call[api.StatementRead]:
        c, q = {"community_id": community_id}, {"from": start, "to": end}
        parse = model(api.StatementRead)
        return build("GET", "/communities/{community_id}/statements", parse, key=None, path=c, params=q)

    def statement_csv(self, community_id: int, start: datetime, end: datetime) -> Call[str]:
        c = {"community_id": community_id}
        q: dict[str, QueryValue | None] = {"from": start, "to": end, "format": "csv"}
        return build("GET", "/communities/{community_id}/statements", text, key=None, path=c, params=q)

    # --- plots ----------------------------------------------------------------------------

    def plot(self, run_id: int, name: str, fmt: Plot, tz: str | None) -> Call[bytes]:
        template = f"/clearings/{{run_id}}/{name}.{fmt}"
        return build("GET", template, content, key=None, path={"run_id": run_id}, params={"tz": tz})

    # --- shaping and jobs -----------------------------------------------------------------

    def delta_max(self, community_id: int, body: Body) -> Call[api.ShapingRead]:
        c = {"community_id": community_id}
        template = "/admin/communities/{community_id}/delta-max"
        return build("POST", template, model(api.ShapingRead), key=self.key, path=c, body=body)

    def submit_delta_max(self, community_id: int, body: Body) -> Call[api.JobRead]:
        c = {"community_id": community_id}
        template = "/admin/communities/{community_id}/delta-max"
        return build(
            "POST", template, model(api.JobRead), key=self.key, path=c, body={**plain_body(body), "wait": False}
        )

    def latest_delta_max(self, community_id: int) -> Call[api.ShapingRead]:
        c = {"community_id": community_id}
        return build("GET", "/admin/communities/{community_id}/delta-max", model(api.ShapingRead), key=None, path=c)

    def get_job(self, job_id: int) -> Call[api.JobRead]:
        return build("GET", "/jobs/{job_id}", model(api.JobRead), key=None, path={"job_id": job_id})

    def job_events(self, job_id: int) -> Call[None]:
        return build("GET", "/jobs/{job_id}/events", nothing, key=None, path={"job_id": job_id}, stream=True)

    # --- schedules ----------------------------------------------------------------------------

    def create_schedule(self, community_id: int, body: Body) -> Call[api.ScheduleRead]:
        c = {"community_id": community_id}
        parse = model(api.ScheduleRead)
        return build("POST", "/communities/{community_id}/schedules", parse, key=self.key, path=c, body=body)

    def list_schedules(self, community_id: int) -> Call[list[api.ScheduleRead]]:
        c = {"community_id": community_id}
        parse = model_list(api.ScheduleRead)
        return build("GET", "/communities/{community_id}/schedules", parse, key=None, path=c)

    def update_schedule(self, community_id: int, schedule_id: int, body: Body) -> Call[api.ScheduleRead]:
        p = {"community_id": community_id, "schedule_id": schedule_id}
        template = "/communities/{community_id}/schedules/{schedule_id}"
        return build("PATCH", template, model(api.ScheduleRead), key=self.key, path=p, body=body)

    def delete_schedule(self, community_id: int, schedule_id: int) -> Call[None]:
        p = {"community_id": community_id, "schedule_id": schedule_id}
        template = "/communities/{community_id}/schedules/{schedule_id}"
        return build("DELETE", template, nothing, key=self.key, path=p)

    def list_schedule_slots(self, community_id: int, schedule_id: int) -> Call[list[api.ScheduleSlotRead]]:
        p = {"community_id": community_id, "schedule_id": schedule_id}
        template = "/communities/{community_id}/schedules/{schedule_id}/slots"
        return build("GET", template, model_list(api.ScheduleSlotRead), key=None, path=p)

    # --- alerts ----------------------------------------------------------------------------

    def list_alerts(
        self,
        community_id: int,
        *,
        kinds: list[str] | None,
        since: datetime | None,
        until: datetime | None,
        acknowledged: bool | None,
        limit: int | None,
        before: int | None,
    ) -> Call[list[api.AlertRead]]:
        params: dict[str, Any] = {"kind": kinds, "since": since, "until": until, "limit": limit, "before": before}
        if acknowledged is not None:
            params["acknowledged"] = "true" if acknowledged else "false"
        c = {"community_id": community_id}
        parse = model_list(api.AlertRead)
        return build("GET", "/communities/{community_id}/alerts", parse, key=None, path=c, params=params)

    def acknowledge_alert(self, community_id: int, alert_id: int) -> Call[api.AlertRead]:
        p = {"community_id": community_id, "alert_id": alert_id}
        template = "/communities/{community_id}/alerts/{alert_id}/acknowledge"
        return build("POST", template, model(api.AlertRead), key=self.key, path=p)

    def create_webhook(self, community_id: int, body: Body) -> Call[api.WebhookRead]:
        c = {"community_id": community_id}
        return build(
            "POST", "/communities/{community_id}/webhooks", model(api.WebhookRead), key=self.key, path=c, body=body
        )

    def list_webhooks(self, community_id: int) -> Call[list[api.WebhookRead]]:
        c = {"community_id": community_id}
        return build("GET", "/communities/{community_id}/webhooks", model_list(api.WebhookRead), key=None, path=c)

    def delete_webhook(self, community_id: int, webhook_id: int) -> Call[None]:
        p = {"community_id": community_id, "webhook_id": webhook_id}
        return build("DELETE", "/communities/{community_id}/webhooks/{webhook_id}", nothing, key=self.key, path=p)

    def list_webhook_deliveries(self, community_id: int, webhook_id: int) -> Call[list[api.DeliveryRead]]:
        p = {"community_id": community_id, "webhook_id": webhook_id}
        template = "/communities/{community_id}/webhooks/{webhook_id}/deliveries"
        return build("GET", template, model_list(api.DeliveryRead), key=None, path=p)

    # --- OpenADR 3: the read-only VTN subset ------------------------------------------------

    def openadr_programs(self, skip: int | None, limit: int | None) -> Call[list[api.OpenADRProgram]]:
        q = {"skip": skip, "limit": limit}
        return build("GET", OPENADR + "/programs", model_list(api.OpenADRProgram), key=None, params=q)

    def openadr_program(self, program_id: str) -> Call[api.OpenADRProgram]:
        p = {"programID": program_id}
        return build("GET", OPENADR + "/programs/{programID}", model(api.OpenADRProgram), key=None, path=p)

    def openadr_events(
        self, program_id: str | None, skip: int | None, limit: int | None
    ) -> Call[list[api.OpenADREvent]]:
        q = {"programID": program_id, "skip": skip, "limit": limit}
        return build("GET", OPENADR + "/events", model_list(api.OpenADREvent), key=None, params=q)

    def openadr_event(self, event_id: str) -> Call[api.OpenADREvent]:
        p = {"eventID": event_id}
        return build("GET", OPENADR + "/events/{eventID}", model(api.OpenADREvent), key=None, path=p)

    def openadr_reports(
        self, program_id: str | None, event_id: str | None, skip: int | None, limit: int | None
    ) -> Call[list[api.OpenADRReport]]:
        q = {"programID": program_id, "eventID": event_id, "skip": skip, "limit": limit}
        return build("GET", OPENADR + "/reports", model_list(api.OpenADRReport), key=None, params=q)

    def openadr_report_usage(self, body: Body) -> Call[api.OpenADRReport]:
        return build("POST", OPENADR + "/reports", model(api.OpenADRReport), key=None, body=body)

    def openadr_report(self, report_id: str) -> Call[api.OpenADRReport]:
        p = {"reportID": report_id}
        return build("GET", OPENADR + "/reports/{reportID}", model(api.OpenADRReport), key=None, path=p)

    def openadr_replace_report(self, report_id: str, body: Body) -> Call[api.OpenADRReport]:
        p = {"reportID": report_id}
        return build("PUT", OPENADR + "/reports/{reportID}", model(api.OpenADRReport), key=None, path=p, body=body)

    def openadr_auth_server(self) -> Call[api.OpenADRAuthServer]:
        return build("GET", OPENADR + "/auth/server", model(api.OpenADRAuthServer), key=None)

    def openadr_token(self, client_id: str, client_secret: str, scope: str | None) -> Call[api.OAuthToken]:
        form = {"grant_type": "client_credentials", "client_id": client_id, "client_secret": client_secret}
        if scope is not None:
            form["scope"] = scope
        call = build("POST", OPENADR + "/auth/token", model(api.OAuthToken), key=None)
        body = urlencode(form).encode("ascii")
        return replace(call, content=body, headers={"Content-Type": "application/x-www-form-urlencoded"})

    def openadr_subscriptions(
        self, program_id: str | None, client_name: str | None, skip: int | None, limit: int | None
    ) -> Call[list[api.OpenADRSubscription]]:
        q = {"programID": program_id, "clientName": client_name, "skip": skip, "limit": limit}
        return build("GET", OPENADR + "/subscriptions", model_list(api.OpenADRSubscription), key=None, params=q)

    def openadr_subscribe(self, body: Body) -> Call[api.OpenADRSubscription]:
        return build("POST", OPENADR + "/subscriptions", model(api.OpenADRSubscription), key=None, body=body)

    def openadr_subscription(self, subscription_id: str) -> Call[api.OpenADRSubscription]:
        p = {"subscriptionID": subscription_id}
        path = OPENADR + "/subscriptions/{subscriptionID}"
        return build("GET", path, model(api.OpenADRSubscription), key=None, path=p)

    def openadr_replace_subscription(self, subscription_id: str, body: Body) -> Call[api.OpenADRSubscription]:
        p = {"subscriptionID": subscription_id}
        path = OPENADR + "/subscriptions/{subscriptionID}"
        return build("PUT", path, model(api.OpenADRSubscription), key=None, path=p, body=body)

    def openadr_unsubscribe(self, subscription_id: str) -> Call[api.OpenADRSubscription]:
        p = {"subscriptionID": subscription_id}
        path = OPENADR + "/subscriptions/{subscriptionID}"
        return build("DELETE", path, model(api.OpenADRSubscription), key=None, path=p)

    def openadr_notifications(self, subscription_id: str) -> Call[list[api.NotificationRead]]:
        p = {"subscriptionID": subscription_id}
        path = OPENADR + "/subscriptions/{subscriptionID}/notifications"
        return build("GET", path, model_list(api.NotificationRead), key=None, path=p)

    # --- the dashboard ------------------------------------------------------------------------

    def dashboard_page(self, community_id: int) -> Call[str]:
        c = {"community_id": community_id}
        return build("GET", "/communities/{community_id}/dashboard", text, key=None, path=c)

    def dashboard_data(self, community_id: int) -> Call[api.DashboardRead]:
        c = {"community_id": community_id}
        parse = model(api.DashboardRead)
        return build("GET", "/communities/{community_id}/dashboard/data", parse, key=None, path=c)

    def dashboard_history(self, community_id: int, first: date | None, last: date | None) -> Call[api.DashboardHistory]:
        c, q = {"community_id": community_id}, {"from": first, "to": last}
        parse = model(api.DashboardHistory)
        return build("GET", "/communities/{community_id}/dashboard/history", parse, key=None, path=c, params=q)


def plain_body(body: Body | None) -> dict[str, Any]:
    """A request body as the JSON object it is sent as (a model: its set fields)."""
    if body is None:
        return {}
    if isinstance(body, BaseModel):
        return body.model_dump(mode="json", exclude_unset=True, by_alias=True)
    return dict(body)


def clear_body(body: Body | None, community_id: int | None, wait: bool, window: dict[str, Any]) -> dict[str, Any]:
    """``POST /clear``'s body: ``body`` (or the community and the window given as arguments)
    with ``wait`` as the call asks."""
    plain = plain_body(body)
    if community_id is not None:
        plain["community_id"] = community_id
    plain.update({k: (v.isoformat() if isinstance(v, datetime) else v) for k, v in window.items() if v is not None})
    plain["wait"] = wait
    return plain
