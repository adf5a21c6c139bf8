"""A database outage answers 503 with Retry-After, never 500; service resumes when it is back."""

import sqlite3

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from app.main import create_app
from tests.app.conftest import METRICS
from tests.app.factories import upload
from tests.app.proxy import Proxy


def _assert_503(r):
    assert r.status_code == 503, (r.status_code, r.text)
    assert r.headers["retry-after"].isdigit()
    assert "database unavailable" in r.json()["detail"]


@pytest.mark.parametrize("db_url", ["postgresql"], indirect=True)
def test_postgresql_outage_is_503(db_url, settings, keys):
    """PostgreSQL's outage: the network path to the server goes away (a TCP proxy is cut)."""
    u = make_url(db_url)
    proxy = Proxy(u.host, u.port or 5432)
    try:
        s = settings.model_copy(update={"database_url": u.set(host="127.0.0.1", port=proxy.port)
                                        .render_as_string(hide_password=False)})
        with TestClient(create_app(s)) as c:
            inst = c.post("/api/v1/installations", json={"name": "x"}, headers=keys["a_admin"])
            assert inst.status_code == 201
            proxy.cut()
            _assert_503(c.get("/api/v1/installations", headers=keys["a_viewer"]))
            _assert_503(upload(c, inst.json()["id"], keys["a_uploader"]))
            _assert_503(c.post("/api/v1/installations", json={"name": "y"}, headers=keys["a_admin"]))
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["checks"]["database"].startswith("unavailable")
            assert c.get("/healthz").status_code == 200
            assert "liftmon_database_up 0.0" in c.get("/metrics", headers=METRICS).text
            proxy.restore()
            assert c.get("/api/v1/installations", headers=keys["a_viewer"]).status_code == 200
            assert upload(c, inst.json()["id"], keys["a_uploader"]).status_code == 202
    finally:
        proxy.close()


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_sqlite_locked_database_is_503(db_url, settings, keys, installation):
    """SQLite's outage: another process holds the write lock longer than the busy timeout."""
    s = settings.model_copy(update={"sqlite_busy_timeout_s": 0.2})
    path = make_url(db_url).database
    with TestClient(create_app(s)) as c:
        blocker = sqlite3.connect(path, isolation_level=None)
        blocker.execute("BEGIN EXCLUSIVE")
        try:
            _assert_503(c.post("/api/v1/installations", json={"name": "y"}, headers=keys["a_admin"]))
            _assert_503(upload(c, installation["id"], keys["a_uploader"]))
            # the raw file was renamed into place before the transaction failed: it is gone again
            assert not settings.trips_dir.exists() or not any(p.is_file() for p in settings.trips_dir.rglob("*"))
            assert list(settings.tmp_dir.iterdir()) == []
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
        assert upload(c, installation["id"], keys["a_uploader"]).status_code == 202
