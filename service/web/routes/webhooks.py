"""A community's webhooks: endpoints that receive its new alerts, signed, and what was sent (admin)."""

from __future__ import annotations

from fastapi import APIRouter, Response

import service.domain.webhooks as webhooks
from microclear_client.models import DeliveryRead, WebhookCreate, WebhookRead
from service.web.deps import CallerDep
from service.web.ratelimit import RATE_LIMITED

router = APIRouter(prefix="/communities/{community_id}/webhooks", tags=["alerts"])


@router.post(
    "",
    status_code=201,
    summary="Register an endpoint for the community's new alerts (admin)",
    dependencies=[RATE_LIMITED],
)
async def create_webhook(community_id: int, body: WebhookCreate, caller: CallerDep) -> WebhookRead:
    hosts = caller.runtime.settings.webhook_hosts
    return await caller.write(lambda s, p: webhooks.create_webhook(s, p, community_id, body, hosts=hosts))


@router.get("", summary="The community's webhooks, without their secrets (admin)")
async def list_webhooks(community_id: int, caller: CallerDep) -> list[WebhookRead]:
    return await caller.read(lambda s, p: webhooks.list_webhooks(s, p, community_id))


@router.delete("/{webhook_id}", status_code=204, summary="Stop sending to a webhook (admin)")
async def delete_webhook(community_id: int, webhook_id: int, caller: CallerDep) -> Response:
    await caller.write(lambda s, p: webhooks.delete_webhook(s, p, community_id, webhook_id))
    return Response(status_code=204)


@router.get("/{webhook_id}/deliveries", summary="What was sent to a webhook and how it went, newest first (admin)")
async def list_deliveries(community_id: int, webhook_id: int, caller: CallerDep) -> list[DeliveryRead]:
    return await caller.read(lambda s, p: webhooks.list_deliveries(s, p, community_id, webhook_id))
