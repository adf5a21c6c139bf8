"""The ``study`` job kind: a selection study (:func:`liftcore.study.run.run_study`) run by a worker,
its progress written to the job row as the pairs finish.

The study is resumable (each finished pair is a file in its directory), so a study job that runs
again after its worker died, or after a hand-back at shutdown, continues where it stopped. Progress
is written under the same condition as every other transition (we still hold the job), at most
every :data:`PROGRESS_EVERY_S`, and always for the last unit.
"""

from __future__ import annotations

import logging
import time

from sqlalchemy import update

from app.core.db import session_scope
from app.models import Job, utcnow
from app.services import studies

log = logging.getLogger(__name__)

PROGRESS_EVERY_S = 0.5
#: a study may take hours (a full grid on 2 cores); the lease is still renewed every job_lease_s / 3,
#: so a dead worker's study is taken over as quickly as a trip's
TIMEOUT_S = 24 * 3600.0
#: worker processes of one study (the worker's own threads already share the machine)
STUDY_PROCESSES = 1


def _write_progress(ctx, job_id: int, worker_id: str, done: int, total: int, note: str) -> None:
    with session_scope(ctx.sessions) as s:
        s.execute(update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
                  .values(progress={"done": int(done), "total": int(total), "note": note[:200]}, updated_at=utcnow())
                  .execution_options(synchronize_session=False))


def run(ctx, job: Job, worker_id: str) -> dict:
    """Run the job's study into the tenant's study directory; returns the job's ``result``."""
    from liftcore.study.run import run_study

    p = job.params or {}
    out = studies.tenant_dir(ctx.settings.data_dir, job.tenant_id) / p["name"]
    last = [0.0]

    def progress(done: int, total: int, note: str) -> None:
        now = time.monotonic()
        if done < total and now - last[0] < PROGRESS_EVERY_S:
            return
        last[0] = now
        try:
            _write_progress(ctx, job.id, worker_id, done, total, note)
        except Exception:  # a database blip costs one progress update, not the study
            log.warning("study job %s: progress not recorded", job.id, exc_info=True)

    results = run_study(p.get("preset", "test-bench"), out, models=p.get("models"), sensors=p.get("sensors"),
                        n_trips=int(p.get("trips", 4)), jobs=STUDY_PROCESSES, progress=progress)
    from app.services import rawstore

    for f in sorted(out.rglob("*")):  # with an object store: the API, on another host, reads them there
        if f.is_file() and f.suffix in (".json", ".html"):
            rawstore.publish(ctx.settings, f)
    rec = results["recommendation"][0] if results["recommendation"] else None
    return {"name": p["name"], "pairs": len(results["pairs"]), "seconds": round(float(results["seconds"]), 1),
            "page": f"/study/{p['name']}",
            "recommendation": None if rec is None else {k: rec.get(k) for k in ("model", "groups", "sensors")},
            "findings_reproduced": sum(1 for f in results["findings"] if f.get("reproduced") == "yes"),
            "findings": len(results["findings"])}
