"""Property tests of the API against its own OpenAPI schema: no server errors, no response that
breaks the schema, on SQLite and on PostgreSQL. Bounded (max_examples 15 per operation: about 1,500
generated cases per backend, 2 minutes for the module on this 2-core machine); more with
``LIFTMON_SCHEMATHESIS_EXAMPLES`` (60: about 2,300 per backend, 5 minutes). Each run prints how many
cases it made, by status class (run pytest with -s)."""

import collections
import os
import shutil
import tempfile
import uuid
import warnings
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import settings as hsettings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from sqlalchemy import text

from app.core.db import make_engine, make_sessionmaker, session_scope
from app.core.settings import Settings
from app.jobs import runner
from app.main import create_app
from app.services.tenants import create_key
from tests.app.conftest import _pg_admin, _pg_url
from tests.app.factories import upload

warnings.filterwarnings("ignore", category=DeprecationWarning)

CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance,
          response_headers_conformance]
_HEADERS: dict[str, dict[str, str]] = {}


@schemathesis.serializer("application/vnd.apache.parquet")
def _parquet(ctx, value):  # the schema says "binary": send whatever bytes were generated
    return value if isinstance(value, bytes) else str(value).encode()


# schemathesis needs the schema when tests are collected; the app's OpenAPI document needs no database,
# so one app per backend is built here and its lifespan (database, queue) starts in the fixtures below.
_DIRS = {b: Path(tempfile.mkdtemp(prefix=f"liftmon-schemathesis-{b}-")) for b in ("sqlite", "postgresql")}
_PG_DB = f"liftmon_st_{uuid.uuid4().hex[:10]}"
_SETTINGS = {
    "sqlite": Settings(data_dir=_DIRS["sqlite"], database_url=f"sqlite:///{_DIRS['sqlite'] / 'liftmon.db'}",
                       max_upload_bytes=1024 * 1024),
    "postgresql": Settings(data_dir=_DIRS["postgresql"], database_url=_pg_url(_PG_DB), max_upload_bytes=1024 * 1024),
}
APPS = {b: create_app(st) for b, st in _SETTINGS.items()}
schema_sqlite = schemathesis.openapi.from_asgi("/openapi.json", APPS["sqlite"])
schema_pg = schemathesis.openapi.from_asgi("/openapi.json", APPS["postgresql"])


def _seed(backend: str):
    """A tenant, an installation, a processed trip and an alarm for the generated requests to find."""
    st, app = _SETTINGS[backend], APPS[backend]
    engine = make_engine(st)
    with session_scope(make_sessionmaker(engine)) as s:
        _, key = create_key(s, "A", "admin")
    engine.dispose()
    with TestClient(app) as c:  # runs the lifespan; the state stays on the app for schemathesis
        h = {"X-API-Key": key}
        inst = c.post("/api/v1/installations", json={"name": "s", "alarms": {"threshold_n": 1, "k": 1, "n": 1}},
                      headers=h).json()
        upload(c, inst["id"], h)
        q = app.state.liftmon.queue
        q.context = runner.JobContext.create(st)
        q.drain()
        _HEADERS[backend] = h
        yield app
    shutil.rmtree(_DIRS[backend], ignore_errors=True)


@pytest.fixture(scope="module")
def sqlite_app(sqlite_template):
    shutil.copy(sqlite_template, _DIRS["sqlite"] / "liftmon.db")
    yield from _seed("sqlite")


@pytest.fixture(scope="module")
def pg_app(pg_template):
    admin = _pg_admin()
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{_PG_DB}" TEMPLATE "{pg_template}"'))
    try:
        yield from _seed("postgresql")
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{_PG_DB}" WITH (FORCE)'))
        admin.dispose()


EXAMPLES = int(os.environ.get("LIFTMON_SCHEMATHESIS_EXAMPLES", "15"))
SETTINGS = hsettings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                     derandomize=True)
#: backend -> status class ("2xx", "4xx", ...) -> generated cases answered with it
CASES: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)


@pytest.fixture(scope="module", autouse=True)
def _report_cases():
    yield
    for backend, counts in CASES.items():
        print(f"\nschemathesis {backend}: {sum(counts.values())} generated cases, {dict(sorted(counts.items()))}")


def _call(case, backend: str):
    response = case.call(headers=_HEADERS[backend])
    CASES[backend][f"{response.status_code // 100}xx"] += 1
    case.validate_response(response, checks=CHECKS)


@schema_sqlite.parametrize()
@SETTINGS
def test_api_conforms_to_its_schema_sqlite(case, sqlite_app):
    _call(case, "sqlite")


@schema_pg.parametrize()
@SETTINGS
def test_api_conforms_to_its_schema_postgresql(case, pg_app):
    _call(case, "postgresql")
