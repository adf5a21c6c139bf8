"""Alarm notifications: webhooks, a transactional outbox, and signed deliveries with retries.

Why an outbox. An alarm changes inside the trip job's results transaction (or an operator's request);
the event row and one delivery row per subscribed webhook are written in that same transaction, so an
event exists exactly when its change committed: nothing is sent for a rolled-back change and nothing
is lost when the receiver is down or the process dies right after the commit. Worker processes
then deliver due rows (:func:`deliver_due`). A delivery is claimed with a conditional UPDATE and a
lease, so several deliverers may run; a deliverer that dies mid-request leaves the lease to lapse
and another one sends the same delivery again. Delivery is therefore *at least once*, and the
receiver de-duplicates on the delivery id (header ``X-Liftmon-Delivery``), which never changes
between retries of one delivery.

Order. Deliveries of one alarm to one webhook share an ``order_key``; a delivery is due only when
no earlier delivery with the same key is still pending, so a receiver sees "raised" before
"updated" before "resolved" for each alarm, even across retries.

Signature. ``X-Liftmon-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret, "<t>.<body>")>``;
:func:`verify_signature` checks it and rejects timestamps outside a tolerance (replay).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from sqlalchemy import and_, exists, select, update
from sqlalchemy.orm import Session, aliased, sessionmaker

from app.core.db import execute_dml, session_scope
from app.core.errors import Invalid, NotFound
from app.models import WEBHOOK_EVENTS, Alarm, NotificationEvent, Webhook, WebhookDelivery, utcnow
from app.services import installations
from app.services.tenants import Principal

log = logging.getLogger(__name__)

SIGNATURE_HEADER = "X-Liftmon-Signature"
DELIVERY_HEADER = "X-Liftmon-Delivery"
EVENT_HEADER = "X-Liftmon-Event"
SIGNATURE_TOLERANCE_S = 300


# -- signing ----------------------------------------------------------------------------------------------

def sign(secret: str, body: bytes, timestamp: int | None = None) -> str:
    """The signature header value for ``body``."""
    t = int(time.time()) if timestamp is None else int(timestamp)
    mac = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={t},v1={mac}"


def verify_signature(secret: str, body: bytes, header: str, *, tolerance_s: float = SIGNATURE_TOLERANCE_S,
                     now: float | None = None) -> bool:
    """True when ``header`` is a valid signature of ``body`` made within ``tolerance_s`` of now."""
    try:
        fields = dict(part.split("=", 1) for part in header.split(","))
        t = int(fields["t"])
        given = fields["v1"]
    except (ValueError, KeyError):
        return False
    if abs((time.time() if now is None else now) - t) > tolerance_s:
        return False
    expected = hmac.new(secret.encode(), f"{t}.".encode() + body, hashlib.sha256).hexdigest()
    return hmac.compare_digest(expected, given)


# -- webhooks -------------------------------------------------------------------------------------------

def _is_private(host: str) -> bool:
    """Loopback, private, link-local or otherwise non-public: the host itself or what it resolves to."""
    try:
        addrs = [ipaddress.ip_address(host.strip("[]"))]
    except ValueError:
        try:
            addrs = [ipaddress.ip_address(ai[4][0]) for ai in socket.getaddrinfo(host, None)]
        except (socket.gaierror, UnicodeError):
            return False  # unresolvable now: checked again at delivery time
    return any(not a.is_global for a in addrs)


def check_url(url: str, allow_private: bool) -> str:
    """The URL if it may receive webhooks, else :class:`Invalid` naming why."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https"):
        raise Invalid(f"webhook url must be http or https, got {parts.scheme or 'no'} scheme",
                      [{"channel": "url", "row": None, "message": "scheme must be http or https"}])
    if not parts.hostname:
        raise Invalid("webhook url has no host", [{"channel": "url", "row": None, "message": "no host"}])
    if parts.username or parts.password:
        raise Invalid("webhook url must not carry credentials; the body is signed instead",
                      [{"channel": "url", "row": None, "message": "credentials in the url"}])
    if not allow_private and _is_private(parts.hostname):
        raise Invalid(f"webhook host {parts.hostname!r} is loopback or private; an administrator can allow "
                      "such targets with LIFTMON_WEBHOOK_ALLOW_PRIVATE=true",
                      [{"channel": "url", "row": None, "message": "loopback or private target"}])
    return url


@dataclass(frozen=True)
class CreatedWebhook:
    webhook: Webhook
    secret: str


def create_webhook(s: Session, who: Principal, url: str, *, installation_id: int | None = None,
                   events: Sequence[str] | None = None, description: str | None = None,
                   allow_private: bool = False) -> CreatedWebhook:
    if installation_id is not None:
        installations.get(s, who, installation_id)
    events = list(events or WEBHOOK_EVENTS)
    unknown = sorted(set(events) - set(WEBHOOK_EVENTS))
    if unknown or not events:
        raise Invalid(f"unknown webhook events {unknown}; choose from {list(WEBHOOK_EVENTS)}",
                      [{"channel": "events", "row": None, "message": f"unknown: {', '.join(unknown)}"}])
    secret = secrets.token_hex(32)
    hook = Webhook(tenant_id=who.tenant_id, installation_id=installation_id, url=check_url(url, allow_private),
                   secret=secret, events=events, description=description)
    s.add(hook)
    s.flush()
    return CreatedWebhook(hook, secret)


def get_webhook(s: Session, who: Principal, webhook_id: int) -> Webhook:
    hook = s.scalar(select(Webhook).where(Webhook.id == webhook_id, Webhook.tenant_id == who.tenant_id,
                                          Webhook.deleted_at.is_(None)))
    if hook is None:
        raise NotFound(f"webhook {webhook_id} not found")
    return hook


def list_webhooks(s: Session, who: Principal) -> list[Webhook]:
    return list(s.scalars(select(Webhook).where(Webhook.tenant_id == who.tenant_id, Webhook.deleted_at.is_(None))
                          .order_by(Webhook.id)))


def delete_webhook(s: Session, who: Principal, webhook_id: int) -> None:
    """Soft delete: its deliveries stay visible; pending ones are not sent any more."""
    hook = get_webhook(s, who, webhook_id)
    hook.deleted_at = utcnow()
    s.execute(update(WebhookDelivery).where(WebhookDelivery.webhook_id == hook.id,
                                            WebhookDelivery.status.in_(("pending", "sending")))
              .values(status="failed", last_error="webhook deleted").execution_options(synchronize_session=False))


def list_deliveries(s: Session, who: Principal, webhook_id: int, limit: int = 100) -> list[WebhookDelivery]:
    hook = get_webhook(s, who, webhook_id)
    return list(s.scalars(select(WebhookDelivery).where(WebhookDelivery.webhook_id == hook.id)
                          .order_by(WebhookDelivery.id.desc()).limit(limit)))


# -- events ---------------------------------------------------------------------------------------------

def alarm_payload(alarm: Alarm) -> dict[str, Any]:
    """The alarm as webhooks see it: the event's JSON payload (stored in the outbox, sent as the body)."""
    return {"id": alarm.id, "installation_id": alarm.installation_id, "direction": alarm.direction,
            "rule": alarm.rule, "height_basis": alarm.height_basis, "height_m": alarm.height_m, "height_lo_m": alarm.height_lo_m,
            "height_hi_m": alarm.height_hi_m, "deviation_n": alarm.deviation_n,
            "deviation_spreads": alarm.deviation_spreads, "joint_m": alarm.joint_m, "segment": alarm.segment,
            "misalignment_mm": alarm.misalignment_mm, "misalignment_sd_mm": alarm.misalignment_sd_mm,
            "trip_ids": alarm.trip_ids, "status": alarm.status,
            "message": alarm.message, "raised_by_trip_id": alarm.raised_by_trip_id,
            "last_trip_id": alarm.last_trip_id,
            "raised_at": alarm.raised_at.isoformat() if alarm.raised_at else None,
            "resolved_at": alarm.resolved_at.isoformat() if alarm.resolved_at else None,
            "rail_side": alarm.rail_side, "growth_model": alarm.growth_model,
            "growth_mm_per_day": alarm.growth_mm_per_day, "maintenance_limit_mm": alarm.maintenance_limit_mm,
            "due_at": _iso(alarm.due_at), "due_lo_at": _iso(alarm.due_lo_at), "due_hi_at": _iso(alarm.due_hi_at),
            "forecast_note": alarm.forecast_note}


def _iso(t: dt.datetime | None) -> str | None:
    return t.isoformat() if t is not None else None


def emit(s: Session, tenant_id: int, installation_id: int | None, kind: str, payload: dict[str, Any], *,
         alarm_id: int | None = None, only_webhook: int | None = None) -> NotificationEvent:
    """Write an event and its deliveries in the caller's transaction (the outbox)."""
    event = NotificationEvent(tenant_id=tenant_id, installation_id=installation_id, alarm_id=alarm_id,
                              kind=kind, payload=payload)
    s.add(event)
    s.flush()
    q = select(Webhook).where(Webhook.tenant_id == tenant_id, Webhook.deleted_at.is_(None))
    if only_webhook is not None:
        q = q.where(Webhook.id == only_webhook)
    elif installation_id is not None:
        q = q.where((Webhook.installation_id.is_(None)) | (Webhook.installation_id == installation_id))
    else:
        q = q.where(Webhook.installation_id.is_(None))
    for hook in s.scalars(q):
        if only_webhook is None and kind not in hook.events:
            continue
        order_key = f"alarm:{alarm_id}" if alarm_id is not None else f"event:{event.id}"
        s.add(WebhookDelivery(tenant_id=tenant_id, webhook_id=hook.id, event_id=event.id, order_key=order_key,
                              status="pending", next_attempt_at=event.created_at or utcnow()))
    s.flush()
    return event


def emit_alarm(s: Session, alarm: Alarm, change: str) -> NotificationEvent:
    """``change``: raised, updated, resolved or due (its forecast due date came within the plan's horizon)."""
    s.flush()  # the alarm's id
    return emit(s, alarm.tenant_id, alarm.installation_id, f"alarm.{change}", alarm_payload(alarm),
                alarm_id=alarm.id)


def emit_test(s: Session, who: Principal, webhook_id: int) -> WebhookDelivery:
    hook = get_webhook(s, who, webhook_id)
    event = emit(s, who.tenant_id, hook.installation_id, "ping",
                 {"webhook_id": hook.id, "message": "test event from liftmon"}, only_webhook=hook.id)
    delivery = s.scalar(select(WebhookDelivery).where(WebhookDelivery.event_id == event.id))
    assert delivery is not None  # emit wrote it: the event is for this (live) webhook only
    return delivery


GROWTH_TO_NOTIFY = 1.25  # an alarm's |deviation| must grow by this factor over the last notified one


def emit_alarm_if_grown(s: Session, alarm: Alarm) -> NotificationEvent | None:
    """An "updated" event when the alarm's change has grown since its last event (a developing
    defect), not on every trip that still shows it."""
    last = s.scalar(select(NotificationEvent.payload).where(NotificationEvent.alarm_id == alarm.id)
                    .order_by(NotificationEvent.id.desc()).limit(1))
    before = abs(float((last or {}).get("deviation_n") or 0.0))
    if last is not None and abs(alarm.deviation_n) <= GROWTH_TO_NOTIFY * before:
        return None
    return emit_alarm(s, alarm, "updated")


# -- delivery -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DeliveryPolicy:
    timeout_s: float = 10.0
    max_attempts: int = 12
    backoff_s: float = 5.0
    backoff_max_s: float = 3600.0
    lease_s: float = 60.0
    allow_private: bool = False

    @classmethod
    def from_settings(cls, settings) -> "DeliveryPolicy":
        return cls(timeout_s=settings.webhook_timeout_s, max_attempts=settings.webhook_max_attempts,
                   backoff_s=settings.webhook_backoff_s, backoff_max_s=settings.webhook_backoff_max_s,
                   lease_s=max(settings.webhook_timeout_s * 3, 30.0),
                   allow_private=settings.webhook_allow_private)

    def backoff(self, attempts: int) -> float:
        """Exponential backoff with full jitter, capped."""
        cap = min(self.backoff_max_s, self.backoff_s * 2 ** max(attempts - 1, 0))
        return cap * (0.5 + secrets.randbelow(1000) / 2000)


def _due(s: Session, now: dt.datetime, limit: int) -> list[int]:
    earlier = aliased(WebhookDelivery)
    blocked = exists().where(and_(earlier.webhook_id == WebhookDelivery.webhook_id,
                                  earlier.order_key == WebhookDelivery.order_key,
                                  earlier.id < WebhookDelivery.id,
                                  earlier.status.in_(("pending", "sending"))))
    pending = (WebhookDelivery.status == "pending") & (WebhookDelivery.next_attempt_at <= now)
    lapsed = (WebhookDelivery.status == "sending") & (WebhookDelivery.lease_until < now)
    return list(s.scalars(select(WebhookDelivery.id).where(pending | lapsed, ~blocked)
                          .order_by(WebhookDelivery.id).limit(limit)))


def _claim(sessions: sessionmaker[Session], delivery_id: int, now: dt.datetime, policy: DeliveryPolicy) -> bool:
    cond = (WebhookDelivery.id == delivery_id) & (
        ((WebhookDelivery.status == "pending") & (WebhookDelivery.next_attempt_at <= now))
        | ((WebhookDelivery.status == "sending") & (WebhookDelivery.lease_until < now)))
    with session_scope(sessions) as s:
        res = execute_dml(s, update(WebhookDelivery).where(cond).values(
            status="sending", lease_until=now + dt.timedelta(seconds=policy.lease_s),
            attempts=WebhookDelivery.attempts + 1).execution_options(synchronize_session=False))
        return res.rowcount == 1


def _request(sessions: sessionmaker[Session], delivery_id: int):
    with sessions() as s:
        d = s.get(WebhookDelivery, delivery_id)
        assert d is not None  # claimed just now
        hook = s.get(Webhook, d.webhook_id)
        event = s.get(NotificationEvent, d.event_id)
        assert hook is not None and event is not None  # a delivery is deleted with its webhook and event
        body = json.dumps({"delivery_id": d.id, "event_id": event.id, "type": event.kind,
                           "created_at": event.created_at.isoformat(), "tenant_id": event.tenant_id,
                           "installation_id": event.installation_id, "data": event.payload},
                          separators=(",", ":"), sort_keys=True).encode()
        return d.attempts, hook.url, hook.secret, hook.deleted_at is not None, event.kind, body


def _finish(sessions: sessionmaker[Session], delivery_id: int, **values) -> None:
    with session_scope(sessions) as s:
        s.execute(update(WebhookDelivery).where(WebhookDelivery.id == delivery_id,
                                                WebhookDelivery.status == "sending")
                  .values(lease_until=None, **values).execution_options(synchronize_session=False))


def deliver_one(sessions: sessionmaker[Session], delivery_id: int, client, policy: DeliveryPolicy,
                now: dt.datetime | None = None) -> str | None:
    """Claim and send one delivery; returns its new status, or None when another deliverer has it."""
    now = now or utcnow()
    if not _claim(sessions, delivery_id, now, policy):
        return None
    attempts, url, secret, deleted, kind, body = _request(sessions, delivery_id)
    if deleted:
        _finish(sessions, delivery_id, status="failed", last_error="webhook deleted")
        return "failed"
    code, error = None, None
    host = urlsplit(url).hostname or ""
    if not policy.allow_private and _is_private(host):  # checked again: DNS may have changed
        error = f"host {host!r} resolves to a loopback or private address"
    else:
        headers = {"Content-Type": "application/json", SIGNATURE_HEADER: sign(secret, body),
                   DELIVERY_HEADER: str(delivery_id), EVENT_HEADER: kind, "User-Agent": "liftmon-webhooks"}
        try:
            resp = client.post(url, content=body, headers=headers, timeout=policy.timeout_s)
            code = resp.status_code
            if 200 <= code < 300:
                _finish(sessions, delivery_id, status="delivered", delivered_at=utcnow(), last_status_code=code,
                        last_error=None)
                return "delivered"
            error = f"receiver answered {code}"
        except Exception as exc:  # noqa: BLE001 - any transport failure is retried
            error = f"{type(exc).__name__}: {exc}"[:500]
    if attempts >= policy.max_attempts:
        _finish(sessions, delivery_id, status="failed", last_status_code=code,
                last_error=f"gave up after {attempts} attempts; last: {error}")
        return "failed"
    _finish(sessions, delivery_id, status="pending", last_status_code=code, last_error=error,
            next_attempt_at=utcnow() + dt.timedelta(seconds=policy.backoff(attempts)))
    return "pending"


@dataclass(frozen=True, slots=True)
class DeliveryRound:
    """What one :func:`deliver_due` did: deliveries by the status they reached (claimed ones only)."""

    delivered: int = 0
    pending: int = 0  # failed this time, retried after the backoff
    failed: int = 0  # gave up (attempts used up, or the webhook was deleted)

    def __bool__(self) -> bool:
        return bool(self.delivered or self.pending or self.failed)


def deliver_due(sessions: sessionmaker[Session], client, policy: DeliveryPolicy, limit: int = 100,
                max_passes: int = 10) -> DeliveryRound:
    """Send every due delivery, in id order. A delivery that waited behind an earlier event of its
    alarm becomes due when that one is delivered, so passes repeat while they deliver something."""
    counts = {"delivered": 0, "pending": 0, "failed": 0}
    for _ in range(max_passes):
        with sessions() as s:
            due = [(d.id, d.webhook_id, d.order_key) for d in s.execute(
                select(WebhookDelivery.id, WebhookDelivery.webhook_id, WebhookDelivery.order_key)
                .where(WebhookDelivery.id.in_(_due(s, utcnow(), limit))).order_by(WebhookDelivery.id))]
        delivered = 0
        blocked: set[tuple[int, str]] = set()
        for did, webhook_id, order_key in due:
            if (webhook_id, order_key) in blocked:  # an earlier event of this alarm failed: keep the order
                continue
            status = deliver_one(sessions, did, client, policy)
            if status is not None:
                counts[status] += 1
            if status == "delivered":
                delivered += 1
            else:
                blocked.add((webhook_id, order_key))
        if not delivered:
            break
    done = DeliveryRound(**counts)
    if done:
        log.info("webhook deliveries: %s", {k: v for k, v in counts.items() if v})
    return done
