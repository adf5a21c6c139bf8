"""An analysis that takes its time (``LIFTMON_TEST_ANALYSIS_SLEEP_S``), for stopping workers mid-job.

With ``LIFTMON_TEST_ANALYSIS_LOG`` set, each run appends ``start <trip> <pid>`` when it begins and
``end <trip> <pid>`` when its result is ready, so a test can count how often a trip was analysed."""

import os
import time

from liftcore.analysis import analyse_trip as _analyse


def _note(event: str, log) -> None:
    path = os.environ.get("LIFTMON_TEST_ANALYSIS_LOG")
    if path:
        with open(path, "a") as f:  # one short O_APPEND write per line: lines from processes do not mix
            f.write(f"{event} {log.meta.trip_id} {os.getpid()}\n")


def analyse_trip(log, config):
    _note("start", log)
    time.sleep(float(os.environ.get("LIFTMON_TEST_ANALYSIS_SLEEP_S", "30")))
    result = _analyse(log, config)
    _note("end", log)
    return result
