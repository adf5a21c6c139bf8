"""Synthetic trip logs for the service tests (no twin needed): a smooth ride on the test bench with
a friction bump at ``fault_height`` in the ground-truth channel ``true_f_fric_cabin``."""

from __future__ import annotations

import datetime as dt

import numpy as np

from liftcore import io

START = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def trip_log(trip_id: str = "trip-0001", *, up: bool = True, fault_height: float | None = 1.25,
             bump_n: float = 8.0, rate_hz: float = 200.0, duration_s: float = 4.0, start: dt.datetime | None = None,
             mode: str = "service", seed: int = 0, drop: tuple[str, ...] = ()) -> io.TripLog:
    n = int(duration_s * rate_hz)
    t = np.arange(n) / rate_hz
    lo, hi = 0.40, 2.10
    s = (1 - np.cos(np.pi * t / t[-1])) / 2  # 0 -> 1, zero speed at both ends
    z = lo + (hi - lo) * s if up else hi - (hi - lo) * s
    v = np.gradient(z, t)
    r = 0.05
    rng = np.random.default_rng(seed)
    fric = 24.0 + 0.2 * rng.standard_normal(n)
    if fault_height is not None:
        fric = fric + bump_n * np.exp(-(((z - fault_height) / 0.08) ** 2))
    cols = {
        "t": t, "w_ref": v / r, "phi": (z - lo) / r, "alpha": np.gradient(v / r, t),
        "i_q": 2.0 + 0.1 * np.sign(v), "i_d": np.zeros(n), "v_q": 5.0 * v / r * 0.08, "v_d": np.zeros(n),
        "true_f_fric_cabin": fric, "true_z_cabin": z, "true_v_cabin": v,
    }
    for c in drop:
        cols.pop(c)
    meta = io.TripMeta(trip_id=trip_id, start_time=start or START, rate_hz=rate_hz, mode=mode, load_kg=10.0,
                       preset="test-bench", source="synthetic")
    return io.TripLog(meta, cols)


def trip_bytes(fmt: str = "parquet", **kw) -> bytes:
    return io.write_trip_bytes(trip_log(**kw), fmt)


CTYPE = {"parquet": "application/vnd.apache.parquet", "csv": "text/csv", "json": "application/json"}


def upload(client, inst_id: int, headers: dict, fmt: str = "parquet", params: dict | None = None,
           body: bytes | None = None, **kw):
    data = body if body is not None else trip_bytes(fmt, **kw)
    return client.post(f"/api/v1/installations/{inst_id}/trips", content=data,
                       headers={**headers, "Content-Type": CTYPE[fmt]}, params=params or {})
