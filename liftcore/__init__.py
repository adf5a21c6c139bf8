"""liftcore: the domain library of liftmon (physics, estimation, trip logs). No web, no database."""

__version__ = "0.1.0"
