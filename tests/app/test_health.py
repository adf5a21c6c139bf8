from tests.app.conftest import METRICS
from tests.app.factories import upload


def test_healthz_and_readyz(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200
    assert r.json()["checks"] == {"database": "ok", "queue": "ok"}


def test_docs_and_openapi(client):
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert "/api/v1/installations/{installation_id}/trips" in spec["paths"]


def test_metrics_count_uploads_and_jobs(client, keys, installation):
    assert upload(client, installation["id"], keys["a_uploader"]).status_code == 202
    text = client.get("/metrics", headers=METRICS).text
    assert 'liftmon_uploads_total{result="accepted"} 1.0' in text
    assert 'liftmon_jobs{state="queued"} 1.0' in text
    assert "liftmon_job_duration_seconds_bucket" in text
    assert "liftmon_database_up 1.0" in text


def test_metrics_need_the_operator_token_or_a_tenant_admin_who_sees_only_their_jobs(client, keys, installation):
    assert upload(client, installation["id"], keys["a_uploader"]).status_code == 202
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
    for role in ("a_viewer", "a_operator", "a_uploader"):
        r = client.get("/metrics", headers=keys[role])
        assert r.status_code == 403 and "metrics token or an admin key" in r.json()["detail"]
    mine = client.get("/metrics", headers=keys["a_admin"]).text
    assert 'liftmon_jobs{state="queued"} 1.0' in mine
    assert "liftmon_uploads_total" not in mine  # process counters sum every tenant: operator only
    other = client.get("/metrics", headers=keys["b_admin"]).text
    assert 'liftmon_jobs{state="queued"} 0.0' in other


def test_security_headers(client, keys):
    for url, headers in (("/api/v1/installations", keys["a_viewer"]), ("/api/v1/installations", {}),
                         ("/healthz", {}), ("/docs", {})):
        h = client.get(url, headers=headers).headers
        assert h["x-content-type-options"] == "nosniff" and h["x-frame-options"] == "DENY"
        assert h["referrer-policy"] == "no-referrer"
        if url == "/docs":
            assert "content-security-policy" not in h  # Swagger UI loads its scripts
        else:
            assert "default-src 'none'" in h["content-security-policy"]
        if url.startswith("/api/"):
            assert h["cache-control"] == "no-store"
