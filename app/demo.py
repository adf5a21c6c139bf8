"""The demo fleet: installations (some with a misaligned rail joint) and simulated trips, seeded
through the HTTP API as a real fleet's devices would (``liftmon demo``, ``liftmon serve --demo``)."""

from __future__ import annotations

import datetime as dt
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import httpx

from app.client import UploadOutcome, upload_file


@dataclass(frozen=True)
class DemoInstallation:
    name: str  # the installation is called demo-NAME
    preset: str
    faults: tuple[str, ...] = ()  # liftcore.physics.rails.parse_fault specs
    threshold_n: float = 5.0  # alarm threshold of its KPI (N)


#: Test-bench lifts first (``--installations N`` seeds the first N), then mid-rise ones: most of a real
#: fleet is that kind of lift. Each faulty one has one misaligned joint at one of its rail joints.
DEMO_FLEET = (
    DemoInstallation("bench-healthy", "test-bench"),
    DemoInstallation("bench-joint-1.25", "test-bench", ("joint:1.25:1.0",)),
    DemoInstallation("bench-joint-0.625", "test-bench", ("joint:0.625:1.5",)),
    DemoInstallation("bench-healthy-2", "test-bench"),
    # mid-rise: 20 m of travel, joints every 5 m; its guide friction is ~10x the bench's, so is the threshold
    DemoInstallation("midrise-healthy", "mid-rise", threshold_n=20.0),
    DemoInstallation("midrise-joint-15", "mid-rise", ("joint:15.0:2.0",), threshold_n=20.0),
)


def _installation(client: httpx.Client, base: str, inst: DemoInstallation, threshold: float | None) -> dict:
    """The installation demo-NAME, created if it does not exist yet (re-running the demo is safe)."""
    r = client.get(f"{base}/api/v1/installations", params={"limit": 1000})
    r.raise_for_status()
    found = [i for i in r.json()["items"] if i["name"] == f"demo-{inst.name}"]
    if found:
        return found[0]
    # The absolute rule: the demo's lifts are their presets exactly and a demo cannot wait for the
    # learned baseline's 10 trips per direction (a real installation's default, alarms.mode=baseline).
    r = client.post(f"{base}/api/v1/installations", json={
        "name": f"demo-{inst.name}", "preset": inst.preset,
        "alarms": {"mode": "absolute", "threshold_n": inst.threshold_n if threshold is None else threshold,
                   "k": 2, "n": 3}})
    r.raise_for_status()
    return r.json()


def seed_demo(url: str, key: str, *, installations: int = len(DEMO_FLEET), trips: int = 6, rate_hz: float = 500.0,
              threshold: float | None = None,
              on_trip: Callable[[str, int, UploadOutcome], None] | None = None) -> list[UploadOutcome]:
    """Create the first ``installations`` of :data:`DEMO_FLEET` (admin ``key``) and upload ``trips``
    simulated trips to each, up and down in turn, one hour apart ending now. ``threshold`` overrides
    every installation's alarm threshold. ``on_trip(installation name, k, outcome)`` sees each upload."""
    from liftcore.physics import params, rails, sensors, twin
    from liftcore.trip.codecs import write_trip

    start = dt.datetime.now(dt.timezone.utc) - dt.timedelta(hours=trips)
    base = url.rstrip("/")
    outcomes = []
    with httpx.Client(headers={"Authorization": f"Bearer {key}"}, timeout=60) as client, \
            tempfile.TemporaryDirectory() as tmp:
        for inst in DEMO_FLEET[:installations]:
            row = _installation(client, base, inst, threshold)
            p = params.preset(inst.preset)
            margin = 0.05 * (p.motion.highest - p.motion.lowest) / 1.8  # 5 cm on the bench's 1.8 m travel
            lo, hi = p.motion.lowest + margin, p.motion.highest - margin
            faults = [rails.parse_fault(s) for s in inst.faults]
            for k in range(trips):
                h0, h1 = (lo, hi) if k % 2 == 0 else (hi, lo)
                res = twin.simulate_trip(p, h0, h1, faults=faults, rate_hz=rate_hz)
                tl = sensors.trip_log(res, trip_id=f"demo-{inst.name}-{k:04d}", mode="service", faults=faults,
                                      seed=k, start_time=start + dt.timedelta(hours=k), installation=row["name"])
                path = Path(tmp) / f"{inst.name}-{k}.parquet"
                write_trip(tl, path)
                outcome = UploadOutcome(f"{row['name']} trip {k}", *upload_file(client, base, row["id"], path))
                outcomes.append(outcome)
                if on_trip:
                    on_trip(row["name"], k, outcome)
    return outcomes


def demo_admin_key(settings) -> str:
    """A new admin key of tenant ``demo`` (``serve --demo``: the tenant's first key)."""
    from app.core.db import make_engine, make_sessionmaker, session_scope
    from app.services.tenants import create_key

    engine = make_engine(settings)
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            _, key = create_key(s, "demo", "admin", label="serve --demo")
    finally:
        engine.dispose()
    return key
