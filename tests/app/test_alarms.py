"""One defect, one alarm: through the trip job and the alarm service, and for alarms stored before
(migration 0002). Trips are the twin's, with misaligned joints of known height and size."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
import sqlalchemy as sa
from alembic import command

from app.core.db import alembic_config
from app.jobs import runner
from tests.app.factories import START, upload


def _alarms(client, keys, iid, status=None):
    params = {"installation_id": iid, **({"status": status} if status else {})}
    return client.get("/api/v1/alarms", params=params, headers=keys["a_viewer"]).json()


def _faulty_round_trips(client, keys, iid, worker, n: int = 3) -> None:
    """``n`` up and down trips with a 1 mm joint at 1.25 m, analysed."""
    for k in range(n):
        for up in (True, False):
            upload(client, iid, keys["a_uploader"], trip_id=f"{'u' if up else 'd'}{k}", up=up, seed=k,
                   start=START + dt.timedelta(hours=k, minutes=30 * (not up)), fault_height=1.25)
    assert worker.drain() == 2 * n


def test_one_alarm_per_defect_up_and_down_merged(client, keys, installation, worker):
    """A 1 mm joint at 1.25 m, up and down trips (10 kg): one alarm, for both directions, at the joint,
    naming its height, joint, size in N and misalignment in mm. Later trips update it, never add one."""
    iid = installation["id"]  # threshold 3 N, k=2 of n=3
    _faulty_round_trips(client, keys, iid, worker)
    (alarm,) = _alarms(client, keys, iid)
    assert alarm["direction"] == "both" and alarm["height_basis"] == "rail" and alarm["rule"] == "k_of_n"
    assert abs(alarm["height_m"] - 1.25) <= 0.10 and alarm["joint_m"] == 1.25
    assert alarm["misalignment_mm"] == pytest.approx(1.0, rel=0.3) and alarm["misalignment_sd_mm"] < 0.3
    assert alarm["deviation_n"] > 10  # more friction: the rail stands in
    msg = alarm["message"]
    assert f"{alarm['height_m']:.2f} m" in msg and "joint at 1.25 m" in msg
    assert f"{alarm['deviation_n']:+.1f} N" in msg and f"{alarm['misalignment_mm']:.2f}" in msg and "mm" in msg
    # a fourth trip: the same alarm, updated
    upload(client, iid, keys["a_uploader"], trip_id="u3", up=True, seed=7, start=START + dt.timedelta(hours=5),
           fault_height=1.25)
    worker.drain()
    (again,) = _alarms(client, keys, iid)
    assert again["id"] == alarm["id"] and abs(again["height_m"] - 1.25) <= 0.10
    # the trip's rail profile carries its own defect
    trip = client.get(f"/api/v1/installations/{iid}/trips", headers=keys["a_viewer"]).json()["items"][0]
    profiles = client.get(f"/api/v1/installations/{iid}/trips/{trip['id']}", headers=keys["a_viewer"]).json()["profiles"]
    assert [(p["direction"], p["height_basis"]) for p in profiles] == [("up", "car"), ("up", "rail")]
    (defect,) = profiles[1]["defects"]
    assert abs(defect["height"] - 1.25) <= 0.10 and defect["directions"] == ["up"]
    fig = client.get(f"/api/v1/installations/{iid}/trips/{trip['id']}/plot", headers=keys["a_viewer"]).json()
    assert any(t.get("name") == "up: defects" for t in fig["data"])


def _two_joint_trip(trip_id: str, seed: int, up: bool):
    from liftcore.physics import params, rails, sensors, twin
    from liftcore.trip.codecs import write_trip_bytes

    p = params.preset("test-bench")
    faults = [rails.JointMisalignment(0.625, 2.0, "cabin-left"), rails.JointMisalignment(1.875, 1.2, "cabin-left")]
    h0, h1 = (0.4, 2.1) if up else (2.1, 0.4)
    res = twin.simulate_trip(p, h0, h1, load_kg=5.0, faults=faults, rate_hz=500.0)
    log = sensors.trip_log(res, trip_id=trip_id, mode="service", seed=seed, faults=faults,
                           start_time=START + dt.timedelta(hours=seed))
    return write_trip_bytes(log, "parquet")


def test_two_misaligned_joints_on_one_rail_two_alarms(client, keys, installation, worker):
    iid = installation["id"]
    for k, up in enumerate((True, False, True, False)):  # k=2 of n=3: two trips each way
        acc = upload(client, iid, keys["a_uploader"], body=_two_joint_trip(f"two-{k}", k, up))
        assert acc.status_code == 202, acc.text
    assert worker.drain() == 4
    alarms = sorted(_alarms(client, keys, iid), key=lambda a: a["height_m"])
    assert [a["joint_m"] for a in alarms] == [0.625, 1.875], [a["message"] for a in alarms]
    for a, mm in zip(alarms, (2.0, 1.2)):
        assert abs(a["height_m"] - a["joint_m"]) <= 0.10
        assert a["misalignment_mm"] == pytest.approx(mm, rel=0.3)
        assert a["direction"] == "both"


def _bell(h, centre, half_width):
    u = (np.asarray(h, float) - centre) / half_width
    return np.where(np.abs(u) < 1, np.cos(0.5 * np.pi * u) ** 2, 0.0)


def test_migration_maps_stored_profiles_and_merges_bin_alarms_then_the_service_takes_over(db_url):
    """Data stored by revision 0001 (car-height profiles, one alarm per bin) upgraded: each profile
    gets its rail-height row with the defect at the joint, the contiguous bin alarms become one, and
    the next evaluation moves that alarm onto the rail defect instead of raising a second one."""
    from sqlalchemy.orm import Session

    from app.models import Alarm, Installation
    from app.services import alarms as alarm_service
    from liftcore.monitoring import binning

    cfg = alembic_config(db_url)
    command.downgrade(cfg, "0001")
    engine = sa.create_engine(db_url)
    md = sa.MetaData()
    md.reflect(engine)
    t = md.tables
    now = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    edges = binning.height_bins(0.35, 2.15, 0.05)
    zc = binning.bin_centres(edges)
    # an up trip's deviation: a 1 mm joint at 1.25 m seen by both shoe levels (+-0.12 m), 20 N each
    dev = -20.0 * (_bell(zc + 0.12, 1.25, 0.3125) + _bell(zc - 0.12, 1.25, 0.3125))
    with engine.begin() as c:
        c.execute(t["tenants"].insert().values(id=1, name="A", created_at=now))
        c.execute(t["installations"].insert().values(
            id=1, tenant_id=1, name="bench", preset="test-bench", overrides={}, twin_version="1", estimator={},
            alarm_config={"threshold_n": 3.0, "k": 1, "n": 1},
            bins={"z_min": 0.35, "z_max": 2.15, "width_m": 0.05}, created_at=now, updated_at=now))
        c.execute(t["trips"].insert().values(
            id=1, tenant_id=1, installation_id=1, trip_uid="old", started_at=now, load_kg=10.0, mode="service",
            fmt="parquet", sha256="0" * 64, size_bytes=1, storage_path="x", n_samples=1, duration_s=1.0,
            meta={}, created_at=now))
        c.execute(t["trip_profiles"].insert().values(
            tenant_id=1, installation_id=1, trip_id=1, direction="up", started_at=now, bin_edges=edges.tolist(),
            counts=[100] * zc.size, estimated=(dev - 24).tolist(), twin=[-24.0] * zc.size, deviation=dev.tolist(),
            measured=None, meta={}))
        hot = np.flatnonzero(np.abs(dev) > 3.0)
        assert np.all(np.diff(hot) == 1) and hot.size > 5  # one contiguous run of bins
        for i in hot:
            c.execute(t["alarms"].insert().values(
                tenant_id=1, installation_id=1, direction="up", rule="k_of_n", bin_index=int(i),
                height_m=float(zc[i]), height_lo_m=float(edges[i]), height_hi_m=float(edges[i + 1]),
                deviation_n=float(dev[i]), status="open", message=f"bin {i}", raised_by_trip_id=1,
                last_trip_id=1, raised_at=now))
        c.execute(t["alarms"].insert().values(  # resolved history stays as it was
            tenant_id=1, installation_id=1, direction="down", rule="k_of_n", bin_index=3, height_m=0.525,
            height_lo_m=0.5, height_hi_m=0.55, deviation_n=5.0, status="resolved", message="old",
            raised_at=now))
    engine.dispose()
    command.upgrade(cfg, "head")

    engine = sa.create_engine(db_url)
    with Session(engine) as s:  # what `liftmon migrate` runs after the migrations (they import no live code)
        assert alarm_service.map_unmapped_profiles(s) == 1 and alarm_service.map_unmapped_profiles(s) == 0
        s.commit()
        rows = s.execute(sa.text("SELECT height_basis, defects, bin_edges FROM trip_profiles ORDER BY id")).all()
        assert [r[0] for r in rows] == ["car", "rail"]
        defects = rows[1][1] if isinstance(rows[1][1], list) else __import__("json").loads(rows[1][1])
        (defect,) = defects
        assert abs(defect["height"] - 1.25) <= 0.05 and defect["joint"] == 1.25
        assert defect["misalignment_mm"] is None and "re-run" in defect["fit_note"]
        active = list(s.scalars(sa.select(Alarm).where(Alarm.status == "open")))
        assert len(active) == 1 and active[0].height_basis == "car"
        assert active[0].height_lo_m == pytest.approx(edges[hot[0]]) and active[0].height_hi_m == pytest.approx(edges[hot[-1] + 1])
        assert abs(active[0].deviation_n) == pytest.approx(np.max(np.abs(dev)))
        assert s.scalar(sa.select(sa.func.count()).select_from(Alarm).where(Alarm.status == "resolved")) == 1
        migrated_id = active[0].id
        inst = s.get(Installation, 1)
        (raised,) = alarm_service.evaluate(s, inst, 1)
        s.commit()
        assert raised.id == migrated_id and raised.height_basis == "rail"
        assert abs(raised.height_m - 1.25) <= 0.05 and raised.joint_m == 1.25 and raised.direction == "up"
    engine.dispose()


def _mid_rise_trip(trip_id: str, seed: int, up: bool, load: float):
    from liftcore.physics import params, rails, sensors, twin
    from liftcore.trip.codecs import write_trip_bytes

    p = params.preset("mid-rise")
    faults = [rails.JointMisalignment(15.0, 2.0, "cabin-right")]
    h0, h1 = (3.0, 19.0) if up else (19.0, 3.0)
    res = twin.simulate_trip(p, h0, h1, load_kg=load, faults=faults, rate_hz=200.0)
    log = sensors.trip_log(res, trip_id=trip_id, mode="service", seed=seed, faults=faults,
                           start_time=START + dt.timedelta(hours=seed))
    return write_trip_bytes(log, "parquet")


def test_mid_rise_one_alarm_at_the_joint_not_two_at_the_shoes(client, keys, settings, app):
    """Mid-rise (shoe levels 2.8 m apart): a 2 mm joint at 15 m is two humps on car height, 13.6 m and
    16.4 m; through the service it is one alarm at 15 m for both directions. The estimator is replaced
    by the true friction here (tests/app/true_friction_analysis.py): the location is checked on its own."""
    inst = client.post("/api/v1/installations", json={"name": "mr", "preset": "mid-rise",
                                                      "alarms": {"mode": "absolute", "threshold_n": 10.0, "k": 2, "n": 3}},
                       headers=keys["a_admin"]).json()
    queue = app.state.liftmon.queue
    queue.context = runner.JobContext.create(settings.model_copy(
        update={"analysis": "tests.app.true_friction_analysis:analyse_trip"}))
    try:
        for k, (up, load) in enumerate(((True, 100.0), (False, 450.0), (True, 0.0), (False, 630.0))):
            acc = upload(client, inst["id"], keys["a_uploader"], body=_mid_rise_trip(f"mr-{k}", k, up, load))
            assert acc.status_code == 202, acc.text
        assert queue.drain() == 4
    finally:
        queue.context.engine.dispose()
    (alarm,) = _alarms(client, keys, inst["id"])
    assert alarm["direction"] == "both" and alarm["joint_m"] == 15.0
    assert abs(alarm["height_m"] - 15.0) <= 0.3
    assert alarm["misalignment_mm"] == pytest.approx(2.0, rel=0.3)
    trip = client.get(f"/api/v1/installations/{inst['id']}/trips", headers=keys["a_viewer"]).json()["items"][0]
    car, rail = client.get(f"/api/v1/installations/{inst['id']}/trips/{trip['id']}",
                           headers=keys["a_viewer"]).json()["profiles"]
    dev = np.array([np.nan if x is None else x for x in car["deviation"]])
    centres = 0.5 * (np.array(car["bin_edges"][:-1]) + np.array(car["bin_edges"][1:]))
    assert abs(abs(centres[np.nanargmax(np.abs(dev))] - 15.0) - 1.4) <= 0.3  # a shoe level's hump
    assert [round(d["height"]) for d in rail["defects"]] == [15]


def test_baseline_learns_each_trip_once_from_the_profiles_the_rules_read(sessions, keys, client):
    """The trip job's alarm rules and baseline update share what they read (app.services.baselines'
    trip cache): one direction per trip, a trip stored out of order, a retried trip; the stored
    baselines are those of liftcore.monitoring.baseline fed each trip once, in the order the jobs ran."""
    from app.core.db import session_scope
    from app.models import DeviationBaseline, Installation, Trip, TripProfile
    from app.services import alarms, baselines
    from liftcore.monitoring import baseline as lb
    from liftcore.monitoring import binning, coverage

    iid = client.post("/api/v1/installations", json={"name": "cache", "preset": "test-bench"},
                      headers=keys["a_admin"]).json()["id"]
    rng = np.random.default_rng(3)
    with session_scope(sessions) as s:
        inst = s.get(Installation, iid)
        b = inst.bins
        edges = binning.height_bins(b["z_min"], b["z_max"], b["width_m"])
        rated = baselines.rated_load(inst)
        normal = rng.uniform(-5, 5, edges.size - 1)
    fed = {"up": [], "down": []}
    # hours: in order, then one trip that started long before the last five of its direction (a late upload)
    hours = [*range(24), 2.5, 24, 25]
    for k, h in enumerate(hours):
        direction = "up" if k % 2 == 0 else "down"
        dev = normal + rng.normal(0, 1.0, normal.size)
        dev[:2] = np.nan  # bins this trip did not reach
        load = float(rng.uniform(0, rated))
        with session_scope(sessions) as s:
            inst = s.get(Installation, iid)
            trip = Trip(tenant_id=inst.tenant_id, installation_id=iid, trip_uid=f"t{k}",
                        started_at=START + dt.timedelta(hours=h), load_kg=load, mode="service", fmt="parquet",
                        sha256="0" * 64, size_bytes=1, storage_path=f"x{k}", n_samples=1, duration_s=1.0, meta={})
            s.add(trip)
            s.flush()
            values = [None if not np.isfinite(x) else float(x) for x in dev]
            for basis in ("car", "rail"):
                s.add(TripProfile(tenant_id=inst.tenant_id, installation_id=iid, trip_id=trip.id, direction=direction,
                                  started_at=trip.started_at, height_basis=basis, bin_edges=edges.tolist(),
                                  counts=[100] * dev.size, estimated=values, twin=[0.0] * dev.size,
                                  deviation=values, measured=None, defects=[], meta={}))
            s.flush()
            for _ in range(2 if k == 10 else 1):  # trip 10's job runs twice (a retry): learned once
                alarms.evaluate(s, inst, trip.id)
                baselines.update_after_trip(s, inst, trip.id)
        fed[direction].append((dev, load / rated))
    rule = lb.BaselineRule()
    with sessions() as s:
        stored = {r.direction: (r.trips, lb.Baseline.from_dict(r.state))
                  for r in s.query(DeviationBaseline).filter_by(installation_id=iid)}
    # the trips' bins laid out as the service does (every bin counted: the first and last are where the
    # trips started and stopped, and are not judged; no speed recorded: the rest count as passed at speed)
    motion = coverage.bin_motion(np.full(edges.size - 1, 100), None, None, baselines.motion_limits(inst))
    for direction, rows in fed.items():
        expected = lb.learn([coverage.cells_to_judge(d, motion) for d, _ in rows], edges, rule, [x for _, x in rows])
        trips, got = stored[direction]
        assert trips == len(rows)
        for name in ("centre", "spread", "slope", "cusum_pos", "cusum_neg"):
            np.testing.assert_allclose(getattr(got, name), getattr(expected, name), rtol=1e-12, atol=1e-12,
                                       err_msg=f"{direction} {name}")
        assert not got.learning and got.count.tolist() == expected.count.tolist()
    # what the next trip's analysis is handed to choose the defects it sizes: these baselines' cells, at
    # the CUSUM's slack and the rule's smallest change; none for an installation on absolute thresholds
    with sessions() as s:
        inst = s.get(Installation, iid)
        gate = baselines.sizing_gate(s, inst)
        assert gate is not None and (gate.z, gate.min_change_n) == (rule.cusum_slack, rule.min_change_n)
        for direction, (_, got) in stored.items():
            cells = lb.Baseline.from_dict({"pending": [], **gate.baselines[direction]})
            np.testing.assert_array_equal(cells.judged_spread, got.judged_spread)
            np.testing.assert_array_equal(cells.expected(0.3), got.expected(0.3))
        inst.alarm_config = {**inst.alarm_config, "mode": "absolute"}
        assert baselines.sizing_gate(s, inst) is None
        s.rollback()


def test_an_alarms_size_comes_from_the_trips_that_showed_it():
    """The misalignment in mm is the median of the own fits of the trips that showed the change: the
    trips before the joint moved fit what it was (a lift's background misalignment, a fraction of a
    mm) and, being the majority of the last n right after the change, pulled the median back to it
    (0.17 mm reported for a 1 mm joint on a drawn mid-rise lift)."""
    from app.services.alarms import _with_trip_fits
    from liftcore.monitoring import rail_defects

    layout = rail_defects.RailLayout(0.0, 5.0, 5)

    def fit(mm, size=70.0):
        return rail_defects.Defect(height=10.0, height_lo=9.5, height_hi=10.5, peak_bin=40, size_n=size, joint=10.0,
                          segment=3, directions=("up",), misalignment_mm=mm, misalignment_sd_mm=0.05)

    change = rail_defects.Defect(height=10.1, height_lo=9.25, height_hi=10.75, peak_bin=40, size_n=60.0, joint=10.0,
                        segment=3, directions=("up",))
    fits = [(1, fit(0.17, 12.0)), (2, fit(0.16, 11.0)), (3, fit(0.18, 12.5)), (4, fit(0.17, 12.0)), (5, fit(1.02))]
    assert _with_trip_fits(change, fits, [5], layout).misalignment_mm == pytest.approx(1.02)
    two = _with_trip_fits(change, fits + [(6, fit(0.98))], [5, 6], layout)
    assert two.misalignment_mm == pytest.approx(1.0) and two.height == 10.0 and two.joint == 10.0
    # no trip of the fits showed it: no size (rather than the healthy trips' one)
    assert _with_trip_fits(change, fits[:4], [5], layout).misalignment_mm is None


def test_two_alarms_found_to_be_one_defect_become_one(client, keys, installation, worker, sessions):
    """Two open alarms that a later trip's defect covers (raised apart before their places were known
    to be one: a lobe within a shoe spacing, up and down pulled apart) are one defect: the older
    takes the defect, the other is resolved as superseded. The older one taking the key of the
    other (direction, rule, peak bin: one unresolved alarm each) used to fail the trip job on the
    unique index, and every retry with it."""
    from app.core.db import session_scope
    from app.models import Alarm

    iid = installation["id"]
    _faulty_round_trips(client, keys, iid, worker)
    (first,) = _alarms(client, keys, iid)
    with session_scope(sessions) as s:  # an alarm raised earlier, 5 cm above, by the up trips alone
        older = Alarm(tenant_id=1, installation_id=iid, status="open", direction="up", rule="k_of_n",
                      bin_index=first["bin_index"] + 1, height_basis="rail", height_m=1.30, height_lo_m=1.28,
                      height_hi_m=1.33, deviation_n=5.0, segment=3, message="rail defect at 1.30 m",
                      raised_at=dt.datetime(2020, 1, 1, tzinfo=dt.timezone.utc))
        s.add(older)
        s.flush()
        older_id = older.id
    r = upload(client, iid, keys["a_uploader"], trip_id="u3", up=True, seed=7, start=START + dt.timedelta(hours=5),
               fault_height=1.25)
    worker.drain()
    job = client.get(f"/api/v1/jobs/{r.json()['job_id']}", headers=keys["a_viewer"]).json()
    assert job["status"] == "done" and job["attempts"] == 1, job
    (active,) = _alarms(client, keys, iid, "open")
    assert active["id"] == older_id and abs(active["height_m"] - 1.25) <= 0.10 and active["direction"] == "both"
    (gone,) = [a for a in _alarms(client, keys, iid) if a["id"] == first["id"]]
    assert gone["status"] == "resolved" and f"superseded by alarm {older_id} for the same defect" in gone["message"]
