"""A drawn lift's day in service: the trips a real lift makes (floor-to-floor between landings, the
full travel, re-levelling moves, inspection travel, trips interrupted by a stop) with their loads,
planned from a seed and run on the lift's twin as its controller would log them.

Test and benchmark data: the fleet false-alarm benchmark (``benchmarks/fleet_alarms.py``) and the
service tests through the HTTP API (``tests/app/real_lifts.py``) use the same plans, so what one
measures the other checks. Everything here is deterministic from the seeds.

Trip patterns (the mix: weights per pattern):

- ``full``: lowest to highest landing or back;
- ``floor``: between two landings; half of them to or from the main (bottom) landing, the rest
  between any two; one floor or several;
- ``relevel``: a re-levelling move of 1-4 cm back to a landing (the car sank or rose at the stop);
- ``inspection``: between two landings at 30 % of rated speed (EN 81-20 inspection travel), car
  empty or a technician (0-15 % of rated);
- ``interrupted``: between two landings at least two floors apart (or the full travel), stopped for
  1-5 s at a random height 20-80 % of the way, then on: one log, two legs of the same direction.

Loads: 20 % of trips empty, the others Beta(1.3, 2.6) x rated (a mean of a third of rated), read by a
weighing device within +-2 % of rated; centred on the car floor, or placed as passengers stand
(:func:`with_passenger_positions`; the trip log does not say where). Landings: the presets define
none; evenly spaced between the lowest and the highest car height (:data:`FLOORS` floors: the test bench 4 of 0.45 m, the mid-rise 7
of 2.86 m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: floors between the lowest and the highest landing (the presets define no landings): 0.45 m and 2.86 m
FLOORS = {"test-bench": 4, "mid-rise": 7}
RATE_HZ = 500.0  # a service trip's log rate, as DrawnLift.trip's
PATTERNS = ("full", "floor", "relevel", "inspection", "interrupted")
DEFAULT_MIX = {"floor": 0.50, "full": 0.20, "relevel": 0.10, "inspection": 0.10, "interrupted": 0.10}
MAIN_LANDING_SHARE = 0.5  # floor-to-floor trips to or from the main (bottom) landing
INSPECTION_SPEED = 0.3  # of rated speed
INSPECTION_LOAD = 0.15  # at most, of rated: a technician and tools
RELEVEL_M = (0.01, 0.04)
STOP_S = (1.0, 5.0)
STOP_AT = (0.2, 0.8)  # of the way
EMPTY_SHARE = 0.2
LOAD_BETA = (1.3, 2.6)
DEVICE_TOLERANCE = 0.02  # the load-weighing device: +-2 % of rated
PASSENGER_KG = 75.0
FLOOR_SHARE = 0.6  # of the half gauge: where on the car floor a passenger may stand, either way of the centre
LOAD_POSITION_STREAM = 77  # the random stream of passenger positions (with_passenger_positions)


def landings(params, floors: int | None = None) -> np.ndarray:
    """The lift's landings: with ``floors``, that many floors evenly spaced from the lowest to the highest
    car height; else a shipped lift type's own landings (its datasheet's), else :data:`FLOORS` of the
    lift's preset, else one floor per 3 m of travel."""
    from liftcore.physics.datasheet import builtin_landings

    m = params.motion
    own = builtin_landings(params.name) if floors is None and params.name not in FLOORS else None
    if own is not None and own[0] == m.lowest and own[-1] == m.highest:
        return np.asarray(own, float)
    if floors is None:
        floors = FLOORS.get(params.name, max(1, round((m.highest - m.lowest) / 3.0)))
    return np.linspace(m.lowest, m.highest, int(floors) + 1)


@dataclass(frozen=True)
class TripPlan:
    """One service trip: its pattern, where it goes (car heights), its load and its seeds."""

    pattern: str
    h0: float
    h1: float
    load_fraction: float  # of rated: the true load
    device_error: float  # of rated: what the weighing device adds to it
    noise_seed: int
    floors: int = 0  # landings apart (floor, inspection, interrupted)
    stop_at: float | None = None  # interrupted: where the car stands still
    stop_s: float = 0.0
    speed_fraction: float = 1.0  # of rated speed
    load_offset: tuple[float, float] = (0.0, 0.0)  # m, the load's centre of mass on the car floor (x: rail to rail)

    @property
    def up(self) -> bool:
        return self.h1 > self.h0

    @property
    def label(self) -> str:
        """The pattern, floor-to-floor trips split into one floor and several."""
        if self.pattern == "floor":
            return "floor-1" if self.floors == 1 else "floor-2+"
        return self.pattern

    def car_range(self) -> tuple[float, float]:
        return min(self.h0, self.h1), max(self.h0, self.h1)


def parse_mix(text: str | None) -> dict[str, float]:
    """``floor:0.5,full:0.2,...`` -> weights (normalised); patterns left out get weight 0."""
    if not text:
        return dict(DEFAULT_MIX)
    mix = {}
    for part in text.split(","):
        name, _, weight = part.partition(":")
        name = name.strip()
        if name not in PATTERNS:
            raise ValueError(f"unknown trip pattern {name!r}; patterns are {', '.join(PATTERNS)}")
        mix[name] = float(weight) if weight else 1.0
        if not mix[name] >= 0:
            raise ValueError(f"pattern {name}: weight must be >= 0, got {weight!r}")
    total = sum(mix.values())
    if not total > 0:
        raise ValueError("the trip mix has no positive weight")
    return {k: v / total for k, v in mix.items()}


def _landing_pair(rng: np.random.Generator, n: int, main_share: float, min_floors: int = 1) -> tuple[int, int]:
    """Two landings at least ``min_floors`` apart, in travel order; with ``main_share`` one is the main
    (bottom) landing."""
    while True:
        if rng.random() < main_share:
            other = int(rng.integers(1, n))
            i, j = (0, other) if rng.random() < 0.5 else (other, 0)
        else:
            i, j = (int(x) for x in rng.choice(n, 2, replace=False))
        if abs(i - j) >= min_floors:
            return i, j


def plan_trip(rng: np.random.Generator, params, stops: np.ndarray, mix: dict[str, float]) -> TripPlan:
    """The next service trip of the mix ``mix`` between the landings ``stops``, drawn from ``rng``."""
    names = sorted(mix)
    pattern = str(names[int(rng.choice(len(names), p=[mix[k] for k in names]))])
    load = 0.0 if rng.random() < EMPTY_SHARE else float(rng.beta(*LOAD_BETA))
    device_error = float(rng.uniform(-1.0, 1.0)) * DEVICE_TOLERANCE
    noise_seed = int(rng.integers(2**31 - 1))
    m = params.motion
    n = len(stops)
    if pattern == "full":
        h0, h1 = (m.lowest, m.highest) if rng.random() < 0.5 else (m.highest, m.lowest)
        return TripPlan(pattern, float(h0), float(h1), load, device_error, noise_seed, floors=n - 1)
    if pattern == "relevel":
        i = int(rng.integers(n))
        offset = float(rng.uniform(*RELEVEL_M)) * (1.0 if rng.random() < 0.5 else -1.0)
        if not m.lowest <= stops[i] + offset <= m.highest:  # no landing lies beyond the travel
            offset = -offset
        return TripPlan(pattern, float(stops[i] + offset), float(stops[i]), load, device_error, noise_seed)
    if pattern == "inspection":
        i, j = _landing_pair(rng, n, 0.0)
        load = float(rng.uniform(0.0, INSPECTION_LOAD))
        return TripPlan(pattern, float(stops[i]), float(stops[j]), load, device_error, noise_seed,
                        floors=abs(i - j), speed_fraction=INSPECTION_SPEED)
    if pattern == "interrupted":
        i, j = _landing_pair(rng, n, MAIN_LANDING_SHARE, min_floors=min(2, n - 1))
        at = float(stops[i] + rng.uniform(*STOP_AT) * (stops[j] - stops[i]))
        return TripPlan(pattern, float(stops[i]), float(stops[j]), load, device_error, noise_seed,
                        floors=abs(i - j), stop_at=at, stop_s=float(rng.uniform(*STOP_S)))
    i, j = _landing_pair(rng, n, MAIN_LANDING_SHARE)
    return TripPlan("floor", float(stops[i]), float(stops[j]), load, device_error, noise_seed, floors=abs(i - j))


def plan_trips(rng: np.random.Generator, n: int, params, stops: np.ndarray, mix: dict[str, float]) -> list[TripPlan]:
    return [plan_trip(rng, params, stops, mix) for _ in range(n)]


def passenger_offset(rng: np.random.Generator, params, load_kg: float) -> tuple[float, float]:
    """Where a load of ``load_kg`` has its centre of mass on the car floor, as passengers stand: one
    person per :data:`PASSENGER_KG` (rounded up), each anywhere on the floor (uniform within
    :data:`FLOOR_SHARE` of the half gauge either way of the centre). On the mid-rise one person alone
    stands up to 0.48 m off centre, and eight have their centre within about 0.1 m of it (one sigma)."""
    n = int(np.ceil(load_kg / PASSENGER_KG)) if load_kg > 0 else 0
    if n == 0:
        return (0.0, 0.0)
    half = FLOOR_SHARE * float(params.cabin.half_gauge)
    x, y = rng.uniform(-half, half, size=(n, 2)).mean(axis=0)
    return (float(x), float(y))


def with_passenger_positions(plans: list[TripPlan], params, seed: int) -> list[TripPlan]:
    """``plans`` with each load placed as passengers stand (:func:`passenger_offset`), from a stream of
    its own (``seed``): the plans' patterns, loads and noise stay those of the centred day."""
    import dataclasses

    rng = np.random.default_rng([seed, LOAD_POSITION_STREAM])
    rated = float(params.motion.rated_load)
    return [dataclasses.replace(p, load_offset=passenger_offset(rng, params, p.load_fraction * rated)) for p in plans]


def speed_reference(params, plan: TripPlan, rate_hz: float = RATE_HZ) -> np.ndarray:
    """The sheave speed reference of a planned trip (``liftcore.physics.twin.speed_reference``'s
    jerk-limited ride; inspection at its reduced speed, an interrupted trip as two rides joined at rest)."""
    from liftcore.physics import twin

    if plan.speed_fraction != 1.0:
        params = params.with_overrides({"motion": {"rated_speed": params.motion.rated_speed * plan.speed_fraction}})
    if plan.stop_at is None:
        return twin.speed_reference(params, plan.h0, plan.h1, rate_hz)
    first = twin.speed_reference(params, plan.h0, plan.stop_at, rate_hz, t_before=0.5, t_after=plan.stop_s)
    second = twin.speed_reference(params, plan.stop_at, plan.h1, rate_hz, t_before=0.0, t_after=0.5)
    return np.concatenate([first, second[1:]])


def crosses(plan: TripPlan, height: float, shoe_offsets) -> bool:
    """Whether a shoe level of the car passes the rail height ``height`` on this trip."""
    lo, hi = plan.car_range()
    return any(lo + off <= height <= hi + off for off in shoe_offsets)


def coverage_ends(plan: TripPlan, shoe_offsets) -> list[float]:
    """The rail heights where this trip's coverage changes: where each shoe level's travel ends."""
    lo, hi = plan.car_range()
    return sorted({lo + off for off in shoe_offsets} | {hi + off for off in shoe_offsets})



def trip_log(lift, plan: TripPlan, k: int, faults=(), rate_hz: float = RATE_HZ):
    """Trip ``k`` of ``lift`` along ``plan``: the twin with the lift's parameters (the magnet at trip
    ``k``'s temperature), rails and sensors, logged with the service channels, the load in the metadata
    as the weighing device read it. (``DrawnLift.trip`` with a planned trip in place of the full travel.)"""
    import datetime as dt

    from liftcore.physics import sensors, twin
    from liftcore.physics.mismatch import FLUX_PER_KELVIN, SERVICE_START
    from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY, LOAD_TOLERANCE_KEY

    m = lift.params.motion
    load = plan.load_fraction * m.rated_load
    kelvin = 10.0 * np.sin(2 * np.pi * k / 37.0)  # as DrawnLift.trip: seasons of the machine room, +-10 K
    p = lift.params.with_overrides({"motor": {"flux_linkage": lift.params.motor.flux_linkage
                                              * (1 + FLUX_PER_KELVIN * kelvin)}})
    res = twin.run(p, speed_reference(lift.params, plan, rate_hz), rate_hz, plan.h0, load_kg=load,
                   load_offset=plan.load_offset, rails=lift.rails(faults))
    log = sensors.trip_log(res, trip_id=f"{lift.preset}-{lift.seed}-{k:05d}", mode="service", seed=plan.noise_seed,
                           faults=tuple(faults), start_time=SERVICE_START + dt.timedelta(hours=k))
    log = lift.mismatch.apply_to_log(log)
    reported = max(0.0, load + plan.device_error * m.rated_load)
    extra = {**log.meta.extra, LOAD_SOURCE_KEY: LOAD_SOURCE_DEVICE,
             LOAD_TOLERANCE_KEY: DEVICE_TOLERANCE * m.rated_load}
    return type(log)(log.meta.model_copy(update={"load_kg": round(reported, 3), "extra": extra}), dict(log.columns))

