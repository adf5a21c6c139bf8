"""Issue 11's service figure: a calibration *job* from two commissioning trips, beside the library's
``liftcore.calibration.calibrate`` on the same two logs, measured in the same run on one core.

The trips are bench_calibration's (the mid-rise lift drawn with seed 3, two round trips at 1 kHz,
empty and rated), uploaded once over the API to an installation on SQLite. Timed, per repeat:

* ``job``: ``POST /api/v1/installations/ID/calibrations`` (reads both stored trips to check their
  channels, queues the job) and then the job's run in this process (``app.jobs.runner.run_job``:
  claim, read the raw files, calibrate, write the twin version and ``done`` in one transaction);
* the reference: ``calibrate`` on the two logs already in memory.

The difference is the service's share (reading and decoding the stored Parquet files twice, the
database). Target: the job under 10 s (issue 11). The trips' own analysis jobs are not run.

Registered in ``run.py`` as ``calibration_job``; also runs on its own::

    python benchmarks/bench_calibration_job.py [--repeat N]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from bench_calibration import TARGET_S  # noqa: E402  (issue 11: under 10 s on one core)


def register(harness: ModuleType) -> None:
    def bench_calibration_job(ctx):
        return report(ctx, harness)

    harness.benchmark("calibration_job", "a calibration job through the service (POST + worker run) from two "
                                         "mid-rise commissioning trips vs the library call")(bench_calibration_job)


def report(ctx, harness: ModuleType):
    import warnings

    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from bench_calibration import problem
    from fastapi.testclient import TestClient

    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.core.settings import Settings
    from app.jobs import runner
    from app.main import create_app
    from app.services.tenants import create_key
    from liftcore.calibration.calibrate import calibrate
    from liftcore.trip.codecs import write_trip_bytes

    Report, Row, Target = harness.Report, harness.Row, harness.Target
    model, logs, _ = problem()
    with tempfile.TemporaryDirectory(prefix="liftmon-bench-cal-") as tmp:
        settings = Settings(data_dir=Path(tmp), database_url=f"sqlite:///{tmp}/liftmon.db",
                            max_upload_bytes=256 * 1024 * 1024)
        migrate(settings.database_url)
        engine = make_engine(settings)
        with session_scope(make_sessionmaker(engine)) as s:
            _, key = create_key(s, "bench", "admin")
        engine.dispose()
        app = create_app(settings)
        with TestClient(app) as client:
            h = {"X-API-Key": key}
            iid = client.post("/api/v1/installations", json={"name": "mid", "preset": "mid-rise"}, headers=h).json()["id"]
            trip_ids, size = [], 0
            for log in logs:
                body = write_trip_bytes(log, "parquet")
                size += len(body)
                r = client.post(f"/api/v1/installations/{iid}/trips", content=body,
                                headers={**h, "Content-Type": "application/vnd.apache.parquet"})
                assert r.status_code == 202 and r.json()["commissioning"], r.text
                trip_ids.append(r.json()["trip_id"])
            jctx = runner.JobContext.create(settings)
            verdicts = []

            def job():
                r = client.post(f"/api/v1/installations/{iid}/calibrations", json={"trip_ids": trip_ids}, headers=h)
                assert r.status_code == 202, r.text
                assert runner.run_job(jctx, r.json()["id"]) == "done"
                made = client.get(f"/api/v1/installations/{iid}/calibrations/{r.json()['id']}", headers=h).json()
                verdicts.append(made["twin_version"]["activatable"])

            t0 = time.perf_counter()
            job()
            warm = time.perf_counter() - t0
            t_lib, _ = ctx.time(lambda: calibrate(logs, "mid-rise"))
            t_job, _ = ctx.time(job)
            jctx.engine.dispose()
    rep = Report(f"calibration job: mid-rise, two commissioning round trips of {logs[0].n_rows} samples "
                 f"({size / 1e6:.1f} MB of Parquet), SQLite")
    rep.rows.append(Row("warm-up: first job in this process", harness.Timing((warm,)),
                        note="includes loading the compiled output function for calls from Python"))
    rep.rows.append(Row("reference: calibrate() on the logs in memory", t_lib))
    rep.rows.append(Row("calibration job (POST + run_job)", t_job,
                        figures={"ratio_to_library": t_job.median / t_lib.median}))
    rep.targets.append(Target("calibration job from two commissioning trips", t_job.median, "<=", TARGET_S, "s"))
    rep.notes.append(f"job {t_job.median:.2f} s, library {t_lib.median:.2f} s: the service adds "
                     f"{t_job.median - t_lib.median:.2f} s (reading the stored trips, the database); "
                     f"every fit activatable: {all(verdicts)}")
    rep.info.update({"job_s": t_job.median, "library_s": t_lib.median, "warmup_s": warm,
                     "activatable": all(verdicts)})
    return rep


def main(argv: list[str] | None = None) -> int:
    import argparse

    import run as harness

    parser = argparse.ArgumentParser(description="Issue 11: a calibration job from two commissioning trips")
    parser.add_argument("--repeat", type=int, default=3, metavar="N", help="timed repeats (medians)")
    args = parser.parse_args(argv)
    ctx = harness.Context(repeat=args.repeat)
    harness.print_report(report(ctx, harness), ctx.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
