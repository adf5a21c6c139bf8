"""FMI 2.0: FMUs of the twin and of members of the model family.

``export`` builds Model Exchange FMUs from the C code of ``liftcore.codegen.c_code``. On top of
physics and estimation (it exports family members); nothing in liftcore imports it but the CLI.
"""
