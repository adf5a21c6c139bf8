"""Webhooks for alarm events: create, list, delete, send a test event, see the deliveries."""

from __future__ import annotations

from fastapi import APIRouter, Response

from app import schemas
from app.api.common import Id, Limit
from app.api.deps import Admin, SessionDep, StateDep
from app.services import notifications

router = APIRouter(tags=["webhooks"])


@router.post("/webhooks", status_code=201, response_model=schemas.WebhookCreated)
def create_webhook(body: schemas.WebhookCreate, s: SessionDep, state: StateDep, who: Admin):
    """Register a webhook (admin); the answer carries its signing secret, shown only once."""
    created = notifications.create_webhook(
        s, who, body.url, installation_id=body.installation_id, events=body.events,
        description=body.description, allow_private=state.settings.webhook_allow_private)
    s.commit()
    return schemas.WebhookCreated(**schemas.WebhookPublic.model_validate(created.webhook).model_dump(),
                                  secret=created.secret)


@router.get("/webhooks", response_model=list[schemas.WebhookPublic])
def list_webhooks(s: SessionDep, who: Admin):
    """The tenant's webhooks (admin)."""
    return [schemas.WebhookPublic.model_validate(h) for h in notifications.list_webhooks(s, who)]


@router.delete("/webhooks/{webhook_id}", status_code=204, response_class=Response)
def delete_webhook(webhook_id: Id, s: SessionDep, who: Admin):
    """Delete a webhook (admin); its pending deliveries are not sent."""
    notifications.delete_webhook(s, who, webhook_id)
    s.commit()
    return Response(status_code=204)


@router.post("/webhooks/{webhook_id}/test", status_code=202, response_model=schemas.DeliveryPublic)
def test_webhook(webhook_id: Id, s: SessionDep, who: Admin):
    """Queue a signed test event ('ping') for this webhook only (admin)."""
    delivery = notifications.emit_test(s, who, webhook_id)
    s.commit()
    return schemas.DeliveryPublic.model_validate(delivery)


@router.get("/webhooks/{webhook_id}/deliveries", response_model=list[schemas.DeliveryPublic])
def list_deliveries(webhook_id: Id, s: SessionDep, who: Admin, limit: Limit = 100):
    """The webhook's deliveries, newest first (admin)."""
    return [schemas.DeliveryPublic.model_validate(d) for d in notifications.list_deliveries(s, who, webhook_id, limit)]
