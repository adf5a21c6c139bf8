"""The app factory. ``create_app()`` builds settings, engine, queue and metrics; importing this module
builds nothing (so tests can swap the database)."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy.exc import SQLAlchemyError

from app.api.deps import AppState
from app.db import is_db_unavailable, make_engine, make_sessionmaker, ping
from app.errors import ServiceError
from app.jobs.queue import Queue
from app.metrics import Metrics
from app.services.tenants import KeyCache, TTLCache
from app.settings import Settings, get_settings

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
        log.exception("database error")
        return _error(500, "internal database error")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the API. Without ``settings`` they are read from the ``LIFTMON_*`` environment."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.tmp_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings)
        sessions = make_sessionmaker(engine)
        queue = Queue(settings)
        app.state.liftmon = AppState(settings, engine, sessions, queue, Metrics(sessions),
                                     KeyCache(settings.api_key_cache_ttl_s), TTLCache(settings.api_key_cache_ttl_s))
        try:
            yield
        finally:
            queue.close()
            engine.dispose()

    app = FastAPI(title="liftmon", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Guide-rail condition monitoring for fleets of traction lifts: trip ingest, "
                              "background analysis (digital twin + EKF), friction KPIs, fleet ranking and alarms.")
    _install_handlers(app, settings)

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
             responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}}}})
    async def metrics(request: Request):
        """Prometheus metrics: uploads, jobs by state, job duration."""
        st: AppState = request.app.state.liftmon
        body = await run_in_threadpool(generate_latest, st.metrics.registry)
        return Response(body, media_type=CONTENT_TYPE_LATEST)

    return app
