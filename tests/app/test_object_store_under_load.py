"""Issue 26's durability check: the pipeline on PostgreSQL + Redis + an S3 protocol server (moto's, its
own process), the API process and the worker processes each in a working directory of its own, sharing
no file. Trips are uploaded while worker processes are SIGKILLed (restarted at once) and the object
store is taken away and brought back once (its proxy cut: every connection dropped and refused, then
restored). At the end: every accepted trip analysed once (one done job, one set of KPIs and profiles),
every raw object present with its checksum, nothing quarantined, no temp file left in any process's
directory.

The suite runs a reduced size; the issue's is ``LIFTMON_S3_FAULT_TRIPS=500 LIFTMON_S3_FAULT_KILLS=5``.
"""

from __future__ import annotations

import hashlib
import os
import random
import time
import uuid
from collections import Counter

import pytest
from sqlalchemy import func, select

from app.core.db import session_scope
from app.models import Job, Trip, TripKpi, TripProfile
from app.services import rawstore
from app.services.tenants import create_key
from tests.app.factories import trip_log
from tests.app.processes import kill_all, service_processes, wait_for
from tests.app.proxy import Proxy
from tests.app.test_fairness import queue_settings  # noqa: F401 - the fixture
from tests.app.test_faults_under_load import WORKERS, Fleet, upload_under_faults
from tests.app.test_object_store import CREDENTIALS, s3_port  # noqa: F401 - the fixture

TRIPS = int(os.environ.get("LIFTMON_S3_FAULT_TRIPS", "120"))
KILLS = int(os.environ.get("LIFTMON_S3_FAULT_KILLS", "5"))
OUTAGE_S = 3.0


class SeparateFleet(Fleet):
    """The API and each worker with a data directory of its own (they share the database, the queue
    and the bucket, nothing on disk)."""

    def __init__(self, settings, logs, dirs):
        super().__init__(settings, logs)
        self.dirs = dirs

    def _start(self, argv, name):
        env = self.env
        self.env = {**env, "LIFTMON_DATA_DIR": str(self.dirs[name])}
        try:
            return super()._start(argv, name)
        finally:
            self.env = env


def test_s3_pipeline_survives_killed_workers_and_a_store_outage(queue_settings, sessions, tmp_path, s3_port,  # noqa: F811
                                                               backend, monkeypatch):
    if backend != "postgresql":
        pytest.skip("the scale-out configuration: PostgreSQL + Redis + the object store")
    for k, v in CREDENTIALS.items():
        monkeypatch.setenv(k, v)
    bucket = f"liftmon-load-{uuid.uuid4().hex[:10]}"
    rawstore._s3_client(f"http://127.0.0.1:{s3_port}").create_bucket(Bucket=bucket)
    proxy = Proxy("127.0.0.1", s3_port)
    dirs = {"api": tmp_path / "api", **{f"worker-{k}": tmp_path / f"worker-{k}" for k in range(WORKERS)}}
    settings = queue_settings.model_copy(update={"storage_url": f"s3://{bucket}/raw",
                                                 "s3_endpoint_url": f"http://127.0.0.1:{proxy.port}"})
    fleet = SeparateFleet(settings, tmp_path, dirs)
    fleet.env.update({"LIFTMON_STORAGE_URL": settings.storage_url, "LIFTMON_S3_ENDPOINT_URL": settings.s3_endpoint_url,
                      "LIFTMON_STORAGE_RETRY_AFTER_S": "1", **CREDENTIALS})
    with session_scope(sessions) as s:
        _, key = create_key(s, "s3-load", "admin")
    template = trip_log("s3-fault")
    uids = [f"s3-fault-{k:05d}" for k in range(TRIPS)]
    rng = random.Random(26)
    t0 = time.monotonic()
    try:
        outage_at = rng.randrange(1, KILLS + 1)

        def outage(n: int) -> None:
            if n == outage_at:  # the store goes away mid-run: uploads get 503 and retry, workers wait
                proxy.cut()
                time.sleep(OUTAGE_S)
                proxy.restore()
        inst, accepted = upload_under_faults(fleet, key, "s3-load", template, uids, rng, KILLS, outage)

        def settled():
            with sessions() as s:
                return s.scalar(select(func.count()).select_from(Job).where(Job.status.in_(("queued", "running")))) == 0
        wait_for(settled, 60 + TRIPS * 0.5, "every job to be done")
        took = time.monotonic() - t0
        # an upload stored, then answered 503 as the store went (its row not written, its removal failed)
        # and sent again leaves a copy no row refers to: the orphan sweep, once it is old enough, removes it
        from app.jobs.reconciler import sweep_orphan_files

        swept = sweep_orphan_files(sessions, settings, now=time.time() + settings.orphan_age_s + 60)
        assert swept["quarantined"] == 0, swept
    finally:
        fleet.stop()
        for d in dirs.values():
            kill_all(service_processes(-1, f"LIFTMON_DATA_DIR={d}"))
        proxy.close()

    with sessions() as s:
        trips = {t.trip_uid: t for t in s.scalars(select(Trip).where(Trip.installation_id == inst))}
        jobs = Counter(s.scalars(select(Job.trip_id)))
        status = Counter(s.scalars(select(Job.status)))
        kpis = Counter(s.scalars(select(TripKpi.trip_id)))
        profiles = Counter(s.execute(select(TripProfile.trip_id, TripProfile.direction, TripProfile.height_basis)).all())
        failed = list(s.execute(select(Job.id, Job.attempts, Job.error).where(Job.status != "done")).all())
    client = rawstore._s3_client(f"http://127.0.0.1:{s3_port}")
    objects = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket):
        for o in page.get("Contents", []):
            objects[o["Key"]] = hashlib.sha256(client.get_object(Bucket=bucket, Key=o["Key"])["Body"].read()).hexdigest()
    print(f"object store under load: {len(accepted)} trips accepted, {fleet.kills} worker SIGKILLs, one "
          f"{OUTAGE_S:g} s store outage, all done in {took:.1f} s; jobs {dict(status)}; {len(objects)} objects; "
          f"sweep {swept}")
    assert set(accepted) == set(uids) and set(trips) == set(accepted)
    assert status == {"done": len(trips)}, failed[:5]
    assert all(jobs[t.id] == 1 for t in trips.values())
    assert all(kpis[t.id] == 1 for t in trips.values()) and set(profiles.values()) == {1}
    # every raw object there, with its checksum; nothing else (no orphan, nothing quarantined)
    assert objects == {f"raw/{t.storage_path}": t.sha256 for t in trips.values()}
    for name, d in dirs.items():  # no process kept a trip file or a temp file on its own disk
        left = [p for p in d.rglob("*") if p.is_file() and (p.name.startswith(("upload-", "fetch-")) or "trips" in p.parts)]
        assert not left, (name, left[:5])
