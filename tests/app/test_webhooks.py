"""Alarm notifications: signed webhooks fed by a database outbox, delivered at least once with the same
delivery id, in order per alarm, surviving a receiver that is down and a deliverer that dies."""

from __future__ import annotations

import datetime as dt
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from app.core.db import session_scope
from app.main import create_app
from app.models import Alarm, Installation, WebhookDelivery, utcnow
from app.services import notifications
from app.services.notifications import DeliveryPolicy, DeliveryRound, deliver_due, sign, verify_signature

FAST = DeliveryPolicy(timeout_s=2.0, max_attempts=50, backoff_s=0.01, backoff_max_s=0.05, lease_s=30.0,
                      allow_private=True)


class Receiver:
    """A webhook receiver on loopback that can be 'down' (answers 503) and records what it accepted."""

    def __init__(self):
        self.down = False
        self.received: list[dict] = []
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers["Content-Length"]))
                if outer.down:
                    self.send_response(503)
                    self.end_headers()
                    return
                with outer.lock:
                    outer.received.append({"body": body, "headers": dict(self.headers)})
                self.send_response(204)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


@pytest.fixture
def private_client(settings):
    """The API with loopback webhook targets allowed (the tests' receiver is on loopback)."""
    with TestClient(create_app(settings.model_copy(update={"webhook_allow_private": True}))) as c:
        yield c


def _alarm(s, inst_id: int, height: float = 1.25) -> Alarm:
    inst = s.get(Installation, inst_id)
    a = Alarm(tenant_id=inst.tenant_id, installation_id=inst.id, direction="up", rule="k_of_n",
              bin_index=int(round(height / 0.05)),  # one unresolved alarm per bin (a unique index)
              height_m=height, height_lo_m=height - 0.05, height_hi_m=height + 0.05, deviation_n=12.0,
              status="open", message="test alarm")
    s.add(a)
    s.flush()
    return a


def test_signature_round_trip_tamper_and_replay():
    body = b'{"a":1}'
    header = sign("s3cret", body)
    assert verify_signature("s3cret", body, header)
    assert not verify_signature("s3cret", body + b" ", header)
    assert not verify_signature("other", body, header)
    old = sign("s3cret", body, timestamp=time.time() - 3600)
    assert not verify_signature("s3cret", body, old)  # replayed an hour later
    assert not verify_signature("s3cret", body, "garbage")


def test_webhook_urls_are_checked(client, private_client, keys):
    for url, why in (("ftp://example.com/x", "http or https"), ("file:///etc/passwd", "http or https"),
                     ("http://127.0.0.1:9/x", "loopback or private"), ("http://10.1.2.3/x", "loopback or private"),
                     ("http://user:pw@example.com/x", "credentials")):
        r = client.post("/api/v1/webhooks", json={"url": url}, headers=keys["a_admin"])
        assert r.status_code == 422 and why in r.text, (url, r.text)
    # an admin setting allows plant-network (and test) receivers
    r = private_client.post("/api/v1/webhooks", json={"url": "http://127.0.0.1:9/x"}, headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    assert len(r.json()["secret"]) == 64
    r = private_client.post("/api/v1/webhooks", json={"url": "http://127.0.0.1:9/x", "events": ["alarm.nope"]},
                            headers=keys["a_admin"])
    assert r.status_code == 422


def test_webhook_routes_are_admin_only_and_tenant_scoped(private_client, keys):
    c = private_client
    assert c.post("/api/v1/webhooks", json={"url": "http://127.0.0.1:9/x"}, headers=keys["a_viewer"]).status_code == 403
    hook = c.post("/api/v1/webhooks", json={"url": "http://127.0.0.1:9/x"}, headers=keys["a_admin"]).json()
    assert "secret" not in c.get("/api/v1/webhooks", headers=keys["a_admin"]).json()[0]
    assert c.get(f"/api/v1/webhooks/{hook['id']}/deliveries", headers=keys["b_admin"]).status_code == 404
    assert c.delete(f"/api/v1/webhooks/{hook['id']}", headers=keys["b_admin"]).status_code == 404
    assert c.delete(f"/api/v1/webhooks/{hook['id']}", headers=keys["a_admin"]).status_code == 204
    assert c.get("/api/v1/webhooks", headers=keys["a_admin"]).json() == []


def test_receiver_down_then_up_gets_every_event_once_per_delivery_id_in_order(
        private_client, keys, installation, sessions, receiver):
    hook = private_client.post("/api/v1/webhooks", json={"url": receiver.url}, headers=keys["a_admin"]).json()
    secret = hook["secret"]
    receiver.down = True
    with session_scope(sessions) as s:  # two alarms, each raised, grown, resolved: six events
        alarms = [_alarm(s, installation["id"], h) for h in (0.8, 1.6)]
        for a in alarms:
            notifications.emit_alarm(s, a, "raised")
        for a in alarms:
            a.deviation_n = 30.0
            assert notifications.emit_alarm_if_grown(s, a) is not None
            a.deviation_n = 31.0  # not grown enough: no event
            assert notifications.emit_alarm_if_grown(s, a) is None
        for a in alarms:
            a.status, a.resolved_at = "resolved", utcnow()
            notifications.emit_alarm(s, a, "resolved")
        alarm_ids = [a.id for a in alarms]
    with httpx.Client() as http:
        for _ in range(5):  # the receiver is down: every attempt fails and is rescheduled
            deliver_due(sessions, http, FAST)
            time.sleep(0.06)
        assert receiver.received == []
        with sessions() as s:
            rows = list(s.scalars(select(WebhookDelivery)))
            assert len(rows) == 6 and all(r.status == "pending" for r in rows)
            # only the first event of each alarm was tried; the later ones wait behind it (order)
            assert sorted(r.last_status_code or 0 for r in rows) == [0, 0, 0, 0, 503, 503]
        receiver.down = False
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            deliver_due(sessions, http, FAST)
            with sessions() as s:
                if all(r.status == "delivered" for r in s.scalars(select(WebhookDelivery))):
                    break
            time.sleep(0.06)
    got = [(json.loads(r["body"]), r) for r in receiver.received]
    ids = [b["delivery_id"] for b, _ in got]
    assert sorted(set(ids)) == sorted(ids) and len(ids) == 6, ids  # each delivery once (no retry succeeded twice)
    for body, r in got:
        assert verify_signature(secret, r["body"], r["headers"][notifications.SIGNATURE_HEADER])
        assert r["headers"][notifications.DELIVERY_HEADER] == str(body["delivery_id"])
    for aid in alarm_ids:
        kinds = [b["type"] for b, _ in got if b["data"]["id"] == aid]
        assert kinds == ["alarm.raised", "alarm.updated", "alarm.resolved"], kinds
    listed = private_client.get(f"/api/v1/webhooks/{hook['id']}/deliveries", headers=keys["a_admin"]).json()
    assert len(listed) == 6 and all(d["status"] == "delivered" for d in listed)
    assert sorted(d["attempts"] for d in listed)[-2:] >= [6, 6]  # the raised events: 5 failures, then delivered


def test_deliverer_dying_mid_request_loses_nothing(private_client, keys, installation, sessions, receiver):
    """A deliverer that claimed a delivery and died (no answer recorded) leaves a lease that lapses;
    the next deliverer sends the same delivery id again, and a later event of that alarm waits for it."""
    private_client.post("/api/v1/webhooks", json={"url": receiver.url}, headers=keys["a_admin"])
    with session_scope(sessions) as s:
        a = _alarm(s, installation["id"])
        notifications.emit_alarm(s, a, "raised")
        a.status = "resolved"
        notifications.emit_alarm(s, a, "resolved")
    with sessions() as s:
        first, second = s.scalars(select(WebhookDelivery.id).order_by(WebhookDelivery.id)).all()
    now = utcnow()
    assert notifications._claim(sessions, first, now, FAST)  # ... and the process is killed here
    with httpx.Client() as http:
        assert deliver_due(sessions, http, FAST) == DeliveryRound()  # leased, and the resolved event waits behind it
        assert receiver.received == []
        with session_scope(sessions) as s:  # the lease lapses
            s.execute(update(WebhookDelivery).where(WebhookDelivery.id == first)
                      .values(lease_until=now - dt.timedelta(seconds=1)))
        assert deliver_due(sessions, http, FAST) == DeliveryRound(delivered=2)
    bodies = [json.loads(r["body"]) for r in receiver.received]
    assert [(b["delivery_id"], b["type"]) for b in bodies] == [(first, "alarm.raised"), (second, "alarm.resolved")]


def test_test_event_and_resolving_through_the_api_notify(private_client, keys, installation, sessions, receiver):
    hook = private_client.post("/api/v1/webhooks", json={"url": receiver.url, "installation_id": installation["id"]},
                               headers=keys["a_admin"]).json()
    r = private_client.post(f"/api/v1/webhooks/{hook['id']}/test", headers=keys["a_admin"])
    assert r.status_code == 202 and r.json()["status"] == "pending"
    with session_scope(sessions) as s:
        alarm_id = _alarm(s, installation["id"]).id
    assert private_client.post(f"/api/v1/alarms/{alarm_id}/resolve", headers=keys["a_admin"]).status_code == 200
    with httpx.Client() as http:
        assert deliver_due(sessions, http, FAST) == DeliveryRound(delivered=2)
    kinds = [json.loads(r["body"])["type"] for r in receiver.received]
    assert kinds == ["ping", "alarm.resolved"]
