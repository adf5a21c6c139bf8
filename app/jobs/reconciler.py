"""The reconciler: the table is the truth, the queue may have lost messages.

Every ``reconcile_interval_s`` it re-dispatches

* ``queued`` jobs not dispatched within ``queued_redispatch_s`` (the queue was down at upload time,
  or a message was lost), and
* ``running`` jobs whose lease expired (their worker died: SIGKILL, OOM, power). Those go back to
  ``queued``; after ``max_attempts`` claims they are marked ``failed`` with the reason.

and every ``orphan_sweep_interval_s`` it removes files an interrupted upload left behind
(:func:`sweep_orphan_files`).

Several reconcilers (one per worker process) may run at once: every transition is a conditional
UPDATE and a duplicate dispatch is dropped by :func:`app.jobs.runner.claim`.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time

from sqlalchemy import or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.db import session_scope
from app.jobs.queue import Queue
from app.models import Job, Trip, utcnow
from app.services import storage
from app.settings import Settings

log = logging.getLogger(__name__)


def mark_dispatched(sessions: sessionmaker[Session], job_ids: list[int]) -> None:
    if not job_ids:
        return
    with session_scope(sessions) as s:
        s.execute(update(Job).where(Job.id.in_(job_ids)).values(dispatched_at=utcnow())
                  .execution_options(synchronize_session=False))


def dispatch(sessions: sessionmaker[Session], queue: Queue, job_ids: list[int]) -> list[int]:
    """Dispatch the jobs; returns the ids that reached the queue (the others stay queued)."""
    sent = []
    for jid in job_ids:
        try:
            queue.dispatch(jid)
        except Exception as exc:  # queue down: the reconciler will try again
            log.warning("dispatch of job %s failed (%s: %s); it stays queued", jid, type(exc).__name__, exc)
            break
        sent.append(jid)
    try:
        mark_dispatched(sessions, sent)
    except Exception as exc:  # the job is in the queue; a later reconcile may dispatch it again (harmless)
        log.warning("could not record dispatch of jobs %s (%s)", sent, type(exc).__name__)
    return sent


def dispatch_new(sessions: sessionmaker[Session], queue: Queue, job_id: int) -> bool:
    """Dispatch a job committed with ``dispatched_at`` already set (the upload path: one commit fewer).
    When the queue is down, clear ``dispatched_at`` so the next reconcile round dispatches it."""
    try:
        queue.dispatch(job_id)
        return True
    except Exception as exc:
        log.warning("dispatch of job %s failed (%s: %s); the reconciler will dispatch it", job_id,
                    type(exc).__name__, exc)
    try:
        with session_scope(sessions) as s:
            s.execute(update(Job).where(Job.id == job_id).values(dispatched_at=None)
                      .execution_options(synchronize_session=False))
    except Exception as exc:  # then it waits for queued_redispatch_s instead
        log.warning("could not clear dispatched_at of job %s (%s)", job_id, type(exc).__name__)
    return False


def reconcile(sessions: sessionmaker[Session], queue: Queue, settings: Settings,
              now: dt.datetime | None = None, limit: int = 500) -> dict[str, int]:
    now = now or utcnow()
    counts = {"requeued": 0, "failed": 0, "dispatched": 0}
    with session_scope(sessions) as s:
        expired = list(s.execute(select(Job.id, Job.attempts, Job.max_attempts)
                                 .where(Job.status == "running", Job.lease_until < now).limit(limit)))
        for jid, attempts, max_attempts in expired:
            cond = (Job.id == jid) & (Job.status == "running") & (Job.lease_until < now)
            if attempts >= max_attempts:
                res = s.execute(update(Job).where(cond).values(
                    status="failed", lease_until=None, finished_at=now, updated_at=now,
                    error=f"lease expired on each of {attempts} attempts (the worker died or hung); "
                          "retry through the API once the cause is fixed")
                    .execution_options(synchronize_session=False))
                counts["failed"] += res.rowcount
            else:
                res = s.execute(update(Job).where(cond).values(
                    status="queued", worker_id=None, lease_until=None, dispatched_at=None, updated_at=now,
                    error=f"attempt {attempts}: lease expired (worker died or hung); re-dispatched")
                    .execution_options(synchronize_session=False))
                counts["requeued"] += res.rowcount
    stale = now - dt.timedelta(seconds=settings.queued_redispatch_s)
    with sessions() as s:
        ids = list(s.scalars(select(Job.id).where(
            Job.status == "queued", or_(Job.dispatched_at.is_(None), Job.dispatched_at < stale))
            .order_by(Job.id).limit(limit)))
    counts["dispatched"] = len(dispatch(sessions, queue, ids))
    if any(counts.values()):
        log.info("reconciler: %s", counts)
    return counts


def sweep_orphan_files(sessions: sessionmaker[Session], settings: Settings, now: float | None = None,
                       batch: int = 500) -> dict[str, int]:
    """Remove what a crash between writing an upload and committing its rows left behind: raw trip
    files no trip row refers to, and upload temp files, once older than ``orphan_age_s`` (no upload
    in flight is that old). Deleting is idempotent, so concurrent sweepers are harmless."""
    cutoff = (now if now is not None else time.time()) - settings.orphan_age_s
    counts = {"raw": 0, "temp": 0}
    for part in settings.tmp_dir.glob("upload-*.part") if settings.tmp_dir.is_dir() else ():
        if _older(part, cutoff):
            storage.remove(part)
            counts["temp"] += 1
    root = settings.data_dir
    old = [p for p in settings.trips_dir.glob("*/*/*") if p.is_file() and _older(p, cutoff)] \
        if settings.trips_dir.is_dir() else []
    for i in range(0, len(old), batch):
        chunk = {p.relative_to(root).as_posix(): p for p in old[i:i + batch]}
        with sessions() as s:
            known = set(s.scalars(select(Trip.storage_path).where(Trip.storage_path.in_(list(chunk)))))
        for rel, path in chunk.items():
            if rel not in known:
                storage.remove(path)
                counts["raw"] += 1
    if any(counts.values()):
        log.warning("removed orphan files left by interrupted uploads: %s", counts)
    return counts


def _older(path, cutoff: float) -> bool:
    try:
        return path.stat().st_mtime < cutoff
    except FileNotFoundError:  # removed meanwhile (another sweeper, or the upload finished)
        return False


class ReconcilerThread(threading.Thread):
    def __init__(self, sessions: sessionmaker[Session], queue: Queue, settings: Settings):
        super().__init__(daemon=True, name="reconciler")
        self.sessions, self.queue, self.settings = sessions, queue, settings
        self.stop = threading.Event()

    def run(self) -> None:
        next_sweep = 0.0
        while not self.stop.is_set():
            try:
                reconcile(self.sessions, self.queue, self.settings)
                if time.monotonic() >= next_sweep:
                    sweep_orphan_files(self.sessions, self.settings)
                    next_sweep = time.monotonic() + self.settings.orphan_sweep_interval_s
            except Exception:  # database or queue down: next round
                log.warning("reconciler round failed", exc_info=True)
            self.stop.wait(self.settings.reconcile_interval_s)
