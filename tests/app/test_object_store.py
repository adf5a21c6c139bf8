"""Raw trips in an S3-compatible object store, against a real S3 protocol server on loopback (moto's
server mode, its own process, started here), reached through a proxy whose plug can be pulled: an
upload is stored as an object (and analysed from it, the data directory holding no trip file); an
outage of the store answers 503 with Retry-After and stores nothing; a body damaged on its way is
not referenced; the orphan sweep and re-ingest work on the bucket; a configuration that cannot work
fails at start naming the setting."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import uuid

import pytest
from sqlalchemy import select

from app.models import Job, Trip
from app.services import rawstore
from tests.app.factories import CTYPE, trip_bytes
from tests.app.proxy import Proxy

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "liftmon-test", "AWS_SECRET_ACCESS_KEY": "liftmon-test-secret",
               "AWS_DEFAULT_REGION": "us-east-1"}


def _free_port() -> int:
    with contextlib.closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _moto_server(**env):
    import os

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, **env})
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto's S3 server did not start") from None
                time.sleep(0.1)
        yield port
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="module")
def s3_port():
    with _moto_server() as port:
        yield port


@pytest.fixture
def s3(s3_port, monkeypatch):
    """A fresh bucket, reached through a proxy (``proxy.cut()``: the store is gone)."""
    for k, v in CREDENTIALS.items():
        monkeypatch.setenv(k, v)
    proxy = Proxy("127.0.0.1", s3_port)
    bucket = f"liftmon-{uuid.uuid4().hex[:12]}"
    direct = rawstore._s3_client(f"http://127.0.0.1:{s3_port}")
    direct.create_bucket(Bucket=bucket)
    yield {"proxy": proxy, "bucket": bucket, "client": direct, "endpoint": f"http://127.0.0.1:{proxy.port}"}
    proxy.close()


@pytest.fixture
def settings(settings, s3):
    return settings.model_copy(update={"storage_url": f"s3://{s3['bucket']}/raw", "s3_endpoint_url": s3["endpoint"],
                                       "storage_retry_after_s": 7})


def _objects(s3, prefix="raw/") -> dict[str, bytes]:
    c = s3["client"]
    keys = [o["Key"] for o in c.list_objects_v2(Bucket=s3["bucket"], Prefix=prefix).get("Contents", [])]
    return {k: c.get_object(Bucket=s3["bucket"], Key=k)["Body"].read() for k in keys}


def _upload(client, keys, iid, body, trip_id=None):
    return client.post(f"/api/v1/installations/{iid}/trips", content=body, params={"trip_id": trip_id} if trip_id else {},
                       headers={**keys["a_uploader"], "Content-Type": CTYPE["parquet"]})


def test_an_upload_is_an_object_and_the_worker_reads_only_the_store(client, keys, installation, worker, s3, settings,
                                                                      sessions):
    body = trip_bytes(trip_id="s3-0")
    r = _upload(client, keys, installation["id"], body)
    assert r.status_code == 202, r.text
    objects = _objects(s3)
    assert list(objects.values()) == [body]
    (key,) = objects
    with sessions() as s:
        trip = s.scalar(select(Trip))
        assert key == f"raw/{trip.storage_path}" and trip.storage_path.startswith("trips/")
    assert not (settings.data_dir / "trips").exists()  # nothing on the API host's disk
    assert worker.drain() == 1
    with sessions() as s:
        assert [j.status for j in s.scalars(select(Job))] == ["done"]
    assert not list(settings.tmp_dir.glob("fetch-*"))  # the worker's copy for the analysis is gone
    raw = client.get(f"/api/v1/installations/{installation['id']}/trips/{r.json()['trip_id']}/raw",
                     headers=keys["a_viewer"])
    assert raw.status_code == 200 and raw.content == body


def test_a_store_outage_answers_503_with_retry_after_and_stores_nothing(client, keys, installation, s3, sessions):
    body = trip_bytes(trip_id="s3-outage")
    s3["proxy"].cut()
    r = _upload(client, keys, installation["id"], body)
    assert r.status_code == 503 and r.headers["Retry-After"] == "7", r.text
    assert "store" in r.json()["detail"]
    with sessions() as s:
        assert s.scalar(select(Trip)) is None
    assert _objects(s3) == {}
    s3["proxy"].restore()
    r = _upload(client, keys, installation["id"], body)
    assert r.status_code == 202, r.text
    with sessions() as s:
        assert len(list(s.scalars(select(Trip)))) == 1
    assert list(_objects(s3).values()) == [body]


def test_a_body_damaged_on_its_way_is_never_referenced(client, keys, installation, s3, sessions):
    body = trip_bytes(trip_id="s3-damaged")
    proxy = s3["proxy"]
    proxy.cut()  # the pooled connections go: the next request opens the damaging one
    proxy.corrupt_at = 4000  # past the request's headers, inside the body
    proxy.restore()
    r = _upload(client, keys, installation["id"], body)
    assert r.status_code == 503 and "damaged" in r.json()["detail"], r.text
    with sessions() as s:
        assert s.scalar(select(Trip)) is None
    assert _objects(s3) == {}  # the damaged object was deleted again
    r = _upload(client, keys, installation["id"], body)
    assert r.status_code == 202, r.text
    assert list(_objects(s3).values()) == [body]


def test_orphan_sweep_quarantines_in_the_bucket_and_reingest_brings_it_back(installation, s3, settings, sessions):
    from app.jobs.reconciler import reingest_quarantined, sweep_orphan_files
    from app.models import Installation

    body = trip_bytes(trip_id="s3-orphan")
    with sessions() as s:
        tenant = s.get(Installation, installation["id"]).tenant_id
    orphan = f"raw/trips/{tenant}/{installation['id']}/{'0' * 64}-abc.parquet"
    s3["client"].put_object(Bucket=s3["bucket"], Key=orphan, Body=body)
    counts = sweep_orphan_files(sessions, settings, now=time.time() + settings.orphan_age_s + 60)
    assert counts["quarantined"] == 1
    objects = _objects(s3)
    assert list(objects) == [orphan.replace("raw/trips/", "raw/quarantine/")] and objects[list(objects)[0]] == body
    assert sweep_orphan_files(sessions, settings, now=time.time() + settings.orphan_age_s + 60)["quarantined"] == 0
    assert reingest_quarantined(sessions, None, settings) == {"reingested": 1, "already_stored": 0, "kept": 0}
    with sessions() as s:
        (trip,) = s.scalars(select(Trip))
        assert trip.trip_uid == "s3-orphan"
    objects = _objects(s3)
    assert list(objects) == [f"raw/{trip.storage_path}"] and list(objects.values()) == [body]


def test_a_store_that_cannot_work_fails_at_start_naming_the_setting(settings, s3, s3_port):
    from fastapi.testclient import TestClient

    from app.main import create_app

    cases = [({"storage_url": "ftp://bucket/raw"}, "LIFTMON_STORAGE_URL: unknown scheme 'ftp'"),
             ({"storage_url": "s3:///raw"}, "names no bucket"),
             ({"storage_url": "s3://liftmon-no-such-bucket/raw"}, "bucket 'liftmon-no-such-bucket' does not exist"),
             ({"s3_endpoint_url": f"http://127.0.0.1:{_free_port()}"}, "AWS_ENDPOINT_URL: cannot reach")]
    for change, message in cases:
        bad = settings.model_copy(update=change)
        with pytest.raises(rawstore.StoreMisconfigured, match=message):
            rawstore.check(bad)
    with pytest.raises(rawstore.StoreMisconfigured, match="does not exist"):
        with TestClient(create_app(settings.model_copy(update=dict(cases[2][0])))):
            pass
    # a server that checks credentials (moto's, after its first unauthenticated action: the bucket)
    with _moto_server(INITIAL_NO_AUTH_ACTION_COUNT="1") as port:
        rawstore._s3_client(f"http://127.0.0.1:{port}").create_bucket(Bucket="liftmon-auth")
        bad = settings.model_copy(update={"storage_url": "s3://liftmon-auth/raw",
                                          "s3_endpoint_url": f"http://127.0.0.1:{port}"})
        with pytest.raises(rawstore.StoreMisconfigured, match="AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY"):
            rawstore.check(bad)


def test_a_worker_waits_for_the_store_without_spending_attempts(client, keys, installation, worker, s3, settings,
                                                                sessions):
    from sqlalchemy import update

    from app.jobs.reconciler import reconcile

    r = _upload(client, keys, installation["id"], trip_bytes(trip_id="s3-wait"))
    assert r.status_code == 202
    s3["proxy"].cut()
    for _ in range(3):  # more outages than the job has attempts
        assert worker.drain() == 1
        with sessions() as s:
            job = s.scalar(select(Job))
            assert (job.status, job.attempts) == ("queued", 0) and "waiting for the raw-trip store" in job.error
            s.execute(update(Job).values(not_before=None))  # its wait is over
            s.commit()
        reconcile(sessions, worker, settings)
    s3["proxy"].restore()
    assert worker.drain() == 1
    with sessions() as s:
        job = s.scalar(select(Job))
        assert (job.status, job.attempts) == ("done", 1)


def test_retention_deletes_the_expired_objects_and_keeps_the_rest(client, keys, installation, worker, s3, settings,
                                                                  sessions):
    import datetime as dt

    from sqlalchemy import update

    from app.models import utcnow
    from app.services import retention

    ids = [_upload(client, keys, installation["id"], trip_bytes(trip_id=f"s3-ret-{k}")).json()["trip_id"]
           for k in range(3)]
    worker.drain()
    with sessions() as s:
        s.execute(update(Trip).where(Trip.id == ids[0]).values(created_at=utcnow() - dt.timedelta(days=120)))
        s.commit()
        paths = {t.id: f"raw/{t.storage_path}" for t in s.scalars(select(Trip))}
    # the installation's alarms (absolute rule) rest on its recent trips: keep the old one out of them
    with sessions() as s:
        from app.models import Alarm

        s.execute(update(Alarm).values(status="resolved"))
        s.commit()
    assert retention.sweep(sessions, settings)["expired"] == 1
    assert set(_objects(s3)) == {paths[ids[1]], paths[ids[2]]}
    usage = client.get("/api/v1/storage", headers=keys["a_viewer"]).json()
    assert (usage["store"], usage["raw_files"], usage["expired_files"]) == ("s3", 2, 1)


def _other_host(settings, tmp_path, name):
    """The same service settings with a data directory of its own (another host)."""
    return settings.model_copy(update={"data_dir": tmp_path / name})


def test_a_study_a_worker_ran_elsewhere_is_read_by_the_api(settings, s3, tmp_path):
    import json

    from app.services import studies

    worker = _other_host(settings, tmp_path, "worker-host")
    out = studies.tenant_dir(worker.data_dir, 7) / "quick"
    out.mkdir(parents=True)
    (out / "results.json").write_text(json.dumps({"preset": "test-bench", "pairs": []}))
    rawstore.publish(worker, out / "results.json")
    api = _other_host(settings, tmp_path, "api-host")
    assert studies.names(api.data_dir, 7) == []  # nothing on the API host's disk
    assert studies.names(api.data_dir, 7, api) == ["quick"]
    path = studies.results_path(api.data_dir, 7, "quick", api)
    assert path is not None and json.loads(path.read_text())["preset"] == "test-bench"
    assert studies.results_path(api.data_dir, 8, "quick", api) is None  # another tenant's


def test_a_twin_fmu_uploaded_to_the_api_is_checked_and_run_by_a_worker_elsewhere(client, keys, installation, app,
                                                                                 settings, s3, tmp_path, sessions):
    """The API (its data directory) takes the FMU; the check job and the trip's analysis run in a worker
    with a data directory of its own: the FMU, its version and the pointer to it travel through the bucket."""
    import base64
    import shutil

    pytest.importorskip("fmpy")
    if shutil.which("gcc") is None:
        pytest.skip("no C compiler (gcc)")
    from app.jobs import runner
    from app.models import TripProfile
    from app.services import twin_fmus
    from liftcore.fmi import export, sandbox

    try:
        sandbox.require(False)
    except sandbox.SandboxUnavailable as exc:
        pytest.skip(f"no FMU sandbox here: {exc}")
    from tests.app.factories import LOW, upload

    worker_settings = _other_host(settings, tmp_path, "worker-host")
    queue = app.state.liftmon.queue
    queue.context = runner.JobContext.create(worker_settings)
    path = export.export_fmu(tmp_path / "inst.fmu", "twin", "test-bench", start_height=LOW, load_kg=10.0,
                             kind="cs", rate_hz=500.0).path
    url = f"/api/v1/installations/{installation['id']}/twin-fmu"
    r = client.put(url, json={"fmu_base64": base64.b64encode(path.read_bytes()).decode()}, headers=keys["a_admin"])
    assert r.status_code == 202, r.text
    assert queue.drain() == 1
    check = client.get(r.json()["url"], headers=keys["a_admin"]).json()
    assert check["verdict"] == "passed", check
    assert not (settings.data_dir / "twin_fmus" / str(installation["id"]) / "v1").exists()  # not on the API host
    twin_fmus._current_read.clear()  # the API's copy of the pointer is read again at once
    assert client.get(url, headers=keys["a_viewer"]).json()["version"] == 1  # read through the bucket
    trip = upload(client, installation["id"], keys["a_uploader"], trip_id="fmu-elsewhere").json()
    assert queue.drain() == 1
    with sessions() as s:
        metas = [p.meta.get("twin") for p in s.scalars(select(TripProfile).where(TripProfile.trip_id == trip["trip_id"]))]
    assert metas and all(m.startswith("fmu v1 ") for m in metas), metas
    assert not (settings.data_dir / "trips").exists() and not (worker_settings.data_dir / "trips").exists()
