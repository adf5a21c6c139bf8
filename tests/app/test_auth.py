"""Keys, roles and tenant isolation."""

import subprocess
import sys

from sqlalchemy import select

from app.core.db import session_scope
from app.models import ApiKey
from app.services.tenants import create_key
from tests.app.factories import upload


def test_missing_and_bad_keys_are_401(client):
    r = client.get("/api/v1/installations")
    assert r.status_code == 401 and "X-API-Key" in r.json()["detail"]
    for bad in ("nonsense", "lm_000000000000_wrong", "lm__"):
        assert client.get("/api/v1/installations", headers={"X-API-Key": bad}).status_code == 401


def test_bearer_header_works(client, keys):
    key = keys["a_viewer"]["X-API-Key"]
    assert client.get("/api/v1/installations", headers={"Authorization": f"Bearer {key}"}).status_code == 200


def test_keys_are_stored_hashed(sessions, keys):
    with sessions() as s:
        rows = list(s.scalars(select(ApiKey)))
    stored = " ".join(f"{r.key_id} {r.secret_hash}" for r in rows)
    for h in keys.values():
        secret = h["X-API-Key"].split("_", 2)[2]
        assert secret not in stored


def test_revoked_key_is_rejected(client, sessions, keys):
    from app.services.tenants import revoke_key

    key = keys["a_viewer"]["X-API-Key"]
    with session_scope(sessions) as s:
        revoke_key(s, key.split("_")[1])
    assert client.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 401


def test_tenant_b_gets_404_for_tenant_a_objects(client, keys, installation):
    acc = upload(client, installation["id"], keys["a_uploader"]).json()
    iid, tid, jid = installation["id"], acc["trip_id"], acc["job_id"]
    b = keys["b_admin"]
    for url in (f"/api/v1/installations/{iid}", f"/api/v1/installations/{iid}/trips/{tid}",
                f"/api/v1/installations/{iid}/kpis", f"/api/v1/installations/{iid}/kpis/plot",
                f"/api/v1/installations/{iid}/trips/{tid}/plot", f"/api/v1/jobs/{jid}",
                f"/api/v1/installations/{iid}/trips",
                f"/api/v1/alarms?installation_id={iid}"):
        r = client.get(url, headers=b)
        assert r.status_code == 404, (url, r.status_code)
    assert client.patch(f"/api/v1/installations/{iid}", json={"name": "x"}, headers=b).status_code == 404
    assert upload(client, iid, b, trip_id="other").status_code == 404
    assert client.post(f"/api/v1/jobs/{jid}/retry", headers=b).status_code == 404
    assert client.get("/api/v1/installations", headers=b).json()["items"] == []
    assert client.get("/api/v1/fleet", headers=b).json()["items"] == []


def test_viewer_cannot_upload_or_administer(client, keys, installation):
    r = upload(client, installation["id"], keys["a_viewer"])
    assert r.status_code == 403 and "uploader or admin" in r.json()["detail"]
    assert client.post("/api/v1/installations", json={"name": "x"}, headers=keys["a_viewer"]).status_code == 403
    assert client.get(f"/api/v1/installations/{installation['id']}/kpis", headers=keys["a_viewer"]).status_code == 200


def test_uploader_cannot_read_data(client, keys, installation):
    iid = installation["id"]
    assert client.get(f"/api/v1/installations/{iid}/kpis", headers=keys["a_uploader"]).status_code == 403
    assert client.get("/api/v1/fleet", headers=keys["a_uploader"]).status_code == 403
    assert client.post("/api/v1/installations", json={"name": "y"}, headers=keys["a_uploader"]).status_code == 403


def test_device_key_sees_only_its_installation(client, keys, sessions, installation):
    other = client.post("/api/v1/installations", json={"name": "bench-2"}, headers=keys["a_admin"]).json()
    with session_scope(sessions) as s:
        _, key = create_key(s, "A", "uploader", installation_id=installation["id"])
    dev = {"X-API-Key": key}
    assert client.get(f"/api/v1/installations/{installation['id']}", headers=dev).status_code == 200
    assert client.get(f"/api/v1/installations/{other['id']}", headers=dev).status_code == 404
    assert [i["id"] for i in client.get("/api/v1/installations", headers=dev).json()["items"]] == [installation["id"]]
    assert upload(client, other["id"], dev).status_code == 404
    acc = upload(client, installation["id"], dev)
    assert acc.status_code == 202
    assert client.get(f"/api/v1/jobs/{acc.json()['job_id']}", headers=dev).status_code == 200


def test_cli_keys_create_prints_key_once(settings, tmp_path):
    env = {"LIFTMON_DATA_DIR": str(settings.data_dir), "LIFTMON_DATABASE_URL": settings.effective_database_url,
           "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, "-m", "app.cli", "keys", "create", "--tenant", "acme", "--role", "viewer"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    key = r.stdout.strip()
    assert key.startswith("lm_") and len(r.stdout.splitlines()) == 1
    assert key not in r.stderr and "not shown again" in r.stderr
    bad = subprocess.run([sys.executable, "-m", "app.cli", "keys", "create", "--tenant", "acme", "--role", "root"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 2 and "invalid choice: 'root'" in bad.stderr


def test_verified_keys_are_cached_for_the_ttl_then_revocation_applies(client, sessions, keys):
    """A key verified within ``api_key_cache_ttl_s`` is not looked up again, so a revocation takes
    effect within that TTL (the clock is the cache's, so no test waits)."""
    from app.services.tenants import revoke_key

    cache = client.app.state.liftmon.keys
    assert cache.ttl_s > 0
    now = [1000.0]
    cache.clock = lambda: now[0]
    key = keys["a_viewer"]["X-API-Key"]
    assert client.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 200
    with session_scope(sessions) as s:
        revoke_key(s, key.split("_")[1])
    now[0] += cache.ttl_s * 0.9
    assert client.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 200  # cached
    now[0] += cache.ttl_s * 0.2
    assert client.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 401  # TTL over


def test_key_cache_keeps_no_plaintext_and_no_failures(client, keys):
    cache = client.app.state.liftmon.keys
    key = keys["a_viewer"]["X-API-Key"]
    assert client.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 200
    wrong = key[:-4] + ("AAAA" if not key.endswith("AAAA") else "BBBB")
    assert client.get("/api/v1/installations", headers={"X-API-Key": wrong}).status_code == 401
    entries = dict(cache._entries)
    assert list(entries) == [cache.digest(key)]
    assert key not in repr(entries) and key.split("_", 2)[2] not in repr(entries)


def test_key_cache_ttl_zero_looks_up_every_request(settings, sessions, keys):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.services.tenants import revoke_key

    with TestClient(create_app(settings.model_copy(update={"api_key_cache_ttl_s": 0.0}))) as c:
        assert c.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 200
        with session_scope(sessions) as s:
            revoke_key(s, keys["a_viewer"]["X-API-Key"].split("_")[1])
        assert c.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 401
        assert not c.app.state.liftmon.keys._entries


def test_key_cache_is_bounded():
    from app.services.tenants import KeyCache, Principal

    cache = KeyCache(60.0, max_entries=3)
    for i in range(5):
        cache.put(KeyCache.digest(f"k{i}"), Principal(1, "viewer", f"id{i}"))
    assert [cache.get(KeyCache.digest(f"k{i}")) is not None for i in range(5)] == [False, False, True, True, True]
