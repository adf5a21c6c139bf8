"""The reconciler: the table is the truth, the queue may have lost messages.

Every ``reconcile_interval_s`` it re-dispatches

* ``queued`` jobs not dispatched within ``queued_redispatch_s`` (the queue was down at upload time,
  or a message was lost), and
* ``running`` jobs whose lease expired (their worker died: SIGKILL, OOM, power). Those go back to
  ``queued``; after ``max_attempts`` claims they are marked ``failed`` with the reason.

and every ``orphan_sweep_interval_s`` it moves raw files no row refers to into the quarantine folder and
removes upload temp files (:func:`sweep_orphan_files`): it never deletes a raw file, since after a
database restore from a backup the files uploaded since are the only data their rows can be rebuilt
from; ``liftmon reingest`` (:func:`reingest_quarantined`) does that. Every ``retention_sweep_interval_s``
it deletes the raw files past their tenant's retention (``app.services.retention.sweep``), on purpose.

Re-dispatch never multiplies queue messages: a dispatched job whose message may have been lost is
dispatched again only as far as the queue holds fewer messages than there are dispatched queued jobs
(:func:`reconcile`), so a backlog that workers are merely slow to drain is left alone.

Several reconcilers (one per worker process) may run at once: every transition is a conditional
UPDATE and a duplicate dispatch is dropped by :func:`app.jobs.runner.claim`.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.core.db import execute_dml, session_scope
from app.core.settings import Settings
from app.dispatch import Queue, dispatch, dispatch_new
from app.models import Job, Trip, utcnow
from app.services import rawstore, storage

log = logging.getLogger(__name__)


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
                res = execute_dml(s, update(Job).where(cond).values(
                    status="failed", lease_until=None, finished_at=now, updated_at=now,
                    error=f"lease expired on each of {attempts} attempts (the worker died or hung); "
                          "retry through the API once the cause is fixed")
                    .execution_options(synchronize_session=False))
                counts["failed"] += res.rowcount
            else:
                res = execute_dml(s, update(Job).where(cond).values(
                    status="queued", worker_id=None, lease_until=None, dispatched_at=None, updated_at=now,
                    error=f"attempt {attempts}: lease expired (worker died or hung); re-dispatched")
                    .execution_options(synchronize_session=False))
                counts["requeued"] += res.rowcount
    due = or_(Job.not_before.is_(None), Job.not_before <= now)
    with sessions() as s:
        # never dispatched (queue down at upload, or back from a transient failure): dispatch
        ids = list(s.scalars(select(Job.id).where(Job.status == "queued", Job.dispatched_at.is_(None), due)
                             .order_by(Job.id).limit(limit)))
        stale = now - dt.timedelta(seconds=settings.queued_redispatch_s)
        lost = _lost_messages(s, queue, stale, now) if len(ids) < limit else 0
        if lost:
            ids += list(s.scalars(select(Job.id).where(
                Job.status == "queued", Job.dispatched_at < stale, due)
                .order_by(Job.dispatched_at, Job.id).limit(min(lost, limit - len(ids)))))
    counts["dispatched"] = len(dispatch(sessions, queue, ids))
    if any(counts.values()):
        log.info("reconciler: %s", counts)
    return counts


def _lost_messages(s: Session, queue: Queue, stale: dt.datetime, now: dt.datetime) -> int:
    """How many dispatched queued jobs may have lost their message: dispatched jobs still queued
    minus the messages the queue holds (0 when the queue cannot be asked: then nothing is
    re-dispatched this round rather than everything). Messages waiting for a job whose back-off is
    not over yet are not counted either way."""
    stale_n = s.scalar(select(func.count()).select_from(Job).where(
        Job.status == "queued", Job.dispatched_at < stale))
    if not stale_n:
        return 0
    try:
        pending = queue.ping()
    except Exception as exc:  # queue down: dispatch would fail anyway
        log.warning("reconciler: queue unreachable (%s); no re-dispatch this round", type(exc).__name__)
        return 0
    dispatched = s.execute(select(func.count()).select_from(Job).where(
        Job.status == "queued", Job.dispatched_at.is_not(None))).scalar_one()
    return max(0, min(int(stale_n), int(dispatched) - pending))


def sweep_orphan_files(sessions: sessionmaker[Session], settings: Settings, now: float | None = None,
                       batch: int = 500) -> dict[str, int]:
    """Clear up what a crash between writing an upload and committing its rows left behind, once
    older than ``orphan_age_s`` (no upload in flight is that old): upload temp files are removed;
    raw trip files no trip row refers to are *moved* to the quarantine folder, keeping their path
    (``quarantine/<tenant>/<installation>/<file>``), never deleted, unless one is a verified copy of a
    stored trip (:func:`_copy_of_a_stored_trip`: its bytes are kept under the trip's own name).
    Idempotent, so concurrent sweepers are harmless."""
    cutoff = (now if now is not None else time.time()) - settings.orphan_age_s
    counts = {"quarantined": 0, "duplicates": 0, "temp": 0}
    for part in settings.tmp_dir.glob("upload-*.part") if settings.tmp_dir.is_dir() else ():
        if _older(part, cutoff):
            storage.remove(part)
            counts["temp"] += 1
    store = rawstore.for_settings(settings)
    old = [o.key for o in store.list(rawstore.TRIPS) if o.modified < cutoff]
    for i in range(0, len(old), batch):
        chunk = old[i:i + batch]
        with sessions() as s:
            known = set(s.scalars(select(Trip.storage_path).where(Trip.storage_path.in_(chunk))))
        for key in chunk:
            if key in known:
                continue
            if _copy_of_a_stored_trip(sessions, store, key):
                store.delete(key)
                counts["duplicates"] += 1
            elif store.quarantine(key):
                counts["quarantined"] += 1
    if counts["quarantined"]:
        log.warning("moved %d raw trip file(s) no trip row refers to into quarantine/ of %s (re-ingest them "
                    "with `liftmon reingest`)", counts["quarantined"], store.describe())
    if counts["temp"]:
        log.warning("removed %d upload temp file(s) left by interrupted uploads", counts["temp"])
    if counts["duplicates"]:
        log.info("removed %d unreferenced raw file(s) that are copies of stored trips (re-sent uploads)",
                 counts["duplicates"])
    return counts


def _copy_of_a_stored_trip(sessions: sessionmaker[Session], store, key: str) -> bool:
    """Whether an unreferenced raw file is a byte-for-byte copy of a stored trip of its installation: the
    leftover of an upload that was stored, then answered with an error (the store or the database
    went away before its row committed, and its removal failed too) and sent again. Its content is
    read and hashed, not taken from its name, before it may be removed."""
    import hashlib

    parts = key.split("/")
    if len(parts) != 4 or not parts[2].isdigit():
        return False
    sha = parts[3].split("-", 1)[0]
    with sessions() as s:
        stored = s.scalar(select(Trip.id).where(Trip.installation_id == int(parts[2]), Trip.sha256 == sha).limit(1))
    if stored is None:
        return False
    try:
        return hashlib.sha256(store.get(key)).hexdigest() == sha
    except FileNotFoundError:
        return False


def reingest_quarantined(sessions: sessionmaker[Session], queue: Queue | None, settings: Settings) -> dict[str, int]:
    """Re-ingest every quarantined raw file: parse and validate it again, insert its trip and job
    rows (as the upload did; tenant and installation from its path) and dispatch the job. A file
    whose trip is stored again (the same trip id and content) is just put back; one that cannot be
    ingested (its installation is gone, its content is invalid, another trip holds its id) stays
    in quarantine and is reported. Returns counts by outcome."""
    from app.services import trips as trip_service
    from app.services.tenants import Principal

    counts = {"reingested": 0, "already_stored": 0, "kept": 0}
    store = rawstore.for_settings(settings)
    for obj in sorted(store.list(rawstore.QUARANTINE), key=lambda o: o.key):
        parts = obj.key.split("/")
        tenant, inst = (parts[1], parts[2]) if len(parts) == 4 else ("", "")
        if not (tenant.isdigit() and inst.isdigit()):
            log.warning("reingest: %s is not under quarantine/<tenant>/<installation>/; kept", obj.key)
            counts["kept"] += 1
            continue
        who = Principal(tenant_id=int(tenant), role="admin", key_id="reingest")
        try:
            with sessions() as s:
                from app.services import installations

                installations.check_visible(s, who, int(inst))
            up = storage.Upload(settings.tmp_dir, cap=max(settings.max_upload_bytes, obj.size))
            up.write(store.get(obj.key))
            acc = trip_service.ingest(sessions, settings, who, int(inst), up, None, {})
        except Exception as exc:  # noqa: BLE001 - report and keep the file
            msg = getattr(exc, "message", None) or f"{type(exc).__name__}: {exc}"
            log.warning("reingest: %s kept in quarantine: %s", obj.key, msg)
            counts["kept"] += 1
            continue
        store.delete(obj.key)  # its content is stored again under the trip's own key
        if acc.created:
            counts["reingested"] += 1
            if queue is not None:
                dispatch_new(sessions, queue, acc.job_id)
        else:
            counts["already_stored"] += 1
        log.info("reingest: %s -> trip %s (%s), job %s", obj.key, acc.trip_id, acc.trip_uid, acc.job_id)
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
        from app.services import retention

        next_sweep = next_retention = 0.0
        while not self.stop.is_set():
            try:
                reconcile(self.sessions, self.queue, self.settings)
                if time.monotonic() >= next_sweep:
                    sweep_orphan_files(self.sessions, self.settings)
                    next_sweep = time.monotonic() + self.settings.orphan_sweep_interval_s
                if time.monotonic() >= next_retention:
                    next_retention = time.monotonic() + self.settings.retention_sweep_interval_s
                    retention.sweep(self.sessions, self.settings)
            except Exception:  # database or queue down: next round
                log.warning("reconciler round failed", exc_info=True)
            self.stop.wait(self.settings.reconcile_interval_s)


# -- command line: `liftmon reingest` ----------------------------------------------------------------

def cmd_reingest(args) -> int:
    """Re-ingest the quarantined raw files (see :func:`reingest_quarantined`); exit 1 if any stays."""
    from app.core.db import make_engine, make_sessionmaker
    from app.core.settings import get_settings

    over = {k: v for k, v in (("data_dir", getattr(args, "data_dir", None)),
                              ("database_url", getattr(args, "database_url", None)),
                              ("redis_url", getattr(args, "redis_url", None))) if v}
    settings = get_settings(**over)
    engine = make_engine(settings)
    queue = None if getattr(args, "no_dispatch", False) else Queue(settings)
    try:
        counts = reingest_quarantined(make_sessionmaker(engine), queue, settings)
    finally:
        if queue is not None:
            queue.close()
        engine.dispose()
    print(f"reingest: {counts['reingested']} trip(s) re-ingested, {counts['already_stored']} already stored, "
          f"{counts['kept']} kept in quarantine/ of {rawstore.for_settings(settings).describe()} (see the log for why)")
    return 1 if counts["kept"] else 0
