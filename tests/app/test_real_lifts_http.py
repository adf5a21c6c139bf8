"""Issue 12's "real lifts, end to end through the HTTP API" on drawn test-bench lifts, calibrated:
each installation gets its lift's two commissioning round trips, a calibration job, the version
activated (a fresh baseline starts), then service trips whose loads a +-2 % weighing device reads
(tests.app.real_lifts.run_lift). No alarm may open on a healthy trip after learning; a 1 mm
misalignment at a joint must raise one alarm within 10 cm of it within 5 trips. The old absolute
rule receives the same trips beside it; its count is printed, not asserted (it is what the issue
replaces). The full 50 healthy trips on held-out lifts of both presets: ``benchmarks/real_lifts.py
--http`` (the same harness); here one lift and 30, to keep the suite's time (~45 s a lift; the
uncalibrated path has three lifts in test_baseline_alarms.py).
"""

from __future__ import annotations

import pytest

from tests.app.real_lifts import Api, run_lift

LEARN, HEALTHY, FAULTY = 20, 30, 5


@pytest.mark.parametrize("seed", [2])
def test_calibrated_bench_lift_through_the_api(client, keys, worker, seed, backend):
    if backend != "sqlite":
        pytest.skip("the physics is the same on both backends; PostgreSQL runs the service tests elsewhere")
    api = Api(client, keys["a_admin"], keys["a_uploader"], keys["a_viewer"], worker.drain)

    def no_alarm_when_healthy(phase, k, open_alarms):
        if phase == "healthy":
            assert open_alarms == 0, f"false alarm on healthy trip {k} of lift {seed}"

    run = run_lift(api, "test-bench", seed, learn=LEARN, healthy=HEALTHY, faulty=FAULTY, sizes=(1.0,),
                   on_trip=no_alarm_when_healthy)
    print(f"\nlift {seed}: {run.to_dict()}")
    assert run.activated == {"learned": True, "absolute": True}, "the bench calibration was refused"
    assert not run.learning_after_learn_trips
    assert run.false_alarms["learned_baseline"] == 0
    (fault,) = run.faults
    assert fault["found_after_trips"] is not None, f"1 mm at {fault['joint_m']} m not found within {FAULTY} trips"
    assert fault["alarms_raised"] == 1 and fault["height_error_m"] <= 0.10, fault
