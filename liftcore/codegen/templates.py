"""Generated code's fixed parts are real files next to the code that fills them (``*.py.in``,
``*.c.in``): editors highlight them, and a compiler's error points at a line one can find. They are
read as package resources and filled with :class:`string.Template` (``$name`` placeholders; a
literal dollar sign is ``$$``)."""

from __future__ import annotations

import functools
import string
from importlib import resources


@functools.cache
def read_template(name: str, package: str = "liftcore.codegen") -> str:
    """The text of the template file ``name`` of ``package``."""
    return resources.files(package).joinpath(name).read_text(encoding="utf-8")


def fill(name: str, package: str = "liftcore.codegen", **fields: object) -> str:
    """The template ``name`` with every ``$field`` replaced; a missing field is a KeyError."""
    return string.Template(read_template(name, package)).substitute({k: str(v) for k, v in fields.items()})
