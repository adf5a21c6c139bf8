"""Trip logs for the service tests, simulated by the digital twin (liftcore.physics.twin + liftcore.physics.sensors):
a ride on the test bench, optionally with a misaligned rail joint at ``fault_height``."""

from __future__ import annotations

import datetime as dt
import functools

from liftcore.physics import params, rails, sensors, twin
from liftcore.trip.codecs import write_trip_bytes
from liftcore.trip.triplog import TripLog

START = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
LOW, HIGH = 0.40, 2.10


@functools.lru_cache(maxsize=32)
def _ride(up: bool, fault_height: float | None, rate_hz: float, load_kg: float):
    faults = (rails.parse_fault(f"joint:{fault_height}:1.0"),) if fault_height is not None else ()
    h0, h1 = (LOW, HIGH) if up else (HIGH, LOW)
    return twin.simulate_trip(params.preset("test-bench"), h0, h1, load_kg=load_kg, faults=faults,
                              rate_hz=rate_hz), faults


def trip_log(trip_id: str = "trip-0001", *, up: bool = True, fault_height: float | None = 1.25,
             rate_hz: float = 500.0, start: dt.datetime | None = None, mode: str = "service", seed: int = 0,
             load_kg: float = 10.0, drop: tuple[str, ...] = ()) -> TripLog:
    res, faults = _ride(up, fault_height, rate_hz, load_kg)
    log = sensors.trip_log(res, trip_id=trip_id, mode=mode, seed=seed, faults=faults, start_time=start or START)
    if drop:
        log = TripLog(log.meta, {k: v for k, v in log.columns.items() if k not in drop})
    return log


def trip_bytes(fmt: str = "parquet", **kw) -> bytes:
    return write_trip_bytes(trip_log(**kw), fmt)


CTYPE = {"parquet": "application/vnd.apache.parquet", "csv": "text/csv", "json": "application/json"}


def upload(client, inst_id: int, headers: dict, fmt: str = "parquet", params: dict | None = None,
           body: bytes | None = None, **kw):
    data = body if body is not None else trip_bytes(fmt, **kw)
    return client.post(f"/api/v1/installations/{inst_id}/trips", content=data,
                       headers={**headers, "Content-Type": CTYPE[fmt]}, params=params or {})
