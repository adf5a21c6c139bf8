"""The service's analysis with the estimator replaced by the trip's true cabin friction
(``true_f_fric_cabin``, ``true_z_cabin``, ``true_v_cabin`` of a simulated trip): checks the rail-height
location, the defects and the alarms of a lift on their own, whatever the estimator's accuracy there."""

import numpy as np

from liftcore import analysis
from liftcore.estimation import ekf
from liftcore.physics.params import preset


def analyse_trip(log, config):
    params = preset(config.preset).with_overrides(config.overrides)
    healthy = ekf.twin_for_log(log, params)
    return analysis.analyse_friction(
        np.asarray(log["true_z_cabin"]), np.asarray(log["true_v_cabin"]), np.asarray(log["true_f_fric_cabin"]),
        healthy, np.asarray(config.bin_edges, float), threshold_n=config.threshold_n,
        meta={"analysis": "true friction"})
