"""An analysis that takes its time (``LIFTMON_TEST_ANALYSIS_SLEEP_S``), for killing workers mid-job."""

import os
import time

from liftcore.analysis import analyse_trip as _analyse


def analyse_trip(log, config):
    time.sleep(float(os.environ.get("LIFTMON_TEST_ANALYSIS_SLEEP_S", "30")))
    return _analyse(log, config)
