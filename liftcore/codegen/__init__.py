"""Code generation: the symbolic element layer and the generators that print it.

``symbolic`` holds the expression layer the lift's equations are written in (elements, groups,
exact Jacobians); ``numba_code`` prints a model as numba source (simulation and, with the kernel
template the estimation package hands it, the EKF) and caches the compiled module; ``c_code``
prints the same expressions as C99 for FMUs; ``printing`` holds the rules both printers share (CSE,
powers: the order of floating-point operations), ``templates`` loads the fixed parts of the
generated code from template files (``simulate_kernel.py.in``, ``rails.c.in``).

The lowest layer of liftcore: it imports nothing from liftcore outside this package but the leaf
``liftcore.files`` (atomic writes), so physics, estimation and fmi can all use it.
"""
