"""Real lifts for the service tests: ``liftcore.physics.mismatch.DrawnLift`` (parameters and sensors
within the tolerances, own mu_eq per segment, background joint misalignments, loads reported with a
+-2 % error, a drifting magnet temperature), under the name the tests use; and issue 12's protocol
driven through the HTTP API (:func:`run_lift`), shared by tests/app/test_real_lifts_http.py and
``benchmarks/real_lifts.py --http``.

The protocol, per drawn lift: an installation in baseline mode and one with the old absolute rule
(10 N in 3 of 5, the defaults); each gets the lift's two commissioning round trips (empty and
rated), a calibration job from them and, when its verdict allows, the version activated (which
starts a fresh baseline); then the same service trips (alternating up and down over the full
travel, loads 0..rated read by a +-2 % weighing device, reported as a controller would:
``DrawnLift.service_trip``): ``learn`` trips, during which the baseline learns, and ``healthy``
trips, during which every alarm raised is a false alarm. Then, on the baseline installation only
(or a fork of the service per size, see :class:`Service`), a misalignment at one joint of the
cabin's right rail for ``faulty`` trips: found when an alarm is open within ``tolerance_m``
of the joint; the alarms raised are counted over all of those trips.
"""

from __future__ import annotations

import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from liftcore.physics.mismatch import FLUX_PER_KELVIN, DrawnLift

RealLift = DrawnLift

__all__ = ["FLUX_PER_KELVIN", "RealLift", "Api", "Service", "run_lift", "TOLERANCE_M", "ABSOLUTE_RULE"]

TOLERANCE_M = {"test-bench": 0.10}  # issue 12: where the one alarm must be; any full-size lift 0.5 m
FULL_SIZE_TOLERANCE_M = 0.50
ABSOLUTE_RULE = {"mode": "absolute", "threshold_n": 10.0, "k": 3, "n": 5}  # the old rule, its defaults
DEVICE_TOLERANCE = 0.02  # the load-weighing device: +-2 % of rated


@dataclass
class Api:
    """The HTTP side: a client, tenant A's admin/uploader/viewer headers, and how to run the queued jobs."""

    client: object
    admin: dict
    uploader: dict
    viewer: dict
    drain: Callable[[], int]

    def create(self, name: str, preset: str, alarms: dict, lift_type: int | None = None) -> int:
        """An installation of ``preset``, or (``lift_type``) of one of the tenant's lift types."""
        body = {"name": name, "alarms": alarms, **({"lift_type": lift_type} if lift_type else {"preset": preset})}
        r = self.client.post("/api/v1/installations", json=body, headers=self.admin)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def lift_type(self, toml_text: str) -> int:
        """A lift type of the tenant from a datasheet file's text: its id."""
        r = self.client.post("/api/v1/lift-types", json={"toml": toml_text}, headers=self.admin)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def upload(self, iid: int, log) -> dict:
        from liftcore.trip.codecs import write_trip_bytes

        r = self.client.post(f"/api/v1/installations/{iid}/trips", content=write_trip_bytes(log, "parquet"),
                             headers={**self.uploader, "Content-Type": "application/vnd.apache.parquet"})
        assert r.status_code == 202, r.text
        return r.json()

    def calibrate(self, iid: int, commissioning) -> dict:
        """Upload the commissioning trips, calibrate from them, activate the version when its verdict
        allows: the calibration's version summary (``active`` says whether it was activated)."""
        ids = [self.upload(iid, log)["trip_id"] for log in commissioning]
        self.drain()
        r = self.client.post(f"/api/v1/installations/{iid}/calibrations", json={"trip_ids": ids}, headers=self.admin)
        assert r.status_code == 202, r.text
        self.drain()
        cal = self.client.get(f"/api/v1/installations/{iid}/calibrations/{r.json()['id']}", headers=self.viewer).json()
        assert cal["job"]["status"] == "done", cal
        version = cal["twin_version"]
        if version["activatable"]:
            r = self.client.post(f"/api/v1/installations/{iid}/twins/{version['version']}/activate", headers=self.admin)
            assert r.status_code == 200, r.text
            version = r.json()
        return version

    def alarms(self, iid: int, status: str | None = None) -> list[dict]:
        params = {"installation_id": iid, "limit": 1000, **({"status": status} if status else {})}
        r = self.client.get("/api/v1/alarms", params=params, headers=self.viewer)
        assert r.status_code == 200, r.text
        return r.json()

    def baseline(self, iid: int) -> dict:
        return self.client.get(f"/api/v1/installations/{iid}/baseline", headers=self.viewer).json()


class Service:
    """The service in this process on its own SQLite database (for the script): migrated, keys made,
    jobs run by draining the queue. :meth:`fork` copies its database and files into a second
    service, so several faults can start from the same healthy state."""

    def __init__(self, root: Path | None = None, _copy_of: "Service | None" = None):
        warnings.filterwarnings("ignore", message=".*httpx2.*")
        from fastapi.testclient import TestClient

        from app.core.db import migrate
        from app.core.settings import Settings
        from app.main import create_app

        self.root = Path(root or tempfile.mkdtemp(prefix="liftmon-real-lifts-"))
        db = self.root / "liftmon.db"
        if _copy_of is not None:
            for suffix in ("", "-wal", "-shm"):  # SQLite's write-ahead log, when it keeps one
                if (_copy_of.root / f"liftmon.db{suffix}").exists():
                    shutil.copy(_copy_of.root / f"liftmon.db{suffix}", self.root / f"liftmon.db{suffix}")
            shutil.copytree(_copy_of.root / "data", self.root / "data")
        else:
            migrate(f"sqlite:///{db}")
        self.settings = Settings(data_dir=self.root / "data", database_url=f"sqlite:///{db}", job_subprocess=False)
        self.app = create_app(self.settings)
        self._client = TestClient(self.app)
        self._client.__enter__()
        from app.jobs import runner

        queue = self.app.state.liftmon.queue
        queue.context = runner.JobContext.create(self.settings)
        self.queue = queue
        self.keys = dict(_copy_of.keys) if _copy_of is not None else self._make_keys()
        self.api = Api(self._client, self.keys["admin"], self.keys["uploader"], self.keys["viewer"], queue.drain)

    def _make_keys(self) -> dict:
        from app.core.db import make_engine, make_sessionmaker, session_scope
        from app.services.tenants import create_key

        engine = make_engine(self.settings)
        out = {}
        with session_scope(make_sessionmaker(engine)) as s:
            for role in ("admin", "uploader", "viewer"):
                out[role] = {"X-API-Key": create_key(s, "A", role)[1]}
        engine.dispose()
        return out

    def fork(self) -> "Service":
        return Service(Path(tempfile.mkdtemp(prefix="liftmon-real-lifts-")), _copy_of=self)

    def close(self) -> None:
        self.queue.context.engine.dispose()
        self._client.__exit__(None, None, None)
        shutil.rmtree(self.root, ignore_errors=True)


@dataclass
class LiftRun:
    """What one drawn lift did through the API (see :func:`run_lift`)."""

    preset: str
    seed: int
    activated: dict  # installation -> whether its calibration was activated
    learning_after_learn_trips: bool
    false_alarms: dict  # "learned_baseline", "absolute_rule", "absolute_rule_during_learning", heights
    joint_m: float
    faults: list[dict] = field(default_factory=list)
    seconds_per_trip: float = 0.0
    refusal: list = field(default_factory=list)  # why a calibration was not activated (the preset kept)

    @property
    def smallest_found_mm(self) -> float | None:
        found = [f["size_mm"] for f in self.faults if f["found_after_trips"] is not None and f["alarms_raised"] == 1]
        return min(found) if found else None

    def to_dict(self) -> dict:
        return {**self.__dict__, "smallest_found_mm": self.smallest_found_mm}


def run_lift(api: Api, preset: str, seed: int, *, learn: int = 20, healthy: int = 50, faulty: int = 5,
             sizes=(1.0,), fork: Callable[[], Api] | None = None, absolute: bool = True,
             rail: str = "cabin-right", joint_index: int | None = None,
             on_trip: Callable[[str, int, int], None] | None = None, log=print,
             mix: dict[str, float] | None = None, via_lift_type: bool = False,
             passengers: bool = False) -> LiftRun:
    """Issue 12's protocol for one drawn lift through ``api`` (module docstring). ``fork``: an Api on
    a copy of the service after the healthy trips, one per size (without it the sizes run one after
    another on the same installation, each at its own joint, and only the first is meaningful).
    ``on_trip(phase, trip index, open alarms of the baseline installation)`` lets a test assert per trip.

    ``mix`` (issue 23): the service trips are a lift's day instead of the full travel, planned from the
    seed with these pattern weights (``liftcore.physics.trip_patterns``: floor-to-floor, re-levelling
    moves, inspection travel, interrupted trips); with a misalignment the trips then run until
    ``faulty`` of them crossed the joint (a shoe level passed it; at most six times as many), and
    "found after" counts crossing trips.

    ``via_lift_type`` (issue 24): the installations are created from a lift type the tenant posts, the
    shipped datasheet of ``preset`` (for the two presets written in code, a model within 0.5 % of the
    one the lift is drawn around), instead of naming the preset.

    ``passengers`` (with ``mix``): each trip's load placed as passengers stand
    (``trip_patterns.passenger_offset``), not at the car's centre; the upload does not say where."""
    from liftcore.physics import datasheet, trip_patterns

    lift = DrawnLift.draw(preset, seed)
    stops = trip_patterns.landings(lift.params)
    service_rng = np.random.default_rng([seed, 1])
    if passengers and mix is None:
        raise ValueError("passengers: the loads are placed on the trips of a mix (give mix)")

    def service_trip(k: int, faults=()):
        if mix is None:
            return lift.service_trip(k, up=k % 2 == 0, faults=faults, device_tolerance=DEVICE_TOLERANCE), None
        plan = trip_patterns.plan_trip(service_rng, lift.params, stops, mix)
        if passengers:
            plan, = trip_patterns.with_passenger_positions([plan], lift.params, seed * 100_000 + k)
        return trip_patterns.trip_log(lift, plan, k, faults), plan

    names = {"learned": {}, **({"absolute": ABSOLUTE_RULE} if absolute else {})}
    type_id = None
    if via_lift_type:
        text = (datasheet.LIFT_TYPES_DIR / f"{preset}.toml").read_text()
        type_id = api.lift_type(text.replace(f'name = "{preset}"', f'name = "{preset}-{seed}-type"', 1))
    iids = {name: api.create(f"{preset}-{seed}-{name}", preset, rule, type_id) for name, rule in names.items()}
    commissioning = lift.commissioning()
    versions = {name: api.calibrate(iid, commissioning) for name, iid in iids.items()}
    activated = {name: bool(v["active"]) for name, v in versions.items()}
    for name, iid in iids.items():  # an activated version starts a fresh baseline (commissioning trips not in it)
        assert not activated[name] or api.baseline(iid)["directions"] == [], f"{name}: the baseline was kept"
    k, seconds = 0, []
    abs_during_learning = 0
    learned_before = 0
    for phase, n_trips in (("learn", learn), ("healthy", healthy)):
        for _ in range(n_trips):
            t0 = time.perf_counter()
            trip, _ = service_trip(k)
            for iid in iids.values():
                api.upload(iid, trip)
            assert api.drain() == len(iids)
            seconds.append(time.perf_counter() - t0)
            if on_trip is not None:
                on_trip(phase, k, len(api.alarms(iids["learned"], "open")))
            k += 1
        if phase == "learn":
            learning = bool(api.baseline(iids["learned"])["learning"])
            learned_before = len(api.alarms(iids["learned"]))
            abs_during_learning = len(api.alarms(iids["absolute"])) if absolute else 0
    learned_all = api.alarms(iids["learned"])
    false = {"learned_baseline": len(learned_all) - learned_before,
             "learned_baseline_during_learning": learned_before,
             "heights_m": sorted(round(a["height_m"], 3) for a in learned_all)}
    if absolute:
        false["absolute_rule"] = len(api.alarms(iids["absolute"])) - abs_during_learning
        false["absolute_rule_during_learning"] = abs_during_learning
    seconds.sort()
    refusal = sorted({r for v in versions.values() for r in v["refusal"]})
    run = LiftRun(preset, seed, activated, learning, false, 0.0, seconds_per_trip=seconds[len(seconds) // 2],
                  refusal=refusal)
    log(f"  {preset} seed {seed}: calibration activated {activated}"
        + (f" (refused: {'; '.join(refusal)})" if refusal else "") + f"; baseline learning after {learn} trips: "
        f"{learning}; {healthy} healthy trips: learned baseline {false['learned_baseline']} alarms"
        + (f", absolute rule {false['absolute_rule']} (+{abs_during_learning} during learning)" if absolute else "")
        + f"; {run.seconds_per_trip:.1f} s per trip (all installations)")

    from liftcore.physics.rails import JointMisalignment

    joints = [float(j) for j in lift.params.cabin_rails.joints]
    run.joint_m = joints[(seed if joint_index is None else joint_index) % len(joints)]
    tol = TOLERANCE_M.get(preset, FULL_SIZE_TOLERANCE_M)
    for i, size in enumerate(sizes):
        target = fork() if fork is not None else api
        joint = run.joint_m if fork is not None else joints[(seed + i) % len(joints)]
        iid = iids["learned"]
        before = {a["id"] for a in target.alarms(iid)}
        fault = JointMisalignment(joint, float(size), rail)
        found, new = None, []
        offsets = (-lift.params.cabin.shoe_half_spacing, lift.params.cabin.shoe_half_spacing)
        # all ``faulty`` (crossing) trips, not only until found: the one alarm must stay one while both
        # directions see the defect
        j = crossing = 0
        while crossing < faulty and j < (faulty if mix is None else 6 * faulty):
            kk = k + j
            trip, plan = service_trip(kk, (fault,))
            j += 1
            crossing += plan is None or trip_patterns.crosses(plan, joint, offsets)
            target.upload(iid, trip)
            assert target.drain() == 1
            new = [a for a in target.alarms(iid) if a["id"] not in before]
            if found is None and any(abs(a["height_m"] - joint) <= tol for a in new):
                found = crossing
        row = {"size_mm": float(size), "joint_m": joint, "found_after_trips": found, "alarms_raised": len(new),
               "heights_m": [round(a["height_m"], 3) for a in new],
               "height_error_m": min((round(abs(a["height_m"] - joint), 3) for a in new), default=None),
               "deviation_spreads": [a.get("deviation_spreads") for a in new],
               "misalignment_mm": [a.get("misalignment_mm") for a in new]}
        run.faults.append(row)
        log(f"    {size:g} mm at {joint:g} m: "
            + (f"found after {found} trip(s), alarms at {row['heights_m']} (error {row['height_error_m']} m, "
               f"estimated {row['misalignment_mm']} mm)" if found else
               f"not found in {faulty} trips (alarms at {row['heights_m']})"))
    return run
