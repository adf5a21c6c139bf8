"""liftcore: the domain library of liftmon (physics, estimation, trip logs). No web, no database."""

from importlib import metadata as _metadata

try:
    #: the installed distribution's version: pyproject.toml is the one place it is written
    __version__ = _metadata.version("liftmon")
except _metadata.PackageNotFoundError:  # a source tree on sys.path, not installed
    __version__ = "0+unknown"
