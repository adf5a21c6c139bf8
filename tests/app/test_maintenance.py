"""Maintenance planning end to end through the HTTP API: a drawn test-bench lift learns its baseline,
then one of its joints works loose (its misalignment grows by a fixed step per trip); the alarm it
raises carries each trip's size, a growth model and a due date for the installation's limit that
lies near the trip at which the true size crosses it; the plan lists the installation with the
defect (JSON, CSV, and iCalendar that a real parser reads); the "alarm.due" webhook event is sent
once."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json

import httpx
import numpy as np
import pytest
from sqlalchemy import select

from app.core.db import session_scope
from app.models import Alarm, Installation, NotificationEvent, WebhookDelivery
from app.services import maintenance, notifications
from app.services.notifications import DeliveryPolicy, deliver_due
from liftcore.physics.rails import JointMisalignment
from tests.app.factories import CTYPE
from tests.app.real_lifts import RealLift
from tests.app.test_webhooks import Receiver

LEARN = 20
START_MM, STEP_MM, LIMIT_MM = 0.6, 0.06, 1.5  # the joint crosses the limit at loose trip 15
LOOSE = 13
FAST = DeliveryPolicy(timeout_s=2.0, max_attempts=50, backoff_s=0.01, backoff_max_s=0.05, lease_s=30.0,
                      allow_private=True)


@pytest.fixture
def settings(settings):
    return settings.model_copy(update={"webhook_allow_private": True})  # the receiver is on loopback


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def _upload(client, keys, iid, log, query, start: dt.datetime):
    from liftcore.trip.codecs import write_trip_bytes

    log = type(log)(log.meta.model_copy(update={"start_time": start}), dict(log.columns))
    r = client.post(f"/api/v1/installations/{iid}/trips", content=write_trip_bytes(log, "parquet"),
                    headers={**keys["a_uploader"], "Content-Type": CTYPE["parquet"]}, params=query)
    assert r.status_code == 202, r.text


def test_loosening_joint_gets_a_due_date_a_plan_and_one_due_event(client, keys, worker, sessions, receiver, backend):
    if backend != "sqlite":
        pytest.skip("the chain's figures are the same on PostgreSQL; the plan query runs in test_plan_* there")
    lift = RealLift.draw("test-bench", 5)
    r = client.post("/api/v1/installations", json={"name": "bench-loosening", "preset": "test-bench",
                                                   "alarms": {"maintenance_limit_mm": LIMIT_MM}},
                    headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    iid = r.json()["id"]
    hook = client.post("/api/v1/webhooks", json={"url": receiver.url, "events": ["alarm.due"]},
                       headers=keys["a_admin"]).json()
    joint = lift.params.cabin_rails.joints[1]
    total = LEARN + LOOSE
    # the trips end now, one an hour: the due date is then a date of this week, as a planner sees it
    t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0) - dt.timedelta(hours=total)
    for k in range(total):
        j = k - LEARN
        faults = (JointMisalignment(joint, START_MM + STEP_MM * j, "cabin-right"),) if j >= 0 else ()
        log, query = lift.trip(k, up=k % 2 == 0, faults=faults)
        _upload(client, keys, iid, log, query, t0 + dt.timedelta(hours=k))
        assert worker.drain() == 1
    alarms = client.get("/api/v1/alarms", params={"installation_id": iid, "status": "open"},
                        headers=keys["a_viewer"]).json()
    assert len(alarms) == 1, alarms
    (alarm,) = alarms
    sizes = client.get(f"/api/v1/alarms/{alarm['id']}/sizes", headers=keys["a_viewer"]).json()
    # the size is the joint's whole misalignment: the drawn lift's own (background) one there is in it
    (background,) = [b.offset_mm for b in lift.background if b.height == joint and b.rail == "cabin-right"]
    true_due = t0 + dt.timedelta(hours=LEARN + (LIMIT_MM - START_MM - background) / STEP_MM)
    due = dt.datetime.fromisoformat(alarm["due_at"])
    print(f"\nsizes {[round(x['misalignment_mm'], 2) for x in sizes]}; {alarm['growth_model']}, "
          f"{alarm['growth_mm_per_day']:.2f} mm/day, due {due} (true {true_due}), {alarm['forecast_note']}")
    assert len(sizes) >= 5 and sizes[-1]["misalignment_mm"] > sizes[0]["misalignment_mm"]
    assert alarm["growth_model"] in ("linear", "accelerating") and alarm["growth_mm_per_day"] > 0
    assert abs((due - true_due).total_seconds()) < 4 * 3600, (due, true_due)
    lo, hi = (dt.datetime.fromisoformat(alarm[k]) for k in ("due_lo_at", "due_hi_at"))
    assert lo <= due <= hi

    plan = client.get("/api/v1/plan", params={"horizon": "30d"}, headers=keys["a_viewer"]).json()
    (visit,) = plan["visits"]
    assert visit["installation_id"] == iid and visit["defects"][0]["alarm_id"] == alarm["id"]
    assert visit["defects"][0]["rail"] in ("cabin-left", "cabin-right", "undetermined")
    # the counterweight's guides while the car passes the defect: the travel's ends add up (0.4 + 2.1 m)
    assert visit["defects"][0]["counterweight_height_m"] == pytest.approx(
        lift.params.motion.lowest + lift.params.motion.highest - alarm["height_m"], abs=0.01)
    assert "counterweight rails at" in visit["defects"][0]["action"]
    assert client.get("/api/v1/plan", params={"horizon": "30d"}, headers=keys["b_admin"]).json()["visits"] == []
    rows = list(csv.DictReader(io.StringIO(client.get("/api/v1/plan", params={"format": "csv"},
                                                      headers=keys["a_viewer"]).text)))
    assert [int(r["alarm_id"]) for r in rows] == [alarm["id"]] and float(rows[0]["misalignment_mm"]) > 0

    import icalendar

    r = client.get("/api/v1/plan", params={"format": "ics"}, headers=keys["a_viewer"])
    assert r.headers["content-type"].startswith("text/calendar")
    (event,) = icalendar.Calendar.from_ical(r.content).walk("VEVENT")
    assert "bench-loosening" in str(event["SUMMARY"]) and f"{alarm['height_m']:.2f} m" in str(event["DESCRIPTION"])

    with httpx.Client() as http:
        for _ in range(3):
            deliver_due(sessions, http, FAST)
    bodies = [json.loads(x["body"]) for x in receiver.received]
    assert [(b["type"], b["data"]["id"]) for b in bodies] == [("alarm.due", alarm["id"])], bodies
    with sessions() as s:
        assert len(list(s.scalars(select(WebhookDelivery).where(WebhookDelivery.webhook_id == hook["id"])))) == 1


def _alarm(s, inst_id: int, height: float, due: dt.datetime | None, status: str = "open") -> Alarm:
    inst = s.get(Installation, inst_id)
    a = Alarm(tenant_id=inst.tenant_id, installation_id=inst.id, direction="up", rule="k_of_n",
              bin_index=int(round(height / 0.05)), height_basis="rail", height_m=height, height_lo_m=height - 0.05,
              height_hi_m=height + 0.05, deviation_n=12.0, status=status, message="test alarm", due_at=due,
              misalignment_mm=0.8, growth_model="linear", growth_mm_per_day=0.01)
    s.add(a)
    s.flush()
    return a


def _installations(client, keys, n: int, who: str = "a_admin") -> list[int]:
    out = []
    for k in range(n):
        r = client.post("/api/v1/installations", json={"name": f"plan-{who}-{k}", "preset": "test-bench"},
                        headers=keys[who])
        assert r.status_code == 201, r.text
        out.append(r.json()["id"])
    return out


def test_plan_orders_visits_by_due_date_within_the_horizon_per_tenant(client, keys, sessions):
    now = dt.datetime.now(dt.timezone.utc)
    a1, a2, a3 = _installations(client, keys, 3)
    (b1,) = _installations(client, keys, 1, "b_admin")
    with session_scope(sessions) as s:
        late = _alarm(s, a1, 1.0, now + dt.timedelta(days=20)).id
        soon = _alarm(s, a1, 2.0, now + dt.timedelta(days=3)).id
        overdue = _alarm(s, a2, 1.5, now - dt.timedelta(days=2)).id
        _alarm(s, a3, 1.0, now + dt.timedelta(days=90))  # beyond a 30-day horizon
        _alarm(s, a3, 2.0, None)  # no growth: never due
        _alarm(s, a3, 0.5, now, status="resolved")  # repaired: not in the plan
        _alarm(s, b1, 1.0, now)  # the other tenant's
    plan = client.get("/api/v1/plan", params={"horizon": "30d"}, headers=keys["a_viewer"]).json()
    assert [(v["installation_id"], [d["alarm_id"] for d in v["defects"]]) for v in plan["visits"]] == \
        [(a2, [overdue]), (a1, [soon, late])]
    assert [d["overdue"] for v in plan["visits"] for d in v["defects"]] == [True, False, False]
    assert plan["visits"][0]["defects"][0]["rail"] == "undetermined"
    assert plan["horizon_days"] == 30
    week = client.get("/api/v1/plan", params={"horizon": "1w"}, headers=keys["a_viewer"]).json()
    assert [d["alarm_id"] for v in week["visits"] for d in v["defects"]] == [overdue, soon]
    other = client.get("/api/v1/plan", headers=keys["b_admin"]).json()
    assert [v["installation_id"] for v in other["visits"]] == [b1]
    for bad in ("soon", "-3d", "0", "99999d", "1e400"):
        r = client.get("/api/v1/plan", params={"horizon": bad}, headers=keys["a_viewer"])
        assert r.status_code == 422 and "horizon" in r.text, (bad, r.text)


def test_due_event_once_when_the_due_date_enters_the_horizon(client, keys, sessions):
    now = dt.datetime.now(dt.timezone.utc)
    (iid,) = _installations(client, keys, 1)
    with session_scope(sessions) as s:
        inst = s.get(Installation, iid)
        a = _alarm(s, iid, 1.0, now + dt.timedelta(days=45))
        assert not maintenance.notify_due(s, inst, a, now)  # outside the 30-day default horizon
        a.due_at = now + dt.timedelta(days=29)
        assert maintenance.notify_due(s, inst, a, now)
        a.due_at = now + dt.timedelta(days=10)  # a later forecast, still due: no second event
        assert not maintenance.notify_due(s, inst, a, now)
        aid = a.id
    with sessions() as s:
        kinds = [e.kind for e in s.scalars(select(NotificationEvent).where(NotificationEvent.alarm_id == aid))]
        assert kinds == ["alarm.due"]
        assert notifications.alarm_payload(s.get(Alarm, aid))["due_at"] is not None


def test_changing_the_limit_refits_the_due_dates(client, keys, sessions):
    from app.models import DefectObservation, Trip

    (iid,) = _installations(client, keys, 1)
    t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    with session_scope(sessions) as s:
        inst = s.get(Installation, iid)
        a = _alarm(s, iid, 1.0, None)
        for k in range(10):  # 0.5 mm, growing 0.1 mm a day
            trip = Trip(tenant_id=inst.tenant_id, installation_id=iid, trip_uid=f"t{k}", started_at=t0 + dt.timedelta(days=k),
                        mode="service", fmt="parquet", sha256="0" * 64, size_bytes=1, storage_path="x", n_samples=1,
                        duration_s=1.0)
            s.add(trip)
            s.flush()
            s.add(DefectObservation(tenant_id=inst.tenant_id, alarm_id=a.id, trip_id=trip.id,
                                    observed_at=trip.started_at, misalignment_mm=0.5 + 0.1 * k, misalignment_sd_mm=0.02))
        s.flush()
        maintenance.refit(s, inst, a)
        assert a.growth_model == "linear" and a.growth_mm_per_day == pytest.approx(0.1)
        assert a.due_at == pytest.approx(t0 + dt.timedelta(days=5), abs=dt.timedelta(minutes=1))  # 1 mm
        aid = a.id
    rule = client.get(f"/api/v1/installations/{iid}/alarm-rule", headers=keys["a_viewer"]).json()
    r = client.put(f"/api/v1/installations/{iid}/alarm-rule", json={**rule, "maintenance_limit_mm": 2.0},
                   headers=keys["a_admin"])
    assert r.status_code == 200, r.text
    (alarm,) = [x for x in client.get("/api/v1/alarms", params={"installation_id": iid},
                                      headers=keys["a_viewer"]).json() if x["id"] == aid]
    assert alarm["maintenance_limit_mm"] == 2.0
    assert abs(dt.datetime.fromisoformat(alarm["due_at"]) - (t0 + dt.timedelta(days=15))) < dt.timedelta(minutes=1)


def test_a_realignment_is_confirmed_and_a_repair_that_changed_nothing_is_not(client, keys, worker, sessions, backend):
    """Two installations see the same drawn bench and its 1 mm joint until both raise their alarm; a
    technician records a realignment on each; one lift's joint is realigned (its trips are healthy
    again), the other's is not. The first alarm closes as "repair confirmed" within 5 trips and only the
    joint's bins relearn; the second stays open as "repair not effective"."""
    from app.services import baselines

    if backend != "sqlite":
        pytest.skip("the physics is the same on both backends")
    lift = RealLift.draw("test-bench", 6)
    ids = []
    for name in ("realigned", "not-realigned"):
        r = client.post("/api/v1/installations", json={"name": f"bench-{name}", "preset": "test-bench"},
                        headers=keys["a_admin"])
        ids.append(r.json()["id"])
    joint = lift.params.cabin_rails.joints[1]
    fault = JointMisalignment(joint, 1.0, "cabin-right")
    t0 = dt.datetime.now(dt.timezone.utc).replace(microsecond=0) - dt.timedelta(hours=60)
    k = 0

    def trip(iids, faults):
        nonlocal k
        log, query = lift.trip(k, up=k % 2 == 0, faults=faults)
        for iid in iids:
            _upload(client, keys, iid, log, query, t0 + dt.timedelta(hours=k))
        assert worker.drain() == len(iids)
        k += 1

    def open_alarms(iid):
        return client.get("/api/v1/alarms", params={"installation_id": iid, "status": "open"},
                          headers=keys["a_viewer"]).json()

    for _ in range(20):
        trip(ids, ())
    for _ in range(8):
        trip(ids, (fault,))
        if all(open_alarms(i) for i in ids):
            break
    alarms = [open_alarms(i) for i in ids]
    assert [len(a) for a in alarms] == [1, 1], alarms
    r = client.post(f"/api/v1/installations/{ids[0]}/maintenance-actions", json={"kind": "realign", "height_m": joint},
                    headers=keys["a_viewer"])
    assert r.status_code == 403
    actions = []
    for iid in ids:
        r = client.post(f"/api/v1/installations/{iid}/maintenance-actions",
                        json={"kind": "realign", "height_m": joint, "rail": "cabin-right",
                              "performed_at": (t0 + dt.timedelta(hours=k - 0.5)).isoformat(), "note": "shimmed"},
                        headers=keys["a_operator"])
        assert r.status_code == 201, r.text
        actions.append(r.json())
    assert [a["alarm_id"] for a in actions] == [a[0]["id"] for a in alarms]
    assert all(a["status"] == "verifying" for a in actions)
    again = client.post(f"/api/v1/installations/{ids[0]}/maintenance-actions", json={"kind": "realign", "height_m": joint},
                        headers=keys["a_operator"])
    assert again.status_code == 422 and "being verified" in again.text
    with sessions() as s:
        inst = s.get(Installation, ids[0])
        before = {d: baselines.load(s, inst, d, baselines.installation_edges(inst)).per_bin(
            baselines.load(s, inst, d, baselines.installation_edges(inst)).learned) for d in ("up", "down")}
    verdicts = {}
    for n in range(1, 6):
        log, query = lift.trip(k, up=k % 2 == 0, faults=())
        _upload(client, keys, ids[0], log, query, t0 + dt.timedelta(hours=k))
        log, query = lift.trip(k, up=k % 2 == 0, faults=(fault,))
        _upload(client, keys, ids[1], log, query, t0 + dt.timedelta(hours=k))
        assert worker.drain() == 2
        k += 1
        for iid, a in zip(ids, actions):
            got = client.get(f"/api/v1/installations/{iid}/maintenance-actions", headers=keys["a_viewer"]).json()
            (mine,) = [x for x in got if x["id"] == a["id"]]
            if mine["status"] != "verifying" and iid not in verdicts:
                verdicts[iid] = (mine["status"], n, mine["verdict"])
    print(f"\nverdicts {verdicts}")
    assert verdicts[ids[0]][0] == "confirmed" and verdicts[ids[0]][1] <= 5
    assert verdicts[ids[1]][0] == "not_effective"
    done = client.get("/api/v1/alarms", params={"installation_id": ids[0]}, headers=keys["a_viewer"]).json()
    assert done[0]["status"] == "resolved" and "repair confirmed" in done[0]["message"]
    still = open_alarms(ids[1])
    assert len(still) == 1 and "repair not effective" in still[0]["message"]
    with sessions() as s:
        inst = s.get(Installation, ids[0])
        for d in ("up", "down"):
            b = baselines.load(s, inst, d, baselines.installation_edges(inst))
            forgotten = before[d] & ~b.per_bin(b.learned)
            assert forgotten.any() and not (before[d] & ~forgotten & ~b.per_bin(b.learned)).any()
            centres = (b.edges[:-1] + b.edges[1:]) / 2
            assert np.all(np.abs(centres[forgotten] - joint) < 0.5), centres[forgotten]  # the joint's bins only


def test_bad_maintenance_actions_are_refused_by_name(client, keys):
    (iid,) = _installations(client, keys, 1)
    for body, field in [({"kind": "realign"}, "height_m"), ({"kind": "polish"}, "kind"),
                        ({"kind": "lubricate", "height_m": 1.0}, "height_m"),
                        ({"kind": "realign", "height_m": 1.0, "rail": "middle"}, "rail"),
                        ({"kind": "realign", "alarm_id": 999999}, "alarm_id")]:
        r = client.post(f"/api/v1/installations/{iid}/maintenance-actions", json=body, headers=keys["a_operator"])
        assert r.status_code == 422 and field in r.text, (body, r.text)
    r = client.post(f"/api/v1/installations/{iid}/maintenance-actions", json={"kind": "lubricate"},
                    headers=keys["a_operator"])
    assert r.status_code == 201 and r.json()["status"] == "recorded"
    assert client.get(f"/api/v1/installations/{iid}/maintenance-actions", headers=keys["b_admin"]).status_code == 404
