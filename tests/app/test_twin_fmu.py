"""PUT/GET/DELETE /installations/{id}/twin-fmu: an installation's own FMU as its twin (issue 15).

Admin only; checked on upload (FMI 2.0 zip, platform binary, mapping, fmpy validation, the
analysis' outputs, a smoke run in a limited child process); versioned; the worker's analysis
config then carries it. On SQLite and PostgreSQL.
"""

import base64
import json
import shutil
from pathlib import Path

import pytest

pytest.importorskip("fmpy")
if shutil.which("gcc") is None:
    pytest.skip("no C compiler (gcc)", allow_module_level=True)

from app.services import twin_fmus  # noqa: E402
from tests.liftcore import test_fmu_import as fixtures  # noqa: E402  (the rope-and-cabin FMU built from C)


@pytest.fixture(scope="module")
def twin_fmu_b64(tmp_path_factory):
    from liftcore.fmi import export

    path = tmp_path_factory.mktemp("fmu") / "bench.fmu"
    export.export_fmu(path, "twin", "test-bench", start_height=0.35, kind="cs")
    return base64.b64encode(path.read_bytes()).decode()


@pytest.fixture(scope="module")
def crash_b64(tmp_path_factory):
    path = fixtures.build_rope_cabin(tmp_path_factory.mktemp("crash") / "crash.fmu", defines=["FAULT_CRASH"])
    return base64.b64encode(path.read_bytes()).decode()


def _put(client, worker, url, body, headers):
    """PUT the FMU (202 and its check job), run the check, return the check as the API reads it."""
    r = client.put(url, json=body, headers=headers)
    assert r.status_code == 202, r.text
    check = r.json()
    assert check["status"] == "queued" and check["verdict"] is None and check["url"].endswith(f"/{check['job_id']}")
    assert worker.drain() == 1
    return client.get(check["url"], headers=headers).json()


def test_upload_version_read_revert(client, keys, installation, settings, worker, twin_fmu_b64, crash_b64):
    url = f"/api/v1/installations/{installation['id']}/twin-fmu"
    assert client.get(url, headers=keys["a_viewer"]).status_code == 404  # native twin
    body = {"fmu_base64": twin_fmu_b64}
    assert client.put(url, json=body, headers=keys["a_viewer"]).status_code == 403
    assert client.put(url, json=body, headers=keys["a_uploader"]).status_code == 403
    assert client.put(url, json=body, headers=keys["b_admin"]).status_code == 404  # another tenant's
    check = _put(client, worker, url, body, keys["a_admin"])
    assert check["status"] == "done" and check["verdict"] == "passed" and check["version"] == 1, check["reasons"]
    v1 = client.get(url, headers=keys["a_viewer"]).json()
    assert v1["version"] == 1 and v1["kind"] == "cs" and "f_fric_cw" in v1["outputs"] and "completed" in v1["smoke"]
    entry = twin_fmus.twin_fmu_config(settings, installation["id"])
    assert Path(entry.path).is_file() and entry.version == 1 and entry.mapping is None
    assert entry.unsandboxed is False
    # refused at once, before any job: not base64, not a zip, no model description
    for bad, message in (({"fmu_base64": "%%%"}, "not valid base64"),
                         ({"fmu_base64": base64.b64encode(b"PK junk").decode()}, "not a zip archive"),
                         ({"fmu_base64": "UEsFBgAAAAAAAAAAAAAAAAAAAAAAAA=="}, "no modelDescription.xml")):
        r = client.put(url, json=bad, headers=keys["a_admin"])
        assert r.status_code == 422, r.text
        assert message in json.dumps(r.json()), r.json()
    # refused by the check job in the sandbox, with the reason; version 1 stays current
    for bad, message in (({"fmu_base64": crash_b64, "mapping": {**fixtures.MAPPING, "outputs": {
                             **fixtures.MAPPING["outputs"], "f_fric_cw": "guide.F"}}},
                          "smoke run failed: the FMU crashed (segmentation fault)"),
                         ({"fmu_base64": crash_b64, "mapping": fixtures.MAPPING}, "gives no f_fric_cw"),
                         ({"fmu_base64": twin_fmu_b64, "mapping": {"outputs": {"z_cabin": "nope"}}},
                          "no such variable")):
        check = _put(client, worker, url, bad, keys["a_admin"])
        assert check["status"] == "done" and check["verdict"] == "refused" and check["version"] is None, check
        assert message in " ".join(check["reasons"]), check
    assert client.get(url, headers=keys["a_admin"]).json()["version"] == 1
    checks = client.get(f"{url}/checks", headers=keys["a_viewer"]).json()
    assert [c["verdict"] for c in checks] == ["refused", "refused", "refused", "passed"]
    assert client.get(f"{url}/checks", headers=keys["b_admin"]).status_code == 404
    assert _put(client, worker, url, body, keys["a_admin"])["version"] == 2
    assert not list((settings.data_dir / "twin_fmus" / str(installation["id"])).glob(".staging-*"))
    assert client.delete(url, headers=keys["a_viewer"]).status_code == 403
    assert client.delete(url, headers=keys["a_admin"]).status_code == 204
    assert client.get(url, headers=keys["a_admin"]).status_code == 404
    assert twin_fmus.twin_fmu_config(settings, installation["id"]) is None


def test_no_sandbox_no_fmu(client, keys, installation, settings, twin_fmu_b64, monkeypatch):
    """Where the sandbox cannot start, the upload is refused (503) saying why and what to enable."""
    from liftcore.fmi import sandbox

    monkeypatch.setattr(sandbox, "availability", lambda: "the FMU sandbox needs bubblewrap (bwrap): apt-get install bubblewrap")
    r = client.put(f"/api/v1/installations/{installation['id']}/twin-fmu", json={"fmu_base64": twin_fmu_b64},
                   headers=keys["a_admin"])
    assert r.status_code == 503 and "apt-get install bubblewrap" in r.json()["detail"], r.text
    assert not list((settings.data_dir / "twin_fmus").rglob("*.fmu"))


def test_trip_kpis_with_the_twin_fmu_equal_native(client, keys, installation, worker, sessions, tmp_path):
    """The same trip analysed by the worker with the native twin and with the installation's FMU
    (liftmon's twin exported for this lift, load and start, as Co-Simulation at the log rate):
    KPIs equal within 1 %."""
    from sqlalchemy import select

    from app.models import Trip, TripProfile
    from liftcore.fmi import export
    from tests.app.factories import LOW, upload

    inst = installation["id"]
    native = upload(client, inst, keys["a_uploader"], trip_id="native-1").json()
    assert worker.drain() == 1
    path = export.export_fmu(tmp_path / "inst.fmu", "twin", "test-bench", start_height=LOW, load_kg=10.0,
                             kind="cs", rate_hz=500.0).path
    check = _put(client, worker, f"/api/v1/installations/{inst}/twin-fmu",
                 {"fmu_base64": base64.b64encode(path.read_bytes()).decode()}, keys["a_admin"])
    assert check["verdict"] == "passed", check
    ours = upload(client, inst, keys["a_uploader"], trip_id="fmu-1").json()
    assert worker.drain() == 1
    kpis = {}
    for acc in (native, ours):
        trip = client.get(f"/api/v1/installations/{inst}/trips/{acc['trip_id']}", headers=keys["a_viewer"]).json()
        (kpis[acc["trip_id"]],) = trip["kpis"]
    a, b = kpis[native["trip_id"]], kpis[ours["trip_id"]]
    with sessions() as s:  # which twin each analysis ran (the profiles' analysis metadata)
        twins = {t.trip_uid: p.meta["twin"] for p, t in s.execute(
            select(TripProfile, Trip).join(Trip, Trip.id == TripProfile.trip_id)).all()}
    assert twins["native-1"] == "native" and twins["fmu-1"].startswith("fmu v1 ")
    for key in ("rms_deviation", "max_abs_deviation", "mean_f_estimated", "mean_f_twin"):
        assert b[key] == pytest.approx(a[key], rel=1e-2), key
    assert b["max_deviation_height"] == pytest.approx(a["max_deviation_height"], abs=1e-3)


def test_hostile_fmu_sees_no_secret_and_others_are_served(client, keys, installation, settings, worker, sessions,
                                                          monkeypatch, tmp_path, backend):
    """Tenant A's admin uploads an FMU that aborts if it sees any secret (an environment value with
    LIFTMON, postgres or redis, the session key, the database, B's raw trip) and leaves a daemon: on
    SQLite and on PostgreSQL, with the database and queue URLs (passwords in them) in the service's
    environment, its check passes (it saw nothing), no process of it is left, and tenant B's trip
    is analysed as usual with its raw file unchanged."""
    import secrets

    from tests.app.factories import upload
    from tests.liftcore.test_fmu_sandbox import _processes_named

    token = secrets.token_hex(6)
    monkeypatch.setenv("LIFTMON_DATABASE_URL", settings.effective_database_url.replace("://", f"://liftmon:{token}@", 1)
                       if backend == "postgresql" else settings.effective_database_url)
    monkeypatch.setenv("LIFTMON_REDIS_URL", f"redis://:{token}@127.0.0.1:6379/0")
    monkeypatch.setenv("LIFTMON_SESSION_SECRET", token)
    b_inst = client.post("/api/v1/installations", json={"name": "b-1", "preset": "test-bench"},
                         headers=keys["b_admin"]).json()
    b_trip = upload(client, b_inst["id"], keys["b_admin"], trip_id="b-1").json()
    assert worker.drain() == 1
    raw = {p: p.read_bytes() for p in settings.trips_dir.rglob("*") if p.is_file()}
    assert raw and oct(settings.data_dir.stat().st_mode & 0o777) == "0o700"
    targets = [str(p) for p in raw] + [str(settings.data_dir / "session.key"), str(settings.data_dir / "liftmon.db")]
    fmu = fixtures.build_rope_cabin(tmp_path / "hostile.fmu", extra=["hostile.c"], defines=[
        "HOSTILE", "ATTACK_TRIPWIRE", "ATTACK_DAEMON", f'TOKEN="{token}"',
        "TARGETS=" + ",".join(json.dumps(t) for t in targets)])
    mapping = {**fixtures.MAPPING, "outputs": {**fixtures.MAPPING["outputs"], "f_fric_cw": "guide.F"}}
    check = _put(client, worker, f"/api/v1/installations/{installation['id']}/twin-fmu",
                 {"fmu_base64": base64.b64encode(fmu.read_bytes()).decode(), "mapping": mapping}, keys["a_admin"])
    assert check["verdict"] == "passed", check["reasons"]
    assert _processes_named(f"lm-{token}") == []
    again = upload(client, b_inst["id"], keys["b_admin"], trip_id="b-2").json()
    assert worker.drain() == 1
    for acc in (b_trip, again):
        trip = client.get(f"/api/v1/installations/{b_inst['id']}/trips/{acc['trip_id']}", headers=keys["b_admin"]).json()
        assert trip["job"]["status"] == "done" and trip["kpis"], trip
    assert all(p.read_bytes() == b for p, b in raw.items())
