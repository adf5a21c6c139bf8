"""A fast stand-in analysis for load, fairness and limit tests (``LIFTMON_ANALYSIS``): the trip's true cabin
friction binned against its true height (numpy only, no twin, no estimator), after
``LIFTMON_TEST_ANALYSIS_SLEEP_S`` (default 0.02 s) of sleep, so a job takes a known few tens of ms.

Trips whose id starts with ``sleep-`` sleep 600 s instead; ``stages-`` trips report a long stage of
:data:`STAGE_STEPS` steps (``liftcore.progress.report``, as a new lift type's tuning does); ``hog-`` trips allocate and touch twice
``LIFTMON_JOB_MEMORY_MB`` (they must be stopped by the job's limits). With ``LIFTMON_TEST_ANALYSIS_LOG``
set each run appends ``start <trip> <pid>`` and ``end <trip> <pid>`` (as tests/app/slow_analysis.py)."""

import os
import time

import numpy as np

from liftcore.monitoring import trip_result
from tests.app.slow_analysis import _note

STAGE = "a long stage of the stand-in"
STAGE_STEPS = 5


def analyse_trip(log, config):
    _note("start", log)
    trip = log.meta.trip_id
    if trip.startswith("sleep-"):
        time.sleep(600)
    elif trip.startswith("stages-"):
        from liftcore.progress import report

        for k in range(STAGE_STEPS + 1):
            report(STAGE, k, STAGE_STEPS)
            time.sleep(0.05)
    elif trip.startswith("hog-"):
        n = 2 * int(os.environ.get("LIFTMON_JOB_MEMORY_MB", "4096")) * 1024 * 1024
        block = np.ones(n, dtype=np.uint8)  # past the address-space limit: MemoryError
        return block.sum()
    else:
        time.sleep(float(os.environ.get("LIFTMON_TEST_ANALYSIS_SLEEP_S", "0.02")))
    z, v = np.asarray(log["true_z_cabin"]), np.asarray(log["true_v_cabin"])
    f = np.asarray(log["true_f_fric_cabin"])
    result = trip_result.analyse_profiles(z, v, f, np.zeros_like(f), np.asarray(config.bin_edges, float),
                                  meta={"analysis": "fast stand-in"})
    _note("end", log)
    return result
