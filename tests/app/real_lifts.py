"""Real lifts for the service tests: a lift drawn around its preset the way no lift matches its model.

Parameters and sensors within ``liftcore.physics.mismatch``'s tolerances, its own mu_eq on every
segment of every rail (+-25 %), a background misalignment of up to 0.2 mm at every joint, loads from
empty to rated reported with a +-2 % error, and a magnet temperature that drifts by up to +-10 K over
the trips (the torque constant falls about 0.1 %/K). Every draw is seeded.
"""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np

from liftcore import io
from liftcore.physics import params as lift_params
from liftcore.physics import sensors, twin
from liftcore.physics.mismatch import Mismatch
from liftcore.physics.rails import RAILS, JointMisalignment, RailSet

START = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)
FLUX_PER_KELVIN = -1e-3  # NdFeB remanence, relative per K


@dataclasses.dataclass
class RealLift:
    preset: str
    seed: int
    params: lift_params.LiftParams
    mismatch: Mismatch
    mu: dict[str, tuple[float, ...]]
    background: tuple[JointMisalignment, ...]
    rng: np.random.Generator

    @classmethod
    def draw(cls, preset: str, seed: int) -> "RealLift":
        model = lift_params.preset(preset)
        mismatch = Mismatch(scale=1.0, seed=seed)
        real = mismatch.lift(model)
        rng = np.random.default_rng(10_000 + seed)
        mu = {}
        background = []
        for rail in RAILS:
            geo = real.cabin_rails if rail.startswith("cabin") else real.counterweight_rails
            n = int(geo.n_segments)
            mu[rail] = tuple(float(m) for m in geo.mu_nominal * (1 + rng.uniform(-0.25, 0.25, n)))
            background += [JointMisalignment(h, float(rng.uniform(-0.2, 0.2)), rail) for h in geo.joints]
        return cls(preset, seed, real, mismatch, mu, tuple(background), rng)

    def trip(self, k: int, *, up: bool, faults=(), rate_hz: float = 500.0) -> tuple[io.TripLog, dict]:
        """Trip ``k``: the full travel up or down with a random load; the log as the lift records it
        and the upload query (load as a weighing device reports it, start time)."""
        m = self.params.motion
        load = float(self.rng.uniform(0.0, m.rated_load))
        kelvin = 10.0 * np.sin(2 * np.pi * k / 37.0)  # seasons of the machine room, +-10 K
        p = self.params.with_overrides({"motor": {"flux_linkage": self.params.motor.flux_linkage
                                                  * (1 + FLUX_PER_KELVIN * kelvin)}})
        h0, h1 = (m.lowest, m.highest) if up else (m.highest, m.lowest)
        rails = RailSet.for_lift(p, (*self.background, *faults), self.mu)
        res = twin.simulate_trip(p, h0, h1, load_kg=load, rate_hz=rate_hz, rails=rails)
        log = sensors.trip_log(res, trip_id=f"{self.preset}-{self.seed}-{k:04d}", seed=1000 * self.seed + k,
                               faults=tuple(faults), start_time=START + dt.timedelta(hours=k))
        log = self.mismatch.apply_to_log(log)
        reported = load * (1 + float(self.rng.uniform(-0.02, 0.02)))
        return log, {"load_kg": round(reported, 3)}
