"""Property tests of the API against its own OpenAPI schema: no server errors, no response that
breaks the schema. Bounded (max_examples) so the whole module stays well under a minute."""

import shutil
import tempfile
import warnings
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings as hsettings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.db import make_engine, make_sessionmaker, session_scope
from app.jobs import runner
from app.main import create_app
from app.services.tenants import create_key
from app.settings import Settings
from tests.app.factories import upload

warnings.filterwarnings("ignore", category=DeprecationWarning)

CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance,
          response_headers_conformance]
_HEADERS: dict[str, str] = {}


@schemathesis.serializer("application/vnd.apache.parquet")
def _parquet(ctx, value):  # the schema says "binary": send whatever bytes were generated
    return value if isinstance(value, bytes) else str(value).encode()


# schemathesis needs the schema when tests are collected; the app's OpenAPI document needs no database,
# so the app is built here and its lifespan (database, queue) starts in the module fixture below.
_DIR = Path(tempfile.mkdtemp(prefix="liftmon-schemathesis-"))
_SETTINGS = Settings(data_dir=_DIR, database_url=f"sqlite:///{_DIR / 'liftmon.db'}", max_upload_bytes=1024 * 1024)
APP = create_app(_SETTINGS)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def seeded_app(sqlite_template):
    """The app on SQLite with a tenant, an installation, a processed trip and an alarm to find."""
    shutil.copy(sqlite_template, _DIR / "liftmon.db")
    engine = make_engine(_SETTINGS)
    with session_scope(make_sessionmaker(engine)) as s:
        _, key = create_key(s, "A", "admin")
    engine.dispose()
    with TestClient(APP) as c:  # runs the lifespan; the state stays on the app for schemathesis
        h = {"X-API-Key": key}
        inst = c.post("/api/v1/installations", json={"name": "s", "alarms": {"threshold_n": 1, "k": 1, "n": 1}},
                      headers=h).json()
        upload(c, inst["id"], h)
        q = APP.state.liftmon.queue
        q.context = runner.JobContext.create(_SETTINGS)
        q.drain()
        _HEADERS.update(h)
        yield APP
    shutil.rmtree(_DIR, ignore_errors=True)


@schema.parametrize()
@hsettings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_api_conforms_to_its_schema(case):
    case.call_and_validate(headers=_HEADERS, checks=CHECKS)
