"""The trip job end to end (in-process worker), result idempotency, failures, retries, reconciler."""

import datetime as dt
import os
import time

import numpy as np
import pytest
from sqlalchemy import func, select, update

from app.core.db import session_scope
from app.jobs import runner
from app.jobs.reconciler import reconcile, sweep_orphan_files
from app.models import Job, Trip, TripKpi, TripProfile, utcnow
from tests.app.factories import START, upload


def _counts(sessions, trip_id):
    with sessions() as s:
        return (s.scalar(select(func.count()).select_from(TripKpi).where(TripKpi.trip_id == trip_id)),
                s.scalar(select(func.count()).select_from(TripProfile).where(TripProfile.trip_id == trip_id)))


def test_upload_job_kpis_end_to_end_peak_at_fault(client, keys, installation, worker, sessions):
    acc = upload(client, installation["id"], keys["a_uploader"], fault_height=1.25).json()
    assert worker.drain() == 1
    job = client.get(f"/api/v1/jobs/{acc['job_id']}", headers=keys["a_viewer"]).json()
    assert job["status"] == "done" and job["attempts"] == 1 and job["duration_s"] > 0
    trip = client.get(f"/api/v1/installations/{installation['id']}/trips/{acc['trip_id']}",
                      headers=keys["a_viewer"]).json()
    prof, rail = trip["profiles"]
    assert (prof["direction"], prof["height_basis"]) == ("up", "car")
    assert (rail["direction"], rail["height_basis"]) == ("up", "rail")
    assert rail["estimated"] is None and rail["twin"] is None
    for p in (prof, rail):  # on the bench the shoes' kinks merge: both peak at the joint
        dev = np.array([np.nan if x is None else x for x in p["deviation"]])
        edges = np.array(p["bin_edges"])
        centre = 0.5 * (edges[:-1] + edges[1:])
        peak = centre[np.nanargmax(np.abs(dev))]
        assert abs(peak - 1.25) <= 0.05, (p["height_basis"], peak)
    # the rail bins extend the car bins by the shoe offset (0.12 m: 3 bins of 5 cm) at both ends
    assert rail["bin_edges"][0] == pytest.approx(prof["bin_edges"][0] - 0.15)
    assert len(rail["bin_edges"]) == len(prof["bin_edges"]) + 6
    (defect,) = rail["defects"]  # 1 mm at 1.25 m, 10 kg
    assert abs(defect["height"] - 1.25) <= 0.05 and defect["joint"] == 1.25
    assert defect["misalignment_mm"] == pytest.approx(1.0, rel=0.3) and defect["size_n"] > 10
    (k,) = trip["kpis"]
    assert abs(k["max_deviation_height"] - 1.25) <= 0.05
    assert k["max_abs_deviation"] > 10.0
    assert k["mean_f_twin"] == pytest.approx(-24.06, abs=0.5)  # opposes the upward motion: along -z
    hist = client.get(f"/api/v1/installations/{installation['id']}/kpis", headers=keys["a_viewer"]).json()
    assert [i["trip_id"] for i in hist["items"]] == [acc["trip_id"]]


def test_healthy_trip_has_small_deviation(client, keys, installation, worker):
    acc = upload(client, installation["id"], keys["a_uploader"], fault_height=None).json()
    worker.drain()
    trip = client.get(f"/api/v1/installations/{installation['id']}/trips/{acc['trip_id']}",
                      headers=keys["a_viewer"]).json()
    assert trip["kpis"][0]["max_abs_deviation"] < 1.0


def test_rerun_is_harmless_one_result_set(client, keys, installation, worker, sessions, settings):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    worker.drain()
    assert runner.run_job(worker.context, acc["job_id"]) == "skipped"  # done jobs are not claimed again
    # Even a forced second computation replaces, never duplicates, the results.
    with session_scope(sessions) as s:
        s.execute(update(Job).values(status="queued"))
    assert runner.run_job(worker.context, acc["job_id"]) == "done"
    assert _counts(sessions, acc["trip_id"]) == (1, 2)  # one KPI row, a car and a rail profile


def test_two_workers_racing_for_a_job_claim_it_once(client, keys, installation, worker, sessions):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    ctx = worker.context
    assert runner.claim(ctx, acc["job_id"], "w1") is True
    assert runner.claim(ctx, acc["job_id"], "w2") is False


def test_failed_job_keeps_error_and_can_be_retried(client, keys, installation, worker, sessions):
    iid = installation["id"]
    # x9 (groups a,b,f,i) estimates the machine torque, not the cabin friction: the job must fail
    client.patch(f"/api/v1/installations/{iid}", json={"estimator": {"model": "x9", "sensors": "y6"}},
                 headers=keys["a_admin"])
    acc = upload(client, iid, keys["a_uploader"]).json()
    worker.drain()
    job = client.get(f"/api/v1/jobs/{acc['job_id']}", headers=keys["a_viewer"]).json()
    assert job["status"] == "failed" and "cabin friction" in job["error"], job["error"]
    failed = client.get("/api/v1/jobs", params={"status": "failed"}, headers=keys["a_viewer"]).json()["items"]
    assert [j["id"] for j in failed] == [acc["job_id"]]
    assert client.get("/api/v1/jobs", params={"status": "failed"}, headers=keys["b_admin"]).json()["items"] == []
    assert client.post(f"/api/v1/jobs/{acc['job_id']}/retry", headers=keys["a_viewer"]).status_code == 403
    # fix the cause, then retry: the error stays visible until the retry succeeds
    client.patch(f"/api/v1/installations/{iid}", json={"estimator": {"model": "x5np", "sensors": "y6"}},
                 headers=keys["a_admin"])
    r = client.post(f"/api/v1/jobs/{acc['job_id']}/retry", headers=keys["a_admin"])
    assert r.status_code == 202 and r.json()["status"] == "queued" and "cabin friction" in r.json()["error"]
    worker.drain()
    job = client.get(f"/api/v1/jobs/{acc['job_id']}", headers=keys["a_viewer"]).json()
    assert job["status"] == "done" and job["error"] is None
    r = client.post(f"/api/v1/jobs/{acc['job_id']}/retry", headers=keys["a_admin"])
    assert r.status_code == 422 and "only failed jobs" in r.json()["detail"]


def test_reconciler_requeues_expired_lease_then_fails_after_max_attempts(client, keys, installation, worker,
                                                                         sessions, settings):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    jid = acc["job_id"]
    worker.flush()  # the message is lost
    later = utcnow() + dt.timedelta(seconds=settings.job_lease_s + 1)
    for attempt in range(1, settings.job_max_attempts + 1):
        assert runner.claim(worker.context, jid, f"dead-{attempt}")  # a worker claims it and dies
        counts = reconcile(sessions, worker, settings, now=later + dt.timedelta(seconds=attempt * 10))
        with sessions() as s:
            job = s.get(Job, jid)
        if attempt < settings.job_max_attempts:
            assert counts["requeued"] == 1 and job.status == "queued" and "lease expired" in job.error
            assert counts["dispatched"] == 1  # re-dispatched at once
        else:
            assert counts["failed"] == 1 and job.status == "failed"
            assert f"{settings.job_max_attempts} attempts" in job.error


def test_reconciler_dispatches_jobs_never_dispatched(client, keys, installation, worker, sessions, settings):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    worker.flush()
    with session_scope(sessions) as s:
        s.execute(update(Job).values(dispatched_at=None))
    assert reconcile(sessions, worker, settings)["dispatched"] == 1
    assert reconcile(sessions, worker, settings)["dispatched"] == 0  # dispatched recently: left alone
    worker.drain()
    with sessions() as s:
        assert s.get(Job, acc["job_id"]).status == "done"


def test_alarms_k_of_n_fleet_ranking_and_ack_resolve(client, keys, installation, worker, sessions):
    iid = installation["id"]  # threshold 3 N, k=2 of n=3
    healthy = client.post("/api/v1/installations", json={"name": "healthy"}, headers=keys["a_admin"]).json()
    for k in range(3):
        t = START + dt.timedelta(hours=k)
        upload(client, iid, keys["a_uploader"], trip_id=f"f{k}", start=t, seed=k, fault_height=1.25)
        upload(client, healthy["id"], keys["a_uploader"], trip_id=f"h{k}", start=t, seed=k, fault_height=None)
    assert worker.drain() == 6
    alarms = client.get("/api/v1/alarms", params={"installation_id": iid}, headers=keys["a_viewer"]).json()
    assert alarms, "a persistent deviation must raise an alarm"
    assert all(a["rule"] == "k_of_n" and a["status"] == "open" for a in alarms)
    worst = max(alarms, key=lambda a: abs(a["deviation_n"]))
    assert abs(worst["height_m"] - 1.25) <= 0.1, worst
    # a misaligned joint bends the rail over +-0.31 m (its brackets): every alarm lies within that span
    assert all(abs(a["height_m"] - 1.25) <= 0.4 for a in alarms), [a["height_m"] for a in alarms]
    assert client.get("/api/v1/alarms", params={"installation_id": healthy["id"]},
                      headers=keys["a_viewer"]).json() == []
    fleet = client.get("/api/v1/fleet", headers=keys["a_viewer"]).json()["items"]
    assert [e["installation"]["id"] for e in fleet] == [iid, healthy["id"]]
    assert fleet[0]["condition"] > fleet[1]["condition"] and fleet[0]["open_alarms"]
    assert fleet[0]["latest"][0]["trip_id"] is not None
    a = alarms[0]["id"]
    r = client.post(f"/api/v1/alarms/{a}/acknowledge", headers=keys["a_viewer"])
    assert r.status_code == 403 and "operator or admin" in r.json()["detail"]  # a read-only key cannot silence it
    r = client.post(f"/api/v1/alarms/{a}/acknowledge", headers=keys["a_operator"])
    assert r.status_code == 200 and r.json()["status"] == "acknowledged"
    assert client.post(f"/api/v1/alarms/{a}/acknowledge", headers=keys["a_operator"]).status_code == 422
    assert client.post(f"/api/v1/alarms/{a}/resolve", headers=keys["a_viewer"]).status_code == 403
    assert client.post(f"/api/v1/alarms/{a}/resolve", headers=keys["a_admin"]).json()["status"] == "resolved"
    assert client.post(f"/api/v1/alarms/{a}/resolve", headers=keys["b_admin"]).status_code == 404
    from app.services import audit
    from app.services.tenants import authenticate

    with sessions() as s:
        op, adm = (authenticate(s, keys[k]["X-API-Key"]) for k in ("a_operator", "a_admin"))
        trail = [(e.action, e.actor_key_id, e.actor_role, e.details["status"]) for e in audit.history(s, op, "alarm", a)]
    assert trail == [("acknowledge", op.key_id, "operator", "acknowledged"), ("resolve", adm.key_id, "admin", "resolved")]


def test_kpi_history_filters_and_cursor(client, keys, installation, worker):
    iid = installation["id"]
    for k in range(5):
        upload(client, iid, keys["a_uploader"], trip_id=f"t{k}", up=k % 2 == 0, seed=k,
               start=START + dt.timedelta(hours=k))
    worker.drain()
    url = f"/api/v1/installations/{iid}/kpis"
    h = keys["a_viewer"]
    items, cursor = [], None
    while True:
        r = client.get(url, params={"limit": 2, **({"cursor": cursor} if cursor else {})}, headers=h).json()
        items += r["items"]
        cursor = r["next_cursor"]
        if not cursor:
            break
    listed = client.get(f"/api/v1/installations/{iid}/trips", params={"limit": 3}, headers=h).json()
    assert len(listed["items"]) == 3 and listed["next_cursor"]
    rest = client.get(f"/api/v1/installations/{iid}/trips", params={"cursor": listed["next_cursor"]},
                      headers=h).json()
    assert [t["trip_uid"] for t in listed["items"] + rest["items"]] == [f"t{k}" for k in range(4, -1, -1)]
    starts = [i["started_at"] for i in items]
    assert len(items) == 5 and starts == sorted(starts, reverse=True)
    ups = client.get(url, params={"direction": "up"}, headers=h).json()["items"]
    assert len(ups) == 3 and {i["direction"] for i in ups} == {"up"}
    window = client.get(url, params={"since": (START + dt.timedelta(hours=1)).isoformat(),
                                     "until": (START + dt.timedelta(hours=3)).isoformat()}, headers=h).json()
    assert len(window["items"]) == 2
    fig = client.get(f"{url}/plot", headers=h).json()
    assert {t["name"] for t in fig["data"]} >= {"up: max |deviation|", "down: max |deviation|"}
    trip_id = items[0]["trip_id"]
    fig = client.get(f"/api/v1/installations/{iid}/trips/{trip_id}/plot", headers=h).json()
    assert any(t["name"].endswith("deviation") for t in fig["data"]) and "layout" in fig


def test_twin_trip_with_misaligned_joint_end_to_end(client, keys, installation, worker):
    """A trip simulated by the digital twin with a misaligned rail joint at 1.25 m, uploaded over HTTP:
    the stored deviation profile peaks at the joint."""
    from liftcore.physics import params, rails, sensors, twin
    from liftcore.trip.codecs import write_trip_bytes

    p = params.preset("test-bench")
    faults = [rails.parse_fault("joint:1.25:1.0")]
    res = twin.simulate_trip(p, 0.4, 2.1, faults=faults, rate_hz=500.0)
    log = sensors.trip_log(res, trip_id="twin-1", mode="service", faults=faults, start_time=START)
    acc = upload(client, installation["id"], keys["a_uploader"], body=write_trip_bytes(log, "parquet"))
    assert acc.status_code == 202, acc.text
    assert worker.drain() == 1
    trip = client.get(f"/api/v1/installations/{installation['id']}/trips/{acc.json()['trip_id']}",
                      headers=keys["a_viewer"]).json()
    prof, _rail = trip["profiles"]  # car height, then rail height
    dev = np.array([np.nan if x is None else x for x in prof["deviation"]])
    edges = np.array(prof["bin_edges"])
    peak = (0.5 * (edges[:-1] + edges[1:]))[np.nanargmax(np.abs(dev))]
    assert abs(peak - 1.25) <= 0.05, peak
    assert abs(trip["kpis"][0]["max_deviation_height"] - 1.25) <= 0.05


def test_commissioning_trip_stores_measured_profile(client, keys, installation, worker):
    """With commissioning sensors (rope tension, cabin acceleration) the measured friction profile
    (tension minus inertia and weight) is stored next to the estimated and twin ones."""
    from liftcore.physics import params, rails, sensors, twin
    from liftcore.trip.codecs import write_trip_bytes

    faults = [rails.parse_fault("joint:1.25:1.0")]
    res = twin.simulate_trip(params.preset("test-bench"), 2.1, 0.4, load_kg=10.0, faults=faults, rate_hz=500.0)
    log = sensors.trip_log(res, trip_id="comm-1", mode="commissioning", faults=faults, start_time=START)
    acc = upload(client, installation["id"], keys["a_uploader"], body=write_trip_bytes(log, "parquet")).json()
    worker.drain()
    trip = client.get(f"/api/v1/installations/{installation['id']}/trips/{acc['trip_id']}",
                      headers=keys["a_viewer"]).json()
    prof, _rail = trip["profiles"]  # car height, then rail height
    assert prof["direction"] == "down"
    meas = np.array([np.nan if x is None else x for x in prof["measured"]])
    # against the ground truth binned the same way (independent of which analysis produced the estimate)
    from liftcore.monitoring import binning

    z, v = np.asarray(log["true_z_cabin"]), np.asarray(log["true_v_cabin"])
    truth, _ = binning.binned_mean(z, log["true_f_fric_cabin"], prof["bin_edges"], binning.direction_masks(v)["down"])
    ok = np.isfinite(meas) & np.isfinite(truth)
    assert ok.sum() > 20
    assert np.max(np.abs(meas[ok] - truth[ok])) < 2.0  # sensor noise only
    assert trip["kpis"][0]["mean_f_measured"] is not None


def test_hung_job_stops_renewing_its_lease(client, keys, installation, worker, sessions, settings):
    """A job over job_timeout_s lets its lease lapse (the reconciler re-dispatches it) and its late
    results are discarded: the row is no longer held by that worker."""
    import time as _time

    ctx = worker.context
    ctx.settings = settings.model_copy(update={"job_timeout_s": 0.3, "job_lease_s": 0.6})
    real = ctx.analysis

    def hangs(log, cfg):
        _time.sleep(1.5)
        return real(log, cfg)

    ctx.analysis = hangs
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    worker.flush()
    assert runner.run_job(ctx, acc["job_id"]) == "lost"
    with sessions() as s:
        job = s.get(Job, acc["job_id"])
    assert job.status == "running" and job.lease_until < utcnow()  # lapsed: reconcilable
    assert _counts(sessions, acc["trip_id"]) == (0, 0)
    assert reconcile(sessions, worker, ctx.settings)["requeued"] == 1


def test_sweep_quarantines_only_old_files_no_trip_refers_to(client, keys, installation, sessions, settings):
    """A crash between placing an upload's file and committing its rows leaves an orphan (so does a
    database restored from a backup older than the file): the sweep moves it to the quarantine
    folder (and removes stale upload temp files) once older than orphan_age_s, never a committed
    trip's file and never a file young enough to belong to an upload in flight."""
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    with sessions() as s:
        kept = settings.data_dir / s.get(Trip, acc["trip_id"]).storage_path
    orphan = kept.with_name("0" * 64 + "-abcdef.parquet")
    young = kept.with_name("1" * 64 + "-abcdef.parquet")
    sha = kept.name.split("-")[0]
    copy = kept.with_name(f"{sha}-fedcba.parquet")  # a re-sent upload's first copy: the same bytes
    impostor = kept.with_name(f"{sha}-012345.parquet")  # named like it, other bytes: not a copy
    settings.tmp_dir.mkdir(parents=True, exist_ok=True)
    part = settings.tmp_dir / "upload-x.part"
    for f in (orphan, young, part, impostor):
        f.write_bytes(b"left behind")
    copy.write_bytes(kept.read_bytes())
    old = time.time() - settings.orphan_age_s - 60
    for f in (kept, orphan, part, copy, impostor):
        os.utime(f, (old, old))
    assert sweep_orphan_files(sessions, settings) == {"quarantined": 2, "duplicates": 1, "temp": 1}
    assert kept.exists() and young.exists()
    assert not orphan.exists() and not part.exists() and not copy.exists() and not impostor.exists()
    moved = settings.quarantine_dir / orphan.relative_to(settings.trips_dir)
    assert moved.read_bytes() == b"left behind"  # kept, same tenant/installation path
    assert sweep_orphan_files(sessions, settings) == {"quarantined": 0, "duplicates": 0, "temp": 0}  # idempotent
    assert client.get(f"/api/v1/installations/{installation['id']}/trips/{acc['trip_id']}",
                      headers=keys["a_admin"]).status_code == 200
