"""OpenADR 3's read-only VTN subset (docs/openadr.md)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

# Field names are the OpenADR 3.0 specification's (camelCase, ``programID``), as aliases.


class _OpenADR(BaseModel):
    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True)


class OpenADRIntervalPeriod(_OpenADR):
    """OpenADR 3 ``intervalPeriod``: when an interval (or the first of a run of them) starts and how long it lasts."""

    start: datetime = Field(description="start, ISO 8601 with zone (UTC)")
    duration: str | None = Field(default=None, description="ISO 8601 duration, e.g. PT15M: the community's resolution")


class OpenADRValuesMap(_OpenADR):
    """OpenADR 3 ``valuesMap``: a ``PRICE`` payload holds one value, λ*_t in the descriptor's currency per kWh."""

    type: Literal["PRICE"] = Field(description="the payload type")
    values: list[float] = Field(description="[λ*_t], currency/kWh (the payloadDescriptor's currency per KWH)")


class OpenADRInterval(_OpenADR):
    """OpenADR 3 ``interval``: one interval of the community's grid with its firm price."""

    id: int = Field(description="the interval's index t in its run's window (0-based); not a sequence number")
    interval_period: OpenADRIntervalPeriod = Field(alias="intervalPeriod")
    payloads: list[OpenADRValuesMap]


class OpenADRPayloadDescriptor(_OpenADR):
    """OpenADR 3 ``eventPayloadDescriptor``: PRICE values are in ``currency`` per kWh."""

    object_type: Literal["EVENT_PAYLOAD_DESCRIPTOR"] = Field(default="EVENT_PAYLOAD_DESCRIPTOR", alias="objectType")
    payload_type: Literal["PRICE"] = Field(default="PRICE", alias="payloadType")
    units: Literal["KWH"] = Field(default="KWH", description="the price is per kWh")
    currency: str = Field(description="ISO 4217 code of the community")


class OpenADRProgram(_OpenADR):
    """OpenADR 3 ``program``: one community, whose cleared prices are its PRICE events."""

    id: str = Field(description="programID: the community's id")
    created_date_time: datetime = Field(alias="createdDateTime")
    modification_date_time: datetime = Field(alias="modificationDateTime")
    object_type: Literal["PROGRAM"] = Field(default="PROGRAM", alias="objectType")
    program_name: str = Field(alias="programName", description="the community's name")
    program_long_name: str = Field(alias="programLongName")
    program_type: Literal["PRICING_TARIFF"] = Field(default="PRICING_TARIFF", alias="programType")
    interval_period: OpenADRIntervalPeriod = Field(
        alias="intervalPeriod", description="the community's grid: its first interval and its resolution"
    )
    binding_events: bool = Field(
        default=False,
        alias="bindingEvents",
        description="false: an interval's price may still change until the interval begins (then it is firm)",
    )
    payload_descriptors: list[OpenADRPayloadDescriptor] = Field(alias="payloadDescriptors")


class OpenADREvent(_OpenADR):
    """OpenADR 3 ``event``: the intervals whose firm price (the price curve) comes from one clearing run."""

    id: str = Field(description="eventID: the run's id")
    created_date_time: datetime = Field(alias="createdDateTime", description="when the run finished")
    modification_date_time: datetime = Field(
        alias="modificationDateTime", description="when a later run last took over some of its intervals"
    )
    object_type: Literal["EVENT"] = Field(default="EVENT", alias="objectType")
    program_id: str = Field(alias="programID", description="the community's id")
    event_name: str = Field(alias="eventName")
    payload_descriptors: list[OpenADRPayloadDescriptor] = Field(alias="payloadDescriptors")
    interval_period: OpenADRIntervalPeriod = Field(
        alias="intervalPeriod", description="the first interval's start and the resolution"
    )
    intervals: list[OpenADRInterval]


class OpenADRAuthServer(_OpenADR):
    """OpenADR 3 ``GET /auth/server``: where a VEN fetches its access tokens."""

    token_url: str = Field(alias="tokenURL", description="the token endpoint (OAuth 2.0 client credentials)")


class OAuthToken(BaseModel):
    """RFC 6749 §5.1's answer to a client-credentials request (OpenADR 3 ``clientCredentialResponse``)."""

    access_token: str = Field(description="the bearer token (valid on the OpenADR 3 routes only)")
    token_type: Literal["Bearer"] = "Bearer"
    expires_in: int = Field(description="seconds the token is valid (MICROCLEAR_VEN_TOKEN_SECONDS)")
    scope: str = Field(description="the granted scopes, space-separated (RFC 6749 §3.3)")


class VenClientIssued(BaseModel):
    """An agent's new OpenADR 3 VEN client credentials (a previous client no longer works)."""

    community_id: int
    agent_id: int
    client_id: str = Field(description="the VEN's OAuth 2.0 client id (public)")
    client_secret: str = Field(description="shown once: the client secret (stored only as its SHA-256)")
    scope: str = Field(description="the scopes the client's tokens may be granted, space-separated")
    token_url: str = Field(description="the token endpoint to exchange them at (RFC 6749 §4.4)")


class OAuthTokenError(BaseModel):
    """RFC 6749 §5.2's refusal of a token request (``application/json``), with RFC 9457's members beside
    its own so that problem readers understand it too."""

    error: Literal["invalid_request", "invalid_client", "unsupported_grant_type", "invalid_scope"]
    error_description: str
    type: str = Field(description="https://microclear.dev/problems/oauth-<error>")
    title: str
    status: int
    detail: str = Field(description="as error_description")


#: the objects and operations of OpenADR 3's ``objectOperations`` (this VTN notifies of EVENT ones)
OpenADRObject = Literal["PROGRAM", "EVENT", "REPORT", "SUBSCRIPTION", "VEN", "RESOURCE"]
OpenADROperation = Literal["GET", "POST", "PUT", "DELETE"]


class OpenADRObjectOperation(_OpenADR):
    """OpenADR 3 ``objectOperations`` item: which changes to notify of, and where."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    objects: list[OpenADRObject] = Field(min_length=1, max_length=6, description="EVENT: the program's PRICE events")
    operations: list[OpenADROperation] = Field(
        min_length=1, max_length=4, description="POST: a new event; PUT: a changed one (a later run took over some)"
    )
    callback_url: str = Field(
        alias="callbackUrl", min_length=1, max_length=2000, description="http(s) URL the notification is POSTed to"
    )
    bearer_token: str | None = Field(
        default=None,
        alias="bearerToken",
        max_length=1000,
        description="sent as `Authorization: Bearer …` with each notification, so the callback knows the VTN",
    )


class OpenADRSubscriptionWrite(_OpenADR):
    """OpenADR 3 ``subscription`` as a VEN sends it (``POST`` / ``PUT``); ``id`` and the times are
    the VTN's and, when sent back in a ``PUT``, ignored (``id`` must then be the path's)."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    client_name: str = Field(alias="clientName", min_length=1, max_length=128)
    program_id: str = Field(alias="programID", min_length=1, max_length=128, description="the community's id")
    object_operations: list[OpenADRObjectOperation] = Field(alias="objectOperations", min_length=1, max_length=8)
    targets: list[dict[str, object]] | None = Field(
        default=None, max_length=0, description="targeting is not implemented: null or []"
    )
    id: str | None = Field(default=None, max_length=128)
    object_type: Literal["SUBSCRIPTION"] | None = Field(default=None, alias="objectType")
    created_date_time: datetime | None = Field(default=None, alias="createdDateTime")
    modification_date_time: datetime | None = Field(default=None, alias="modificationDateTime")


class NotificationRead(BaseModel):
    """One OpenADR 3 notification sent, or to be sent, to one callback of a subscription (microclear's
    extension, not the specification's): ``pending`` (retried with backoff), ``delivered`` (a 2xx
    answer) or ``failed`` (out of attempts). The callback's bearer token is never shown."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    subscription_id: int
    object_type: str = Field(description="the object notified of: EVENT")
    operation: str = Field(description="POST (a new event) or PUT (an event that changed)")
    object_id: str | None = Field(description="the id of the object it carries (an event's: its run's id)")
    url: str = Field(description="the callback it is sent to")
    status: Literal["pending", "delivered", "failed"]
    attempts: int = Field(description="attempts made so far")
    next_attempt_at: datetime = Field(description="when a pending one is tried next, UTC")
    last_error: str | None = Field(description="why the last attempt failed (an HTTP status, a connection error)")
    delivered_at: datetime | None
    created_at: datetime


class OpenADRSubscription(_OpenADR):
    """OpenADR 3 ``subscription``: a VEN's (or the admin's) callbacks for a program's events."""

    id: str = Field(description="subscriptionID")
    created_date_time: datetime = Field(alias="createdDateTime")
    modification_date_time: datetime = Field(alias="modificationDateTime")
    object_type: Literal["SUBSCRIPTION"] = Field(default="SUBSCRIPTION", alias="objectType")
    client_name: str = Field(alias="clientName")
    program_id: str = Field(alias="programID")
    object_operations: list[OpenADRObjectOperation] = Field(alias="objectOperations")
    targets: list[dict[str, object]] | None = None


class OpenADRNotification(_OpenADR):
    """OpenADR 3 ``notification``: POSTed to a subscription's callback when an event is new or changed."""

    object_type: Literal["EVENT"] = Field(alias="objectType")
    operation: Literal["POST", "PUT"]
    object: OpenADREvent


class OpenADRReportValues(_OpenADR):
    """OpenADR 3 ``valuesMap`` of a report: ``USAGE`` is the energy the resource used in the interval."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    type: str = Field(min_length=1, max_length=64, description="USAGE (kWh used; other types are kept, not read)")
    values: list[float | int | str | bool] = Field(
        min_length=1, max_length=16, description="USAGE: [kWh used in the interval] (< 0: exported)"
    )


class OpenADRReportInterval(_OpenADR):
    """OpenADR 3 ``interval`` of a report; a missing ``intervalPeriod`` (or part of it) is inherited
    from the resource's, each interval starting where the one before ended."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    id: int = Field(ge=0)
    interval_period: OpenADRIntervalPeriod | None = Field(default=None, alias="intervalPeriod")
    payloads: list[OpenADRReportValues] = Field(min_length=1, max_length=16)


class OpenADRReportResource(_OpenADR):
    """OpenADR 3 report ``resources`` item: one meter's (or device's) intervals."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    resource_name: str = Field(alias="resourceName", min_length=1, max_length=128)
    interval_period: OpenADRIntervalPeriod | None = Field(default=None, alias="intervalPeriod")
    intervals: list[OpenADRReportInterval] = Field(
        min_length=1, max_length=4096, description="at most 4096 (six weeks of quarter-hours) per report"
    )


class OpenADRReportPayloadDescriptor(_OpenADR):
    """OpenADR 3 ``reportPayloadDescriptor``: this VTN reads ``USAGE`` in ``KWH`` (the default)."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="ignore")

    object_type: str | None = Field(default=None, alias="objectType", max_length=64)
    payload_type: str = Field(alias="payloadType", min_length=1, max_length=64)
    reading_type: str | None = Field(default=None, alias="readingType", max_length=64)
    units: str | None = Field(default=None, max_length=16)


class OpenADRReportWrite(_OpenADR):
    """OpenADR 3 ``report`` as a VEN sends it: its resources' ``USAGE`` per interval becomes the
    building's metered energy (``PUT …/agents/{aid}/metered``, with the opposite sign: usage is energy
    drawn, a meter reading > 0 is energy exported)."""

    model_config = ConfigDict(populate_by_name=True, serialize_by_alias=True, extra="forbid")

    program_id: str = Field(alias="programID", min_length=1, max_length=128, description="the community's id")
    event_id: str = Field(alias="eventID", min_length=1, max_length=128, description="the event reported on")
    client_name: str = Field(alias="clientName", min_length=1, max_length=128)
    report_name: str | None = Field(default=None, alias="reportName", max_length=128)
    payload_descriptors: list[OpenADRReportPayloadDescriptor] | None = Field(
        default=None, alias="payloadDescriptors", max_length=16
    )
    resources: list[OpenADRReportResource] = Field(min_length=1, max_length=16)
    id: str | None = Field(default=None, max_length=128)
    object_type: Literal["REPORT"] | None = Field(default=None, alias="objectType")
    created_date_time: datetime | None = Field(default=None, alias="createdDateTime")
    modification_date_time: datetime | None = Field(default=None, alias="modificationDateTime")


class OpenADRReport(_OpenADR):
    """OpenADR 3 ``report``: a VEN's usage report, as stored (its USAGE is the building's metered energy)."""

    id: str = Field(description="reportID")
    created_date_time: datetime = Field(alias="createdDateTime")
    modification_date_time: datetime = Field(alias="modificationDateTime")
    object_type: Literal["REPORT"] = Field(default="REPORT", alias="objectType")
    program_id: str = Field(alias="programID")
    event_id: str = Field(alias="eventID")
    client_name: str = Field(alias="clientName")
    report_name: str | None = Field(default=None, alias="reportName")
    payload_descriptors: list[OpenADRReportPayloadDescriptor] | None = Field(default=None, alias="payloadDescriptors")
    resources: list[OpenADRReportResource]
