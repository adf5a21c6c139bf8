"""The estimation kernels' source: the EKF (Algorithm 1) and the RTS smoother, as numba code.

They live as templates next to this module (``ekf_kernel.py.in``, ``rts_kernel.py.in``: plain
Python with ``${njit}``/``${njit_inline}`` for the decorators) so that they read, diff and lint as
code rather than as a string inside the code generator. :func:`kernel_source` fills them
(:class:`string.Template`, strict: a placeholder left unfilled is an error) and the estimation
family hands the text to :func:`liftcore.codegen.numba_code.compiled`, which appends it to each
estimation model's generated module (codegen does not import this package). The templates are
also in ``numba_code._SOURCES``, so a change to them regenerates the cached modules.
"""

from __future__ import annotations

import functools
from importlib import resources
from string import Template

TEMPLATES = ("ekf_kernel.py.in", "rts_kernel.py.in")

_FILL = {
    "njit": '@njit(cache=True, error_model="numpy")',
    "njit_inline": '@njit(cache=True, error_model="numpy", forceinline=True)',
}


def template_text(name: str) -> str:
    """The unfilled text of one of :data:`TEMPLATES`."""
    if name not in TEMPLATES:
        raise ValueError(f"no estimation kernel template {name!r}; there are {', '.join(TEMPLATES)}")
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


@functools.cache
def kernel_source() -> str:
    """The EKF and smoother kernels, filled, in the order the generated module needs them."""
    return "\n\n".join(Template(template_text(name)).substitute(_FILL) for name in TEMPLATES) + "\n"
