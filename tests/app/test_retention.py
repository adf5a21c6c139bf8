"""Raw-trip retention: past a tenant's retention raw files are deleted and everything else stays (KPIs,
profiles, alarms; the trip page and the raw export say the file expired; a reanalysis skips the trip
and says so); commissioning trips and those a calibration or an active alarm rests on are kept until
released; a sweep that crashes midway deletes nothing twice and nothing it should keep."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import select, update

from app.models import Alarm, Installation, Trip, TripKpi, TwinVersion, utcnow
from app.services import rawstore, retention
from tests.app.factories import upload


@pytest.fixture
def installation(client, keys) -> dict:
    """A bench installation learning its baseline: no alarm of its own rests on the trips here."""
    r = client.post("/api/v1/installations", json={"name": "bench-retention", "preset": "test-bench"},
                    headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    return r.json()


def _trips(client, keys, iid, n, worker) -> list[int]:
    ids = []
    for k in range(n):
        r = upload(client, iid, keys["a_uploader"], trip_id=f"ret-{k}", up=k % 2 == 0)
        assert r.status_code == 202, r.text
        ids.append(r.json()["trip_id"])
    assert worker.drain() == n
    return ids


def _age(sessions, trip_ids, days: float) -> None:
    with sessions() as s:
        s.execute(update(Trip).where(Trip.id.in_(trip_ids)).values(created_at=utcnow() - dt.timedelta(days=days)))
        s.commit()


def _alarm_on(sessions, iid, trip_id) -> int:
    with sessions() as s:
        inst = s.get(Installation, iid)
        a = Alarm(tenant_id=inst.tenant_id, installation_id=iid, direction="up", rule="k_of_n", bin_index=3,
                  height_basis="rail", height_m=1.0, height_lo_m=0.9, height_hi_m=1.1, deviation_n=9.0,
                  status="open", message="test", trip_ids=[trip_id])
        s.add(a)
        s.commit()
        return a.id


def test_old_raw_files_go_and_what_they_rest_under_stays(client, keys, installation, worker, sessions, settings):
    iid = installation["id"]
    plain, commissioning, calibrated, alarmed, young = _trips(client, keys, iid, 5, worker)
    _age(sessions, [plain, commissioning, calibrated, alarmed], 91)
    with sessions() as s:
        s.execute(update(Trip).where(Trip.id == commissioning).values(commissioning=True))
        s.execute(update(TwinVersion).where(TwinVersion.installation_id == iid).values(source_trip_ids=[calibrated]))
        s.commit()
        kpis = s.scalar(select(TripKpi.id).where(TripKpi.trip_id == plain))
    alarm = _alarm_on(sessions, iid, alarmed)
    store = rawstore.for_settings(settings)
    with sessions() as s:
        paths = {t.id: t.storage_path for t in s.scalars(select(Trip))}
    assert retention.sweep(sessions, settings) == {"marked": 1, "expired": 1, "kept_back": 0}
    assert not store.exists(paths[plain]) and all(store.exists(paths[t]) for t in paths if t != plain)
    trip = client.get(f"/api/v1/installations/{iid}/trips/{plain}", headers=keys["a_viewer"]).json()
    assert trip["raw_state"] == "expired" and trip["raw_expired_at"] and trip["kpis"] and trip["profiles"]
    r = client.get(f"/api/v1/installations/{iid}/trips/{plain}/raw", headers=keys["a_viewer"])
    assert r.status_code == 410 and "retention" in r.json()["detail"]
    with sessions() as s:
        assert s.get(TripKpi, kpis) is not None  # the results stay
    usage = client.get("/api/v1/storage", headers=keys["a_viewer"]).json()
    assert (usage["raw_files"], usage["expired_files"], usage["raw_retention_days"]) == (4, 1, 90)
    assert usage["raw_bytes"] == sum(store.get(paths[t]).__len__() for t in paths if t != plain)
    assert retention.sweep(sessions, settings)["expired"] == 0  # nothing left to do
    assert client.post("/login", data={"key": keys["a_viewer"]["X-API-Key"]}, follow_redirects=False).status_code == 303
    page = client.get(f"/installations/{iid}/trips/{plain}").text
    assert 'id="raw-expired"' in page and "/raw\"" not in page  # said, and no download link
    assert 'id="raw-expired"' not in client.get(f"/installations/{iid}/trips/{young}").text
    assert "Raw trips:" in client.get("/").text and "kept 90 days; 1 expired" in client.get("/").text
    # the alarm resolved, its trip is released: it expires by age like any other
    client.post(f"/api/v1/alarms/{alarm}/resolve", headers=keys["a_admin"])
    assert retention.sweep(sessions, settings)["expired"] == 1 and not store.exists(paths[alarmed])
    # a reanalysis skips the expired trips and says why
    r = client.post(f"/api/v1/installations/{iid}/reanalyses", json={}, headers=keys["a_admin"])
    assert r.status_code == 202, r.text
    worker.drain()
    job = client.get(f"/api/v1/installations/{iid}/reanalyses/{r.json()['id']}", headers=keys["a_viewer"]).json()
    assert set(job["skipped"]) == {str(plain), str(alarmed)} and "expired" in job["skipped"][str(plain)]
    assert job["done"] == 3 and job["job"]["status"] == "done"


def test_a_sweep_that_crashes_midway_deletes_nothing_twice_and_nothing_kept(client, keys, installation, worker,
                                                                             sessions, settings, monkeypatch):
    iid = installation["id"]
    ids = _trips(client, keys, iid, 8, worker)
    _age(sessions, ids, 200)
    store = rawstore.for_settings(settings)
    deleted: list[str] = []
    real_delete = type(store).delete

    def crashing(self, key):
        if len(deleted) == 3:
            raise KeyboardInterrupt("the worker was killed")  # not an Exception: nothing catches it
        real_delete(self, key)
        deleted.append(key)

    monkeypatch.setattr(type(store), "delete", crashing)
    with pytest.raises(KeyboardInterrupt):
        retention.sweep(sessions, settings)
    with sessions() as s:
        states = {t.id: t.raw_state for t in s.scalars(select(Trip))}
    assert sorted(states.values()).count("expired") == 3 and sorted(states.values()).count("expiring") == 5
    # while it was down an alarm came to rest on one of the trips being expired: it is kept
    kept = next(t for t in ids if states[t] == "expiring")
    _alarm_on(sessions, iid, kept)
    monkeypatch.setattr(type(store), "delete", lambda self, key: (real_delete(self, key), deleted.append(key)))
    counts = retention.sweep(sessions, settings)
    assert counts == {"marked": 0, "expired": 4, "kept_back": 1}
    assert len(deleted) == len(set(deleted)) == 7  # each file once
    with sessions() as s:
        trips = {t.id: t for t in s.scalars(select(Trip))}
    assert trips[kept].raw_state == "present" and store.exists(trips[kept].storage_path)
    assert all(trips[t].raw_state == "expired" and not store.exists(trips[t].storage_path) for t in ids if t != kept)


def test_the_retention_is_the_tenants_own(client, keys):
    r = client.get("/api/v1/storage", headers=keys["a_viewer"]).json()
    assert r["raw_retention_days"] == 90 and r["retention_is_default"] and r["store"] == "local"
    assert client.put("/api/v1/storage", json={"raw_retention_days": 30}, headers=keys["a_viewer"]).status_code == 403
    for bad in (0, -1, 100000, "soon"):
        r = client.put("/api/v1/storage", json={"raw_retention_days": bad}, headers=keys["a_admin"])
        assert r.status_code == 422 and "raw_retention_days" in r.text
    r = client.put("/api/v1/storage", json={"raw_retention_days": 30}, headers=keys["a_admin"])
    assert r.status_code == 200 and r.json()["raw_retention_days"] == 30 and not r.json()["retention_is_default"]
    assert client.get("/api/v1/storage", headers=keys["b_admin"]).json()["raw_retention_days"] == 90
    r = client.put("/api/v1/storage", json={"raw_retention_days": None}, headers=keys["a_admin"])
    assert r.json()["retention_is_default"]
