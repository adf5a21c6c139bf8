"""Engines, sessions and migrations. Built by the factory/worker from :class:`Settings`, never at import."""

from __future__ import annotations

import contextlib
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

from sqlalchemy import create_engine, event, text
from sqlalchemy.engine import CursorResult, Engine
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.sql import Executable

from app.core.settings import Settings

ROOT = Path(__file__).resolve().parents[2]  # the repository (its alembic.ini), when run from one
# Shipped inside the package (package data), so an installed wheel can migrate its database.
MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"  # app/migrations


def make_engine(settings: Settings, url: str | None = None) -> Engine:
    """An engine for ``url`` (default: the settings' database). SQLite gets WAL and a busy timeout so
    the API and the worker processes can share one file."""
    url = url or settings.effective_database_url
    if url.startswith("sqlite"):
        if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
            Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": settings.sqlite_busy_timeout_s, "check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            # FULL: a commit is on disk (WAL fsynced) before the 202 that follows it, as the raw
            # file is; NORMAL survives a crash of the process but not of the machine
            cur.execute("PRAGMA synchronous=FULL")
            cur.close()

        _WRITE_LOCKS[engine] = threading.Lock()
        return engine
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20, pool_timeout=5,
                         connect_args={"connect_timeout": 5} if url.startswith("postgresql") else {})


_WRITE_LOCKS: weakref.WeakKeyDictionary[Engine, threading.Lock] = weakref.WeakKeyDictionary()
_NO_LOCK = contextlib.nullcontext()


def write_lock(engine: Engine):
    """A lock serialising this process's write transactions on a SQLite engine (a no-op context
    elsewhere). SQLite admits one writer at a time anyway; threads that queue on a lock are woken
    as soon as it is free, whereas threads that meet SQLite's lock sleep in its busy handler (in
    steps of up to 100 ms). Used by the upload transaction: no throughput difference at 4-8
    concurrent uploads, it guards the tail when more are in flight (one run at 16: p99 ~250 ms
    with, 600 ms without). Other processes still meet SQLite's lock and its busy timeout."""
    return _WRITE_LOCKS.get(engine, _NO_LOCK)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session committed on success and rolled back on error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def execute_dml(s: Session, statement: Executable) -> CursorResult[Any]:
    """``s.execute(statement)`` for an UPDATE or DELETE without RETURNING, typed as what it returns: a
    :class:`CursorResult`, whose ``rowcount`` the conditional updates read. ``Session.execute`` is typed
    to return a plain ``Result``, as it cannot tell from the statement's type (sqlalchemy#12913)."""
    return cast(CursorResult[Any], s.execute(statement))


def is_db_unavailable(exc: BaseException) -> bool:
    """True for errors meaning the database cannot be reached or is locked (answer 503, not 500)."""
    if isinstance(exc, OperationalError):
        return True
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return True
    try:
        from sqlalchemy.exc import TimeoutError as PoolTimeout
    except ImportError:  # pragma: no cover
        return False
    return isinstance(exc, PoolTimeout)


def ping(engine: Engine) -> None:
    with engine.connect() as conn:
        conn.execute(text("SELECT 1"))


def alembic_config(url: str):
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini")) if (ROOT / "alembic.ini").exists() else Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["configure_logging"] = False
    return cfg


def migrate(url: str, revision: str = "head") -> None:
    """Bring the database at ``url`` to ``revision`` (``alembic upgrade``)."""
    from alembic import command

    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)
