"""Benchmark ``job_process`` (issue 14): what running each analysis in a child process costs per job.

One test-bench trip (5.9 s at 1 kHz) is analysed again and again through :func:`app.jobs.runner.run_job`
(claim, analysis, results and ``done`` in one transaction, SQLite), with the analysis in the worker's
thread (``LIFTMON_JOB_SUBPROCESS=false``) and in the worker's child process (the default), for the
service's analysis and for the fast stand-in of the load tests (no sleep: the pure overhead). The child
is started and warmed up once, before the timed runs (timed separately: a worker pays it once per
thread, and again only after a child was killed).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
H: Any = None

#: issue 14: the child process' per-job overhead must stay small relative to an analysis
TARGET_OVERHEAD_SHARE = 0.10


def register(harness: ModuleType) -> None:
    global H
    H = harness
    harness.benchmark("job_process", "per-job cost of the analysis' child process (time and memory limits) "
                                     "against the analysis in the worker's thread")(bench_job_process)


def bench_job_process(ctx: Any) -> Any:
    sys.path.insert(0, str(ROOT))
    os.environ["LIFTMON_TEST_ANALYSIS_SLEEP_S"] = "0"  # the stand-in: no sleep, only its numpy binning
    from fastapi.testclient import TestClient
    from sqlalchemy import update

    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.core.settings import Settings
    from app.jobs import runner
    from app.main import create_app
    from app.models import Job
    from app.services.tenants import create_key
    from tests.app.factories import trip_bytes

    report = H.Report("job_process: run_job of one 5.9 s test-bench trip, analysis in the worker's thread vs "
                      "in its child process (SQLite)")
    with tempfile.TemporaryDirectory(prefix="liftmon-bench-jobs-") as tmp:
        base = Settings(data_dir=Path(tmp), job_subprocess=False)
        migrate(base.effective_database_url)
        engine = make_engine(base)
        sessions = make_sessionmaker(engine)
        with session_scope(sessions) as s:
            _, key = create_key(s, "bench", "admin")
        with TestClient(create_app(base)) as c:
            inst = c.post("/api/v1/installations", json={"name": "b", "preset": "test-bench"},
                          headers={"X-API-Key": key}).json()["id"]
            r = c.post(f"/api/v1/installations/{inst}/trips", content=trip_bytes("parquet", rate_hz=1000.0),
                       headers={"X-API-Key": key, "Content-Type": "application/vnd.apache.parquet"})
            assert r.status_code == 202, r.text
            job_id = r.json()["job_id"]

        def again(jc) -> str:
            with session_scope(sessions) as s:
                s.execute(update(Job).where(Job.id == job_id).values(status="queued", attempts=0, worker_id=None,
                                                                    not_before=None, started_at=None))
            out = runner.run_job(jc, job_id)
            assert out == "done", out
            return out

        medians: dict[tuple[str, bool], float] = {}
        for name, spec in (("service analysis", None), ("fast stand-in", "tests.app.fast_analysis:analyse_trip")):
            for sub in (False, True):
                jc = runner.JobContext.create(base.model_copy(update={"analysis": spec, "job_subprocess": sub,
                                                                      "warmup": True}), engine=engine)
                t0 = time.perf_counter()
                if jc.pool is not None:
                    jc.pool.prestart(1)
                    jc.pool._idle[0].wait_ready()
                again(jc)  # first call: compilation / cache loading, and the child's start
                first = time.perf_counter() - t0
                timing, _ = ctx.time(lambda: again(jc))
                medians[(name, sub)] = timing.median
                where = "child process" if sub else "worker thread"
                report.rows.append(H.Row(f"{name}, {where}", timing, {"first job incl. warm-up s": first}))
                if jc.pool is not None:
                    jc.pool.close()
        engine.dispose()
    for name in ("service analysis", "fast stand-in"):
        extra = medians[(name, True)] - medians[(name, False)]
        report.rows.append(H.Row(f"{name}: child process minus thread", None, {"overhead ms": extra * 1000}))
    share = (medians[("fast stand-in", True)] - medians[("fast stand-in", False)]) / medians[("service analysis", True)]
    report.targets.append(H.Target("per-job overhead of the child process (stand-in, child minus thread) / "
                                   "a service analysis' job", share, "<=", TARGET_OVERHEAD_SHARE))
    report.notes.append("The stand-in's difference is the round trip itself (request, the child's read and "
                        "parse of the raw file vs the thread's, the pickled result); the service analysis' "
                        "difference also carries its run-to-run spread.")
    return report
