"""Alerts, and the webhooks that deliver them."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field, UrlConstraints

from microclear_client.models._common import _Request

AlertKind = Literal[
    "price_above_threshold",
    "feeder_binding",
    "stale_state",
    "state_contradiction",
    "run_failed",
    "slot_late",
    "slot_skipped",
    "slot_failed",
    "meters_missing",
    "schedule_failed",
]


class AlertRead(BaseModel):
    """Something the coordinator should know (``service.domain.alerts``): ``price_above_threshold``
    (a run priced intervals above λ†; ``data.cause``: tariff, feeder_limit, tracking or supply,
    ``data.intervals``, each said once per cause, and ``data.already_reported``, how many of the
    run's intervals an earlier alert said), ``feeder_binding`` (the import at its limit in more than feeder_alert_share
    of a run's intervals), ``stale_state`` (a run started from measurements older than max_state_age),
    ``state_contradiction`` (a measurement farther than max_state_deviation from the firm schedule),
    ``run_failed`` (``data.problem``), ``slot_late`` / ``slot_skipped`` / ``slot_failed`` (a
    schedule's slot), ``meters_missing`` (a day became final while members that report meters lacked
    some; ``data.day``, ``data.agents``), ``schedule_failed`` (a schedule paused because deciding its
    slots raised; ``data.error``)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    kind: AlertKind
    at: datetime = Field(description="when it concerns: the first interval above λ†, a window's start, UTC")
    detail: str = Field(description="one sentence saying what happened and why")
    data: dict[str, Any] = Field(description="the facts behind it (the kind says which)")
    run_id: int | None = Field(description="the clearing run it is about, if any")
    created_at: datetime
    acknowledged_at: datetime | None = Field(description="when the admin acknowledged it (null: not yet)")
    acknowledged_by: str | None


class WebhookCreate(_Request):
    """An endpoint for the community's new alerts: each is POSTed as JSON with
    ``X-Microclear-Signature: sha256=<HMAC-SHA256 of the body under secret>`` (docs/service.md)."""

    url: Annotated[AnyHttpUrl, UrlConstraints(max_length=2000, allowed_schemes=["http", "https"])] = Field(
        description="where to POST, http:// or https://"
    )
    secret: Annotated[str, Field(min_length=16, max_length=200)] = Field(
        description="the HMAC key, 16 to 200 characters; kept to sign with, never shown again"
    )


class WebhookRead(BaseModel):
    """A registered webhook (its secret is never shown)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    url: str
    created_at: datetime


class DeliveryRead(BaseModel):
    """One alert sent to one webhook: ``pending`` (retried with backoff), ``delivered`` (a 2xx
    answer) or ``failed`` (out of attempts)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    alert_id: int
    webhook_id: int
    status: Literal["pending", "delivered", "failed"]
    attempts: int = Field(description="attempts made so far")
    next_attempt_at: datetime = Field(description="when a pending one is tried next, UTC")
    last_error: str | None = Field(description="why the last attempt failed (an HTTP status, a connection error)")
    delivered_at: datetime | None
    created_at: datetime
