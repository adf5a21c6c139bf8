"""Alarms that hold on real lifts, end to end through the HTTP API: drawn test-bench lifts (their own
parameters, sensors, mu_eq per segment, background joint misalignments, loads reported with +-2 %,
a drifting magnet temperature) learn their baseline, stay silent over 50 healthy trips, and a 1 mm
joint misalignment introduced afterwards raises one alarm at its height within 5 trips. The old
absolute rule, fed the same trips, is counted beside it."""

from __future__ import annotations

import pytest

from liftcore.physics.rails import JointMisalignment
from tests.app.factories import CTYPE
from tests.app.real_lifts import RealLift

LEARN, HEALTHY, FAULTY = 20, 50, 5  # trips: learning (10 per direction), healthy, after the fault


def _installation(client, keys, name, alarms):
    r = client.post("/api/v1/installations", json={"name": name, "preset": "test-bench", "alarms": alarms},
                    headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _upload(client, keys, iid, log, query):
    from liftcore.trip.codecs import write_trip_bytes

    r = client.post(f"/api/v1/installations/{iid}/trips", content=write_trip_bytes(log, "parquet"),
                    headers={**keys["a_uploader"], "Content-Type": CTYPE["parquet"]}, params=query)
    assert r.status_code == 202, r.text


def _open(client, keys, iid):
    return client.get("/api/v1/alarms", params={"installation_id": iid, "status": "open"},
                      headers=keys["a_viewer"]).json()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_drawn_bench_lift_silent_when_healthy_then_one_alarm_at_the_joint(client, keys, worker, seed, backend):
    if backend != "sqlite":
        pytest.skip("the physics is the same on both backends; PostgreSQL runs the service tests elsewhere")
    lift = RealLift.draw("test-bench", seed)
    learned = _installation(client, keys, f"bench-{seed}", {})
    absolute = _installation(client, keys, f"bench-{seed}-absolute",
                             {"mode": "absolute", "threshold_n": 10.0, "k": 3, "n": 5})
    joints = lift.params.cabin_rails.joints
    joint = joints[seed % len(joints)]
    k, absolute_alarms = 0, set()
    for phase, n_trips in (("learn", LEARN), ("healthy", HEALTHY)):
        for _ in range(n_trips):
            log, query = lift.trip(k, up=k % 2 == 0)
            for iid in (learned, absolute):
                _upload(client, keys, iid, log, query)
            assert worker.drain() == 2
            k += 1
            if phase == "healthy":
                assert _open(client, keys, learned) == [], f"false alarm on healthy trip {k} of lift {seed}"
            absolute_alarms |= {a["id"] for a in _open(client, keys, absolute)}
    baseline = client.get(f"/api/v1/installations/{learned}/baseline", headers=keys["a_viewer"]).json()
    assert not baseline["learning"] and {d["direction"] for d in baseline["directions"]} == {"up", "down"}
    fault = JointMisalignment(joint, 1.0, "cabin-right")
    found = None
    for j in range(FAULTY):
        log, query = lift.trip(k, up=k % 2 == 0, faults=(fault,))
        _upload(client, keys, learned, log, query)
        assert worker.drain() == 1
        k += 1
        alarms = _open(client, keys, learned)
        if alarms:
            found = j + 1
            break
    print(f"\nlift {seed}: absolute rule raised {len(absolute_alarms)} alarms over {LEARN + HEALTHY} healthy "
          f"trips, baseline rule 0; 1 mm at {joint} m found after {found} trips: "
          f"{[(round(a['height_m'], 3), a['deviation_spreads'], a['misalignment_mm']) for a in alarms]}")
    assert found is not None, f"1 mm at {joint} m not found within {FAULTY} trips"
    (alarm,) = alarms
    assert abs(alarm["height_m"] - joint) <= 0.10 and alarm["deviation_spreads"] > 0
