"""How a job ends: ``done`` under the lease (:func:`mark_done`), and which errors are transient
(run it again later) or permanent, with the one sentence the client sees."""

from __future__ import annotations

from typing import Any

from sqlalchemy import update
from sqlalchemy.exc import IntegrityError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session

from app.core.db import execute_dml
from app.jobs.analysis_process import AnalysisOutOfMemory, AnalysisProcessDied, AnalysisStopped
from app.models import Job, utcnow


def mark_done(s: Session, job_id: int, worker_id: str, values: dict[str, Any] | None = None) -> bool:
    """In the caller's transaction: ``done``, only if we still hold the job (False: roll back)."""
    now = utcnow()
    job = s.get(Job, job_id)
    assert job is not None  # the caller's claimed job
    res = execute_dml(s, update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                         .values(status="done", finished_at=now, lease_until=None, error=None, updated_at=now,
                                 duration_s=(now - job.started_at).total_seconds() if job.started_at else None,
                                 **(values or {}))
                         .execution_options(synchronize_session=False))
    return res.rowcount == 1


#: Errors that running the job again may not meet (see the module docstring).
TRANSIENT = (OperationalError, IntegrityError, ConnectionError, TimeoutError, MemoryError, InterruptedError,
             BlockingIOError, AnalysisProcessDied)


def is_transient(exc: BaseException) -> bool:
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, AnalysisOutOfMemory)):
        return False  # the raw file is gone or unreadable: nothing a retry changes
    # other OSErrors (EIO, ENOSPC, a network file system's hiccup) may pass too
    return isinstance(exc, (*TRANSIENT, OSError)) \
        or (isinstance(exc, SQLAlchemyError) and getattr(exc, "connection_invalidated", False))


def client_error(exc: BaseException, transient: bool, what: str = "the analysis") -> str:
    """One sentence for the client: what failed (``what``: the analysis, the study), never a path or
    a traceback."""
    from liftcore.trip.triplog import TripLogError

    if isinstance(exc, AnalysisStopped):  # already the sentence (time or memory limit, died)
        return str(exc)
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError)):
        return "the trip's raw file could not be read; the operator has been told (see the worker log)."
    if transient:
        return f"{what} hit a transient {type(exc).__name__} (database, file system or memory)."
    if isinstance(exc, TripLogError):
        return f"the stored trip log could not be read: {exc.problems[0]}."
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if len(text) > 300:
        text = text[:300] + "…"
    return f"{what} failed: {type(exc).__name__}" + (f": {text}" if text else "") + "."
