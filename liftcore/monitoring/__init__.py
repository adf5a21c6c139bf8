"""What turns a trip's estimates into rail condition: bins and profiles, the rail mapping, defects,
the learned baseline and the alarm rules. Pure numpy (the loops compiled in ``kernels``, imported
lazily so that the API's imports pull no numba).

``binning`` (height bins, binned means, scalar KPIs) < ``alarm_rules`` (k of n, CUSUM) and
``rail_mapping`` (car height -> rail height through the shoe levels) < ``rail_defects`` (defects on
the rail, one per joint) < ``trip_result`` (a trip's profiles, KPIs, rail profile and defects, and
their JSON form) < ``baseline`` (each bin's learned centre, spread and the rule on z);
``defect_size`` (a defect's size in mm from the twin's response) reads the twin and the estimator.

May import physics and estimation (``defect_size`` only); imported by analysis, calibration, the
CLI and the service.
"""
