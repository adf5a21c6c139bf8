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
    text = client.get("/metrics").text
    assert 'liftmon_uploads_total{result="accepted"} 1.0' in text
    assert 'liftmon_jobs{state="queued"} 1.0' in text
    assert "liftmon_job_duration_seconds_bucket" in text
    assert "liftmon_database_up 1.0" in text
