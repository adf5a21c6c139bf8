"""Real lifts for the service tests: ``liftcore.physics.mismatch.DrawnLift`` (parameters and sensors
within the tolerances, own mu_eq per segment, background joint misalignments, loads reported with a
+-2 % error, a drifting magnet temperature), under the name the tests use."""

from __future__ import annotations

from liftcore.physics.mismatch import FLUX_PER_KELVIN, DrawnLift

RealLift = DrawnLift

__all__ = ["FLUX_PER_KELVIN", "RealLift"]
