"""Each installation's own twin through the API: calibration jobs, versions, activation, roll-back,
reanalysis, what-if and the calibration events of the KPI history.

Known answers: synthetic commissioning round trips (empty and rated load) of a drawn test-bench
lift whose true mu_eq differs on every segment and rail (tests.liftcore.test_calibration); the
version the calibration job makes must hold each segment's mu_eq within 5 % of the truth (the mean
of its two rails, which is what centred loads identify).
"""

from __future__ import annotations

import functools

from sqlalchemy import select

from app.models import TripKpi, TripProfile
from liftcore.physics import twin as _twin
from liftcore.trip.codecs import write_trip_bytes
from liftcore.trip.triplog import TripLog
from tests.app.factories import CTYPE, upload
from tests.liftcore.test_calibration import commissioning, drawn_installation


@functools.lru_cache(maxsize=None)
def _lift():
    return drawn_installation("test-bench", 4)


@functools.lru_cache(maxsize=None)
def _commissioning_bytes(kind: str) -> tuple[bytes, ...]:
    """Two commissioning trips: round trips at 0 and rated load, or (``one-way``) rides up only."""
    model, real, mismatch, rails = _lift()
    if kind == "round":
        logs = commissioning(real, rails, mismatch, [0.0, model.motion.rated_load])
    else:
        lo, hi = model.motion.lowest, model.motion.highest
        logs = commissioning(real, rails, mismatch, [0.0, model.motion.rated_load],
                             w_ref=_twin.speed_reference(real, lo, hi, 1000.0), start_height=lo)
    return tuple(write_trip_bytes(log, "parquet") for log in logs)


@functools.lru_cache(maxsize=None)
def _service_bytes(up: bool) -> bytes:
    """A healthy service ride of the drawn lift (its sensors' errors, its own mu_eq), half rated load;
    the ride down does not log its load."""
    from liftcore.physics import sensors

    model, real, mismatch, rails = _lift()
    m = model.motion
    h0, h1 = (m.lowest, m.highest) if up else (m.highest, m.lowest)
    res = _twin.simulate_trip(real, h0, h1, load_kg=0.5 * m.rated_load, rate_hz=500.0, rails=rails)
    log = mismatch.apply_to_log(sensors.trip_log(res, trip_id=f"drawn-{'up' if up else 'down'}", mode="service",
                                                 seed=int(up)))
    if not up:
        log = TripLog(log.meta.model_copy(update={"load_kg": None}), dict(log.columns))
    return write_trip_bytes(log, "parquet")


def _profile_meta(sessions, trip_id: int) -> dict:
    with sessions() as s:
        return s.scalars(select(TripProfile.meta).where(TripProfile.trip_id == trip_id,
                                                        TripProfile.height_basis == "car")).first()


def _rms_deviation(client, headers, base: str, trip_ids) -> dict[int, float]:
    items = client.get(f"{base}/kpis", headers=headers, params={"limit": 1000}).json()["items"]
    return {k["trip_id"]: k["rms_deviation"] for k in items if k["trip_id"] in trip_ids}


def _upload_commissioning(client, iid, headers, kind: str, prefix: str) -> list[int]:
    ids = []
    for k, body in enumerate(_commissioning_bytes(kind)):
        r = client.post(f"/api/v1/installations/{iid}/trips", content=body, params={"trip_id": f"{prefix}{k}"},
                        headers={**headers, "Content-Type": CTYPE["parquet"]})
        assert r.status_code == 202, r.text
        acc = r.json()
        assert acc["commissioning"] is True
        assert acc["calibration_url"] == f"/api/v1/installations/{iid}/calibrations"
        ids.append(acc["trip_id"])
    return ids


def _kpi_versions(sessions, trip_id: int) -> set:
    with sessions() as s:
        kpis = set(s.scalars(select(TripKpi.twin_version_id).where(TripKpi.trip_id == trip_id)))
        profiles = set(s.scalars(select(TripProfile.twin_version_id).where(TripProfile.trip_id == trip_id)))
    assert kpis == profiles
    return kpis


def test_calibrate_activate_roll_back_and_reanalyse(client, keys, installation, worker, sessions):
    iid, admin = installation["id"], keys["a_admin"]
    base = f"/api/v1/installations/{iid}"
    v1 = client.get(f"{base}/twins", headers=keys["a_viewer"]).json()
    assert v1["active_version"] == 1 and [v["source"] for v in v1["items"]] == ["preset"]

    # a service trip cannot calibrate: 422 naming the channels it lacks
    service = upload(client, iid, keys["a_uploader"], trip_id="s0").json()
    assert service["commissioning"] is False and service["calibration_url"] is None
    r = client.post(f"{base}/calibrations", json={"trip_ids": [service["trip_id"]]}, headers=admin)
    assert r.status_code == 422
    assert "f_rope_cabin" in r.json()["detail"] and "a_cabin" in r.json()["detail"], r.text

    trips = _upload_commissioning(client, iid, keys["a_uploader"], "round", "c")
    r = client.post(f"{base}/calibrations", json={"trip_ids": trips}, headers=keys["a_viewer"])
    assert r.status_code == 403
    r = client.post(f"{base}/calibrations", json={"trip_ids": trips}, headers=admin)
    assert r.status_code == 202, r.text
    cid = r.json()["id"]
    assert r.json()["job"]["kind"] == "calibration" and r.json()["twin_version"] is None
    worker.drain()
    cal = client.get(f"{base}/calibrations/{cid}", headers=keys["a_viewer"]).json()
    assert cal["job"]["status"] == "done", cal
    made = cal["twin_version"]
    assert (made["version"], made["source"], made["activatable"], made["active"]) == (2, "calibration", True, False)
    assert made["source_trip_ids"] == trips and made["refusal"] == []
    assert made["created_by_key_id"] and made["created_by_key_id"] in admin["X-API-Key"]

    # the fit: every segment's mu_eq within 5 % of the drawn lift's
    _, _, _, rails = _lift()
    v2 = client.get(f"{base}/twins/2", headers=keys["a_viewer"]).json()
    assert v2["calibration"]["verdict"]["activate"] is True
    for j, mu in enumerate(v2["mu"]["cabin-left"]):
        truth = 0.5 * (rails.segment_mu("cabin-left")[j] + rails.segment_mu("cabin-right")[j])
        assert abs(mu / truth - 1) < 0.05, (j, mu, truth)
    assert v2["overrides"]  # the drive's calibration (torque scale, losses) is part of the version

    # activation: admin only; other tenants do not see the installation
    assert client.post(f"{base}/twins/2/activate", headers=keys["a_viewer"]).status_code == 403
    assert client.post(f"{base}/twins/2/activate", headers=keys["a_operator"]).status_code == 403
    assert client.post(f"{base}/twins/2/activate", headers=keys["b_admin"]).status_code == 404
    assert client.get(f"{base}/calibrations/{cid}", headers=keys["b_admin"]).status_code == 404
    r = client.post(f"{base}/twins/2/activate", headers=admin)
    assert r.status_code == 200 and r.json()["active"] is True
    assert client.get(base, headers=keys["a_viewer"]).json()["twin_version"] == "2"
    v2_id = r.json()["id"]
    v1_id = v1["items"][0]["id"]

    # new trips are analysed against version 2; the earlier ones stay on version 1
    after = upload(client, iid, keys["a_uploader"], trip_id="s1").json()
    drawn = [client.post(f"{base}/trips", content=_service_bytes(up), headers={**keys["a_uploader"],
                         "Content-Type": CTYPE["parquet"]}).json()["trip_id"] for up in (True, False)]
    worker.drain()
    assert _kpi_versions(sessions, after["trip_id"]) == {v2_id}
    # the drawn lift's healthy rides against its own twin: the deviation is what the model leaves (< 1 N)
    calibrated = _rms_deviation(client, keys["a_viewer"], base, drawn)
    assert len(calibrated) == 2 and max(calibrated.values()) < 1.0, calibrated
    # as with `liftmon estimate --twin`: the magnet's flux from each trip's back-EMF, and the ride
    # without a load gets it from the holding torque (10 kg, half the bench's rated load)
    up_meta, down_meta = (_profile_meta(sessions, t) for t in drawn)
    assert up_meta["twin_version"] == 2 and abs(up_meta["flux_ratio"] - 1) < 0.01 and "load_estimate" not in up_meta
    assert abs(down_meta["load_estimate"]["value"] - 10.0) < 0.1, down_meta["load_estimate"]
    assert _kpi_versions(sessions, service["trip_id"]) == {v1_id}
    kpis = client.get(f"{base}/kpis", headers=keys["a_viewer"]).json()
    assert {k["twin_version_id"] for k in kpis["items"] if k["trip_id"] == after["trip_id"]} == {v2_id}
    assert [(e["kind"], e["version"]) for e in kpis["twin_events"]] == [("created", 1), ("created", 2),
                                                                        ("activated", 2)]

    # roll back: version 1 again (audited); nothing older to roll back to after that
    r = client.post(f"{base}/twins/rollback", headers=admin)
    assert r.status_code == 200 and r.json()["version"] == 1
    listed = client.get(f"{base}/twins", headers=keys["a_viewer"]).json()
    assert listed["active_version"] == 1
    assert next(v for v in listed["items"] if v["version"] == 2)["rolled_back_at"] is not None
    assert client.post(f"{base}/twins/rollback", headers=admin).status_code == 409
    events = client.get(f"{base}/kpis", headers=keys["a_viewer"]).json()["twin_events"]
    assert [e["kind"] for e in events if e["version"] == 2] == ["created", "activated"]
    assert events[-1]["kind"] == "rolled_back" and events[-1]["version"] == 1
    # the installation page shows the active version and marks the events on the KPI history
    assert client.post("/login", data={"key": keys["a_viewer"]["X-API-Key"]}, follow_redirects=False).status_code == 303
    page = client.get(f"/installations/{iid}").text
    assert "Active twin: version 1 (preset" in page and "v2 activated" in page and "rolled back to v1" in page
    assert "calibration events" in page and "twin v2 activated" in page  # the plot's marker trace
    client.cookies.clear()

    # the same rides against the preset (version 1): its own mu_eq and drive show as deviation
    r = client.post(f"{base}/reanalyses", json={"version": 1, "trip_ids": drawn}, headers=admin)
    assert r.status_code == 202 and r.json()["total"] == 2, r.text
    worker.drain()
    preset = _rms_deviation(client, keys["a_viewer"], base, drawn)
    # (a ride of unknown load has its load level taken out, and with it the preset's uniform part: what
    # stays is the shape of the preset's mismatch along the rail, still ten times the calibrated one)
    assert all(preset[t] > 10 * calibrated[t] and preset[t] > 1.0 for t in drawn), (preset, calibrated)

    # reanalysis of every stored trip against version 2, with its progress
    r = client.post(f"{base}/reanalyses", json={"version": 2}, headers=keys["a_viewer"])
    assert r.status_code == 403
    r = client.post(f"{base}/reanalyses", json={"version": 2}, headers=admin)
    assert r.status_code == 202, r.text
    rid, total = r.json()["id"], r.json()["total"]
    assert total == 6 and r.json()["done"] == 0
    worker.drain()
    done = client.get(f"{base}/reanalyses/{rid}", headers=keys["a_viewer"]).json()
    assert (done["job"]["status"], done["done"], done["failed"]) == ("done", total, {}), done
    for t in (service["trip_id"], after["trip_id"], *trips, *drawn):
        assert _kpi_versions(sessions, t) == {v2_id}
    assert _rms_deviation(client, keys["a_viewer"], base, drawn) == calibrated  # the same rows again
    assert client.get(f"{base}/reanalyses/{rid}", headers=keys["b_admin"]).status_code == 404


def test_an_ill_conditioned_calibration_is_refused_activation(client, keys, installation, worker):
    iid, admin = installation["id"], keys["a_admin"]
    base = f"/api/v1/installations/{iid}"
    trips = _upload_commissioning(client, iid, keys["a_uploader"], "one-way", "u")
    cid = client.post(f"{base}/calibrations", json={"trip_ids": trips}, headers=admin).json()["id"]
    worker.drain()
    made = client.get(f"{base}/calibrations/{cid}", headers=keys["a_viewer"]).json()["twin_version"]
    assert made["activatable"] is False
    assert any("one direction only" in reason for reason in made["refusal"]), made
    r = client.post(f"{base}/twins/{made['version']}/activate", headers=admin)
    assert r.status_code == 409 and "one direction only" in r.json()["detail"]
    assert client.get(base, headers=admin).json()["twin_version"] == "1"


def test_commissioning_uploads_start_a_calibration_per_the_installation_setting(client, keys, worker):
    r = client.post("/api/v1/installations", json={"name": "auto", "calibration": {"auto": True, "min_trips": 2}},
                    headers=keys["a_admin"])
    assert r.status_code == 201 and r.json()["calibration"] == {"auto": True, "min_trips": 2}
    iid = r.json()["id"]
    started = []
    for k, body in enumerate(_commissioning_bytes("round")):
        acc = client.post(f"/api/v1/installations/{iid}/trips", content=body, params={"trip_id": f"a{k}"},
                          headers={**keys["a_uploader"], "Content-Type": CTYPE["parquet"]}).json()
        started.append(acc["calibration_job_id"])
    assert started[0] is None and started[1] is not None  # the second commissioning trip completes the pair
    worker.drain()
    (cal,) = client.get(f"/api/v1/installations/{iid}/calibrations", headers=keys["a_viewer"]).json()["items"]
    assert cal["id"] == started[1] and cal["job"]["status"] == "done"
    assert cal["twin_version"]["activatable"] and not cal["twin_version"]["active"]  # an admin activates it
    assert cal["twin_version"]["created_by_key_id"] is None  # made by the installation's setting


def test_a_twin_file_calibrated_offline_becomes_a_version(client, keys, installation):
    from liftcore.calibration.twin_file import Twin

    base = f"/api/v1/installations/{installation['id']}"
    mu = {rail: [0.21, 0.22, 0.23, 0.24] for rail in ("cabin-left", "cabin-right", "cw-left", "cw-right")}
    twin = Twin("test-bench", {"motor": {"flux_linkage": 0.5}}, mu).to_dict()
    assert client.post(f"{base}/twins", json=twin, headers=keys["a_viewer"]).status_code == 403
    r = client.post(f"{base}/twins", json={**twin, "preset": "mid-rise", "mu": {}}, headers=keys["a_admin"])
    assert r.status_code == 422 and "of preset 'mid-rise'" in r.json()["detail"]
    r = client.post(f"{base}/twins", json={"format": "something else"}, headers=keys["a_admin"])
    assert r.status_code == 422 and "not a liftmon twin file" in r.json()["detail"]
    r = client.post(f"{base}/twins", json=twin, headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    v = r.json()
    assert (v["version"], v["source"], v["activatable"], v["active"]) == (2, "file", True, False)
    assert v["mu"] == mu and v["overrides"] == {"motor": {"flux_linkage": 0.5}}
    refused = {**twin, "calibration": {"verdict": {"activate": False, "reasons": ["loads all alike: 10..10 kg"]}}}
    v3 = client.post(f"{base}/twins", json=refused, headers=keys["a_admin"]).json()
    assert v3["activatable"] is False and v3["refusal"] == ["loads all alike: 10..10 kg"]
    r = client.post(f"{base}/twins/3/activate", headers=keys["a_admin"])
    assert r.status_code == 409 and "loads all alike" in r.json()["detail"]
    assert client.post(f"{base}/twins/2/activate", headers=keys["a_admin"]).json()["active"] is True


def test_whatif_predicts_a_segments_new_mu_beside_the_current_estimate(client, keys, installation, worker):
    base = f"/api/v1/installations/{installation['id']}"
    upload(client, installation["id"], keys["a_uploader"], trip_id="w0")
    worker.drain()
    r = client.post(f"{base}/whatif", json={"actions": ["mu:cabin-left:0:0.3"]}, headers=keys["a_viewer"])
    assert r.status_code == 200, r.text
    out = r.json()
    up = out["prediction"]["directions"]["up"]
    # the bottom segment (0.35..0.975 m on the bench) of one rail from 0.2 to 0.3: more friction there
    # (negative along z going up), none above the segment and the shoes' reach
    assert out["version"] == 1 and up["max_change_N"] < -3 and up["max_change_height_m"] < 0.975
    assert all(abs(c) < 1e-6 for c in up["change_N"][-5:])
    assert out["current"]["up"]["trip_id"] and len(out["current"]["up"]["estimated_N"]) > 0
    r = client.post(f"{base}/whatif", json={"actions": ["realign:1.25"]}, headers=keys["a_viewer"])
    assert r.status_code == 422 and "no misaligned joint near 1.25 m" in r.json()["detail"]
    r = client.post(f"{base}/whatif", json={"actions": ["grease:everything"]}, headers=keys["a_viewer"])
    assert r.status_code == 422 and r.json()["problems"][0]["channel"] == "actions"


def test_a_reanalysis_interrupted_mid_trip_leaves_each_trip_old_or_new(client, keys, installation, worker, sessions,
                                                                       monkeypatch):
    """The second trip's transaction fails after its rows were written: it keeps its old rows whole,
    the first keeps its new ones, and the retried job resumes with the second."""
    from sqlalchemy.exc import OperationalError

    from app.jobs import runner  # the reanalysis stores each trip through it
    from app.jobs import twin_jobs as reanalysis_module

    base = f"/api/v1/installations/{installation['id']}"
    ids = [upload(client, installation["id"], keys["a_uploader"], trip_id=f"r{k}", seed=k).json()["trip_id"]
           for k in range(2)]
    worker.drain()
    v2 = client.post(f"{base}/twins", json={"format": "liftmon-twin", "version": 1, "preset": "test-bench",
                                            "mu": {"cabin-left": [0.25] * 4, "cabin-right": [0.25] * 4}},
                     headers=keys["a_admin"]).json()
    v1_id = client.get(f"{base}/twins/1", headers=keys["a_viewer"]).json()["id"]
    with sessions() as s:
        old = {t: sorted(s.scalars(select(TripKpi.id).where(TripKpi.trip_id == t))) for t in ids}
    real_store = reanalysis_module.store_results
    calls = []

    def store_then_fail(s, trip, *a, **kw):
        real_store(s, trip, *a, **kw)
        calls.append(trip.id)
        if len(calls) == 2:
            s.flush()  # the new rows are written in the transaction ...
            raise OperationalError("INSERT", {}, Exception("disk I/O error"))  # ... which then fails

    monkeypatch.setattr(reanalysis_module, "store_results", store_then_fail)
    rid = client.post(f"{base}/reanalyses", json={"version": 2}, headers=keys["a_admin"]).json()["id"]
    worker.drain()
    mid = client.get(f"{base}/reanalyses/{rid}", headers=keys["a_viewer"]).json()
    assert (mid["job"]["status"], mid["done"]) == ("queued", 1)  # a transient error: retried later
    assert _kpi_versions(sessions, ids[0]) == {v2["id"]} and _kpi_versions(sessions, ids[1]) == {v1_id}
    with sessions() as s:
        assert sorted(s.scalars(select(TripKpi.id).where(TripKpi.trip_id == ids[1]))) == old[ids[1]]
    monkeypatch.setattr(reanalysis_module, "store_results", real_store)
    with sessions() as s:  # the back-off is over, and the reconciler has dispatched it again
        from app.models import Job, utcnow

        job = s.get(Job, rid)
        job.not_before, job.dispatched_at = None, utcnow()
        s.commit()
    runner.run_job(worker.context, rid)
    done = client.get(f"{base}/reanalyses/{rid}", headers=keys["a_viewer"]).json()
    assert (done["job"]["status"], done["done"], done["total"]) == ("done", 2, 2)
    assert _kpi_versions(sessions, ids[0]) == _kpi_versions(sessions, ids[1]) == {v2["id"]}


def test_activating_or_rolling_back_a_version_starts_a_fresh_baseline(client, keys, installation, worker):
    # the deviation is measured against the twin: a baseline learnt under one version would judge
    # the next version's trips by the wrong normal, so a version change forgets it
    from liftcore.calibration.twin_file import nominal_twin

    iid, admin = installation["id"], keys["a_admin"]
    base = f"/api/v1/installations/{iid}"
    for k in range(2):
        assert upload(client, iid, keys["a_uploader"], trip_id=f"b{k}").status_code == 202
    worker.drain()

    def learnt() -> list:
        return client.get(f"{base}/baseline", headers=keys["a_viewer"]).json()["directions"]

    assert learnt() and all(d["trips"] >= 1 for d in learnt())
    r = client.post(f"{base}/twins", json=nominal_twin("test-bench").to_dict(), headers=admin)
    assert r.status_code == 201, r.text
    assert learnt(), "loading a version without activating it keeps the baseline"
    assert client.post(f"{base}/twins/{r.json()['version']}/activate", headers=admin).status_code == 200
    assert learnt() == []
    assert client.get(f"{base}/baseline", headers=keys["a_viewer"]).json()["learning"] is True
    assert upload(client, iid, keys["a_uploader"], trip_id="b2").status_code == 202
    worker.drain()
    assert [d["trips"] for d in learnt()] and all(d["trips"] == 1 for d in learnt())
    assert client.post(f"{base}/twins/rollback", headers=admin).status_code == 200
    assert learnt() == []


def test_a_calibrations_commissioning_trips_leave_the_baseline_whatever_its_verdict(client, keys, installation,
                                                                                     worker):
    # commissioning trips carry test weights, known exactly, and their load level is kept, while a
    # service trip's is taken out: learnt together they gave a drawn bench lift whose calibration
    # was refused three alarms right after learning. A service trip uploaded before stays learnt.
    iid, admin = installation["id"], keys["a_admin"]
    base = f"/api/v1/installations/{iid}"
    assert upload(client, iid, keys["a_uploader"], trip_id="s0").status_code == 202
    trips = _upload_commissioning(client, iid, keys["a_uploader"], "one-way", "u")
    worker.drain()

    def trips_learnt() -> dict:
        return {d["direction"]: d["trips"] for d in
                client.get(f"{base}/baseline", headers=keys["a_viewer"]).json()["directions"]}

    assert sum(trips_learnt().values()) == 1 + len(trips)
    cid = client.post(f"{base}/calibrations", json={"trip_ids": trips}, headers=admin).json()["id"]
    worker.drain()
    made = client.get(f"{base}/calibrations/{cid}", headers=keys["a_viewer"]).json()["twin_version"]
    assert made["activatable"] is False
    assert trips_learnt() == {"up": 1}  # the service trip (up) alone
