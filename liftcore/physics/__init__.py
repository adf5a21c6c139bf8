"""The lift itself: parameters, rides, rails, the equations written once, and the digital twin.

``params`` (presets ``test-bench``, ``mid-rise``), ``profiles`` (jerk-limited rides), ``rails``
(segments, joints, faults, mu_eq(h)), ``equations`` (the lift's component equations, written once),
``twin`` (the compiled high-fidelity simulator), ``sensors`` (Table 3's sensor groups and their
noise), ``mismatch`` (real lifts drawn around a preset within tolerances, with their commissioning)
and ``commissioning_trips`` (synthetic commissioning round trips at known loads).

May import ``liftcore.codegen`` and ``liftcore.trip``; never estimation, study, fmi or the service.
"""
