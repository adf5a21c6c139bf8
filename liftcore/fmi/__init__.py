"""FMI 2.0 both ways: FMUs of the twin and of members of the model family, and any tool's FMU as a twin.

``export`` builds Model Exchange / Co-Simulation FMUs from the C code of ``liftcore.codegen.c_code``,
the C templates ``fmi2_model.c.in`` and ``fmi2_cosim.c.in`` and the partial derivatives of
``structure``. Any FMI 2.0 FMU as the twin of a trip (fmpy, the ``fmu`` extra): ``mapping`` (quantities,
units, the mapping, the FMU package) < ``calls`` (ctypes) < ``cs_runner``, ``me_runner`` < ``twin``
(:class:`~liftcore.fmi.twin.FMUTwin`) < ``isolation`` (every run of an FMU's code, in the ``sandbox``;
its seccomp filter is ``seccomp``).
On top of physics and estimation; nothing in liftcore imports it but the CLI.
"""
