"""What a commissioning trip must carry to calibrate a twin (``liftcore.calibration``).

Kept apart from the calibration itself so that a service can tell a commissioning trip at upload,
and refuse one that lacks a channel, without importing the twin (its compiled models and numba,
about 90 MB of a process that only parses uploads).
"""

from __future__ import annotations

#: channels a calibration trip needs: the drive's inputs and outputs ...
SERVICE_NEEDED = ("t", "w_ref", "phi", "alpha", "i_q")
#: ... and the commissioning sensors of the paper's section 4.3
COMMISSIONING_NEEDED = ("f_rope_cabin", "a_cabin", "z_cabin")


class CalibrationError(ValueError):
    """A calibration that cannot be computed (missing channels, unusable trips)."""


def check_commissioning(log) -> None:
    """Refuse a trip (a :class:`liftcore.trip.triplog.TripLog`) that lacks the channels a calibration needs,
    naming them."""
    missing = [c for c in SERVICE_NEEDED + COMMISSIONING_NEEDED if not log.has(c)]
    if missing:
        kind = ("commissioning channel(s) " if set(missing) & set(COMMISSIONING_NEEDED) else "channel(s) ")
        raise CalibrationError(
            f"trip {log.meta.trip_id!r} cannot calibrate the twin: missing {kind}{', '.join(missing)} "
            f"(a calibration trip needs {', '.join(SERVICE_NEEDED + COMMISSIONING_NEEDED)})")
    if log.meta.load_kg is None:
        raise CalibrationError(f"trip {log.meta.trip_id!r} has no load_kg: commissioning trips need "
                               "their known test load")
