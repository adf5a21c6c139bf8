"""The app factory. ``create_app()`` builds settings, engine, queue and metrics; importing this module
builds nothing (so tests can swap the database)."""

from __future__ import annotations

import hmac
import logging
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import FastAPI, Request, Security
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy.exc import DataError, SQLAlchemyError, StatementError

from app.auth.keys import _api_key, _bearer, get_principal
from app.core.db import is_db_unavailable, make_engine, make_sessionmaker, ping
from app.core.errors import Forbidden, ServiceError
from app.core.settings import Settings, get_settings
from app.dispatch import Queue
from app.metrics import Metrics, tenant_registry
from app.schemas import ErrorBody
from app.services.storage import prepare_data_dir
from app.services.tenants import KeyCache, RateLimiter, TTLCache
from app.services.twin_fmus import announce_sandbox
from app.state import AppState
from liftcore import __version__

log = logging.getLogger(__name__)


def _error(status: int, detail: str, problems=None, headers=None) -> JSONResponse:
    body = {"detail": detail}
    if problems is not None:
        body["problems"] = problems
    return JSONResponse(body, status_code=status, headers=headers)


def _install_handlers(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(ServiceError)
    async def service_error(_req: Request, exc: ServiceError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status_code == 401 else None
        if "retry_after" in exc.extra:
            headers = {"Retry-After": str(exc.extra["retry_after"])}
        return _error(exc.status_code, exc.message, exc.extra.get("problems"), headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_req: Request, exc: RequestValidationError):
        problems = [{"channel": ".".join(str(x) for x in e.get("loc", ()) if x != "body") or None, "row": None,
                     "message": e.get("msg", "invalid")} for e in exc.errors()]
        return _error(422, "request rejected: " + "; ".join(f"{p['channel']}: {p['message']}" for p in problems),
                      problems)

    @app.exception_handler(SQLAlchemyError)
    async def database_error(_req: Request, exc: SQLAlchemyError):
        if is_db_unavailable(exc):
            log.warning("database unavailable: %s", type(exc.orig if hasattr(exc, "orig") else exc).__name__)
            return _error(503, "database unavailable, try again later",
                          headers={"Retry-After": str(settings.db_retry_after_s)})
        if isinstance(exc, DataError) or (isinstance(exc, StatementError) and isinstance(exc.orig, ValueError)):
            # a value the database cannot hold (out of range, naive time): the request's fault
            log.info("request rejected by the database: %s", exc)
            return _error(422, "a value in the request is out of range for the database")
        log.exception("database error")
        return _error(500, "internal database error")


#: Sent with every answer. The API serves JSON only, so its pages may load nothing and be framed by
#: nobody; the interactive docs (/docs, /redoc) load Swagger UI / ReDoc and keep a looser policy.
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"strict-transport-security", b"max-age=31536000"),
]
API_CSP = (b"content-security-policy", b"default-src 'none'; frame-ancestors 'none'")
DOCS_PATHS = ("/docs", "/redoc")


class SecurityHeaders:
    """Pure ASGI middleware adding :data:`SECURITY_HEADERS` (and, outside the docs, a CSP and
    ``Cache-Control: no-store`` for the API's tenant data) to every response; it never touches
    the body, so uploads and streaming answers are not buffered."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        extra = list(SECURITY_HEADERS)
        if not path.startswith(DOCS_PATHS):
            extra.append(API_CSP)
        if path.startswith("/api/"):
            extra.append((b"cache-control", b"no-store"))

        async def send_with_headers(message):
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", [])}
                message = {**message, "headers": list(message.get("headers", []))
                           + [(k, v) for k, v in extra if k not in have]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


_M_MMAP_THRESHOLD = -3  # glibc mallopt parameter


def return_large_buffers_to_the_os(threshold: int = 1 << 20) -> bool:
    """Have glibc serve allocations of ``threshold`` bytes or more by mmap, always.

    By default glibc raises that threshold to the size of the largest block freed (up to 32 MiB),
    so after one large upload the decoded columns of the next come from the heap of the thread
    pool thread that parses it, and stay there when freed: with several threads the process keeps
    a table's worth of memory per thread (measured: 4 concurrent 32 MB tables, 345 MB peak
    instead of 250 MB). A fixed threshold turns that off. False where mallopt is not available."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, threshold))
    except (OSError, AttributeError):
        return False


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the API. Without ``settings`` they are read from the ``LIFTMON_*`` environment."""
    settings = settings or get_settings()
    return_large_buffers_to_the_os()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        prepare_data_dir(settings.data_dir)
        settings.tmp_dir.mkdir(parents=True, exist_ok=True)
        from app.services import rawstore

        await run_in_threadpool(rawstore.check, settings)  # StoreMisconfigured: the app does not start
        await run_in_threadpool(announce_sandbox, settings)
        engine = make_engine(settings)
        sessions = make_sessionmaker(engine)
        queue = Queue(settings)
        app.state.liftmon = AppState(settings, engine, sessions, queue, Metrics(sessions),
                                     KeyCache(settings.api_key_cache_ttl_s), TTLCache(settings.api_key_cache_ttl_s),
                                     RateLimiter(settings.auth_failures_per_minute),
                                     RateLimiter(settings.tenant_uploads_per_minute))
        try:
            yield
        finally:
            queue.close()
            engine.dispose()

    app = FastAPI(title="liftmon", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Guide-rail condition monitoring for fleets of traction lifts: trip ingest, "
                              "background analysis (digital twin + EKF), friction KPIs, fleet ranking and alarms.")
    _install_handlers(app, settings)
    app.add_middleware(SecurityHeaders)

    from app.api import router

    app.include_router(router)

    from app import web

    web.mount(app)  # the dashboard pages, static assets and the offline /docs and /redoc

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, str]:
        """Liveness: the process answers (touches neither the database nor the queue)."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"], responses={503: {"description": "database or queue unreachable"}})
    async def readyz(request: Request):
        """Readiness: the database and the dispatch queue are reachable."""
        st: AppState = request.app.state.liftmon
        checks = {}
        for name, fn in (("database", lambda: ping(st.engine)), ("queue", st.queue.ping)):
            try:
                await run_in_threadpool(fn)
                checks[name] = "ok"
            except Exception as exc:
                checks[name] = f"unavailable: {type(exc).__name__}"
        ok = all(v == "ok" for v in checks.values())
        return JSONResponse({"status": "ok" if ok else "unavailable", "checks": checks,
                             "queue_backend": st.queue.backend}, status_code=200 if ok else 503,
                            headers=None if ok else {"Retry-After": str(settings.db_retry_after_s)})

    @app.get("/metrics", tags=["ops"], response_class=Response,
             responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}}},
                        401: {"model": ErrorBody}, 403: {"model": ErrorBody},
                        429: {"model": ErrorBody, "description": "too many failed key lookups from this address",
                              "headers": {"Retry-After": {"description": "whole seconds to wait",
                                                          "schema": {"type": "integer", "minimum": 1}}}}})
    async def metrics(request: Request, api_key: Annotated[str | None, Security(_api_key)] = None,
                      bearer: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)] = None):
        """Prometheus metrics. With the operator's ``LIFTMON_METRICS_TOKEN`` as bearer token: every
        tenant's figures and this process's counters; with a tenant admin key: that tenant's jobs only."""
        st: AppState = request.app.state.liftmon
        token = settings.metrics_token.get_secret_value() if settings.metrics_token else None
        if token and bearer is not None and hmac.compare_digest(bearer.credentials.encode(), token.encode()):
            registry = st.metrics.registry
        else:
            who = await get_principal(request, st, api_key, bearer)
            if who.role != "admin":
                raise Forbidden(f"/metrics needs the operator's metrics token or an admin key; yours is {who.role}")
            registry = tenant_registry(st.sessions, who.tenant_id)
        body = await run_in_threadpool(generate_latest, registry)
        return Response(body, media_type=CONTENT_TYPE_LATEST)

    return app
