"""Estimation: the reduced model family, the EKF, observability and tuning.

``family`` (the models x1-x13 and x5np of Table 2, generated from the twin's equations by switching
groups off, with the unknown-input augmentation), ``ekf`` (Algorithm 1 over a whole trip, compiled,
and the fixed-interval RTS smoother over it), ``kernels`` (their numba source, from the templates
``ekf_kernel.py.in`` and ``rts_kernel.py.in``), ``observability`` (the PBH test along a trajectory) and
``tuning`` (the Figure 4 procedure for Q, and :func:`~liftcore.estimation.tuning.lift_tuning`, the
tuning of one lift from its own synthetic trips, cached).

May import ``liftcore.codegen``, ``liftcore.physics`` and ``liftcore.trip``; never study, fmi or the
service.
"""
