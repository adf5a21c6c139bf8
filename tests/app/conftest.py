"""Fixtures for the service tests: every test that takes ``db_url`` runs on SQLite and on PostgreSQL,
each in a fresh database copied from a once-migrated template and dropped afterwards.

PostgreSQL is ``$LIFTMON_TEST_PG_URL`` (default: the local server, trust auth). When it is
unreachable the PostgreSQL half is skipped locally, but fails under ``CI=true``.
"""

from __future__ import annotations

import os
import shutil
import uuid
import warnings

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

warnings.filterwarnings("ignore", message=".*httpx2.*")

from fastapi.testclient import TestClient  # noqa: E402

from app.core.db import make_engine, make_sessionmaker, migrate, session_scope  # noqa: E402
from app.core.settings import Settings  # noqa: E402
from app.main import create_app  # noqa: E402
from app.services.tenants import create_key  # noqa: E402

PG_URL = os.environ.get("LIFTMON_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
IN_CI = os.environ.get("CI", "").lower() == "true"
#: The operator's /metrics bearer token in the tests' settings.
METRICS_TOKEN = "operator-metrics-token"
METRICS = {"Authorization": f"Bearer {METRICS_TOKEN}"}


def _pg_admin():
    return create_engine(PG_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})


def _pg_url(dbname: str) -> str:
    return make_url(PG_URL).set(database=dbname).render_as_string(hide_password=False)


@pytest.fixture(scope="session")
def pg_template():
    admin = _pg_admin()
    try:
        with admin.connect() as c:
            c.execute(text("SELECT 1"))
    except Exception as exc:  # noqa: BLE001
        admin.dispose()
        msg = f"PostgreSQL at {PG_URL} unreachable: {exc}"
        if IN_CI:
            pytest.fail(msg + " (CI=true: PostgreSQL is required)")
        pytest.skip(msg)
    name = f"liftmon_tmpl_{uuid.uuid4().hex[:10]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        migrate(_pg_url(name))
        yield name
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory):
    path = tmp_path_factory.mktemp("sqlite-template") / "template.db"
    migrate(f"sqlite:///{path}")
    return path


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        path = tmp_path / "liftmon.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        yield f"sqlite:///{path}"
        return
    template = request.getfixturevalue("pg_template")
    name = f"liftmon_t_{uuid.uuid4().hex[:12]}"
    admin = _pg_admin()
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}" TEMPLATE "{template}"'))
    try:
        yield _pg_url(name)
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def backend(db_url) -> str:
    return "sqlite" if db_url.startswith("sqlite") else "postgresql"


@pytest.fixture
def settings(db_url, tmp_path) -> Settings:
    return Settings(data_dir=tmp_path / "data", database_url=db_url, max_upload_bytes=4 * 1024 * 1024,
                    job_lease_s=5.0, reconcile_interval_s=0.5, queued_redispatch_s=60.0,
                    metrics_token=METRICS_TOKEN,
                    # in-process jobs run the analysis in the test's thread (tests swap ctx.analysis for
                    # closures); the child process and its limits: test_job_limits.py, real workers
                    job_subprocess=False)


@pytest.fixture
def app(settings):
    return create_app(settings)


@pytest.fixture
def client(app):
    with TestClient(app) as c:
        yield c


@pytest.fixture
def sessions(settings):
    engine = make_engine(settings)
    yield make_sessionmaker(engine)
    engine.dispose()


@pytest.fixture
def keys(sessions) -> dict[str, dict[str, str]]:
    """Header dicts: tenant A admin/operator/viewer/uploader, tenant B admin."""
    out = {}
    with session_scope(sessions) as s:
        for name, tenant, role in (("a_admin", "A", "admin"), ("a_operator", "A", "operator"),
                                   ("a_viewer", "A", "viewer"), ("a_uploader", "A", "uploader"),
                                   ("b_admin", "B", "admin")):
            _, key = create_key(s, tenant, role)
            out[name] = {"X-API-Key": key}
    return out


@pytest.fixture
def installation(client, keys) -> dict:
    r = client.post("/api/v1/installations", json={"name": "bench-1", "preset": "test-bench",
                                                   "alarms": {"mode": "absolute", "threshold_n": 3.0, "k": 2, "n": 3}},
                    headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture
def worker(app, client, settings):
    """The app's queue with a job context: ``worker.drain()`` runs the dispatched jobs in this process."""
    from app.jobs import runner

    queue = app.state.liftmon.queue
    queue.context = runner.JobContext.create(settings)
    yield queue
    queue.context.engine.dispose()
