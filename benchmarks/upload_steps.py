"""CPU time per step of one upload's server side, for several checkouts side by side.

Not in ``run.py``: a diagnosis of ``run.py upload``'s "server CPU per upload". Each checkout's app runs
in a child process of its own (its code first on ``sys.path``, a temp data dir, SQLite, or with
``--pg`` a scratch PostgreSQL database and a Redis queue), driven in one thread through httpx's
ASGITransport with ``anyio.to_thread.run_sync`` run inline, so that the thread's CPU time
(``time.thread_time``) is the whole request's. The upload's service functions are wrapped with
timers (a name a checkout does not have is skipped); the children take blocks of uploads in turn
(order reversed every round), the same Parquet trip bodies (this checkout's
``tests.app.factories.trip_bytes``, as ``run.py upload``) for all. Printed: the median over uploads
of each step's CPU ms, and each checkout's ratio to the last one given.

    python benchmarks/upload_steps.py . /tmp/pre-layout            # this checkout against another
    python benchmarks/upload_steps.py --pg --rounds 20 . /tmp/before /tmp/pre-layout

Steps nest: ``parse`` holds ``read_trip_bytes``, ``validate`` and the footer check; ``ingest`` holds
everything from parsing to the commit; "outside" is the request minus ingest and the dispatch
(routing, middleware, authentication, collecting the body, the answer).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

#: (module, attribute, label): what is timed in each child; methods as "Class.method".
STEPS = [
    ("app.services.trips", "ingest", "ingest"),
    ("app.services.trips", "parse", "parse"),
    ("liftcore.trip", "read_trip_bytes", "parse: read_trip_bytes"),
    ("liftcore.trip", "_check_parquet_footer", "parse: Parquet footer check"),
    ("liftcore.trip", "validate", "parse: validate"),
    ("app.services.trips", "installation_travel", "installation travel (query)"),
    ("app.services.trips", "check_analysable", "check_analysable (w/o travel)"),
    ("app.services.storage", "Upload.finish", "write + sha256 + fsync"),
    ("app.services.trips", "place", "place (rename, fsync dir)"),
    ("app.services.calibrations", "is_commissioning", "is_commissioning"),
    ("app.services.trips", "_record", "record (transaction)"),
    ("app.services.trips", "_queued_jobs", "record: queued-jobs quota"),
    ("app.api.trips", "dispatch_new", "dispatch (enqueue)"),
    ("app.api.routes", "dispatch_new", "dispatch (enqueue)"),  # the name before the routes were split
]
REQUEST = "request (server side)"
OUTSIDE = "outside ingest + dispatch"

_CHILD = r'''
import asyncio, functools, importlib, json, os, pickle, sys, time
checkout, bodies_path, steps = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
sys.path.insert(0, checkout)
os.chdir(checkout)
import anyio.to_thread

async def _inline(func, *args, **kw):  # the request's thread-pool work on this thread
    return func(*args)

anyio.to_thread.run_sync = _inline
import httpx
from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
from app.main import create_app
from app.services.tenants import create_key
from app.core.settings import Settings

acc = {}
def wrap(module, attr, label):
    try:
        obj = importlib.import_module(module)
    except ImportError:
        return
    *owner, name = attr.split(".")
    for o in owner:
        obj = getattr(obj, o)
    f = getattr(obj, name, None)
    if f is None:
        return
    @functools.wraps(f)
    def timed(*a, **k):
        t = time.thread_time()
        try:
            return f(*a, **k)
        finally:
            acc[label] = acc.get(label, 0.0) + time.thread_time() - t
    setattr(obj, name, timed)

for module, attr, label in steps:
    wrap(module, attr, label)
settings = Settings()
migrate(settings.effective_database_url)
engine = make_engine(settings)
with session_scope(make_sessionmaker(engine)) as s:
    _, key = create_key(s, "steps", "admin")
engine.dispose()
with open(bodies_path, "rb") as fh:
    bodies = pickle.load(fh)
app = create_app(settings)
headers = {"X-API-Key": key, "Content-Type": "application/vnd.apache.parquet"}

async def main():
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://steps") as c:
            r = await c.post("/api/v1/installations", json={"name": "steps", "preset": "test-bench"},
                             headers={"X-API-Key": key})
            r.raise_for_status()
            url = f"/api/v1/installations/{r.json()['id']}/trips"
            i = 0
            print("ready", flush=True)
            for line in sys.stdin:  # "N": N uploads, answered with their per-step times
                block = []
                for _ in range(int(line)):
                    acc.clear()
                    req = c.build_request("POST", url, content=bodies[i % len(bodies)], headers=headers)
                    i += 1
                    t = time.thread_time()
                    r = await transport.handle_async_request(req)
                    await r.aread()
                    acc["REQUEST"] = time.thread_time() - t
                    if r.status_code != 202:
                        raise SystemExit(f"upload answered {r.status_code}")
                    block.append(dict(acc))
                print(json.dumps(block), flush=True)

asyncio.run(main())
'''


def _bodies(n: int, path: Path) -> None:
    sys.path.insert(0, str(ROOT))
    from tests.app.factories import trip_bytes

    bodies = [trip_bytes("parquet", trip_id=f"steps-{i:05d}", rate_hz=1000.0, seed=i, up=bool(i % 2))
              for i in range(n)]
    path.write_bytes(pickle.dumps(bodies))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkouts", nargs="+", type=Path, help="checkouts to compare (ratios: to the last one)")
    ap.add_argument("--warmup", type=int, default=20, help="uploads per checkout before timing")
    ap.add_argument("--block", type=int, default=10, help="uploads per checkout and round")
    ap.add_argument("--rounds", type=int, default=30, help="rounds (the checkouts take turns)")
    ap.add_argument("--pg", action="store_true", help="PostgreSQL + Redis (scratch database and queue) "
                                                      "instead of SQLite")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from benchmarks.bench_service import REDIS_DEFAULT, _pg_admin_url, redis_queue, scratch_pg

    checkouts = [c.resolve() for c in args.checkouts]
    steps = [(m, a, label.replace(REQUEST, "REQUEST")) for m, a, label in STEPS]
    with tempfile.TemporaryDirectory(prefix="upload-steps-") as tmp, contextlib.ExitStack() as stack:
        bodies = Path(tmp) / "bodies.pkl"
        _bodies(min(200, args.warmup + args.block * args.rounds), bodies)
        procs = []
        for i, checkout in enumerate(checkouts):
            env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
            env.update(LIFTMON_DATA_DIR=str(Path(tmp) / f"data{i}"), LIFTMON_LOG_LEVEL="warning")
            if args.pg:
                env["LIFTMON_DATABASE_URL"] = stack.enter_context(scratch_pg(_pg_admin_url(), f"steps{i}"))
                queue = stack.enter_context(redis_queue(REDIS_DEFAULT, f"steps{i}"))
                if queue:
                    env.update(LIFTMON_REDIS_URL=REDIS_DEFAULT, LIFTMON_QUEUE_NAME=queue)
            p = subprocess.Popen([sys.executable, "-c", _CHILD, str(checkout), str(bodies), json.dumps(steps)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
            stack.callback(p.wait, 30)
            stack.callback(p.stdin.close)
            procs.append(p)
            if p.stdout.readline().strip() != "ready":
                raise SystemExit(f"{checkout}: the app did not start")

        def run(p: subprocess.Popen, n: int) -> list[dict[str, float]]:
            p.stdin.write(f"{n}\n")
            p.stdin.flush()
            return json.loads(p.stdout.readline())

        for p in procs:
            run(p, args.warmup)
        rows: list[list[dict[str, float]]] = [[] for _ in checkouts]
        for r in range(args.rounds):
            order = list(range(len(procs)))[::(-1 if r % 2 else 1)]
            for i in order:
                rows[i] += run(procs[i], args.block)
    for per in rows:
        for x in per:
            x[REQUEST] = x.pop("REQUEST")
            x[OUTSIDE] = x[REQUEST] - x.get("ingest", 0.0) - x.get("dispatch (enqueue)", 0.0)
    labels = list(dict.fromkeys([label for _, _, label in STEPS] + [REQUEST, OUTSIDE]))
    names = [c.name or str(c) for c in checkouts]
    head = f"{'CPU ms per upload (median)':34s}" + "".join(f"{n[:12]:>13s}" for n in names)
    head += "".join(f"{n[:8] + '/' + names[-1][:8]:>19s}" for n in names[:-1])
    print(head)
    for label in labels:
        v = [statistics.median(x.get(label, 0.0) for x in per) * 1000 for per in rows]
        if not any(v):
            continue
        ratios = "".join(f"{a / v[-1]:19.2f}" if v[-1] else f"{'-':>19s}" for a in v[:-1])
        print(f"{label:34s}" + "".join(f"{a:13.3f}" for a in v) + ratios)
    print(f"{len(rows[0])} uploads per checkout ({'PostgreSQL + Redis' if args.pg else 'SQLite + SqliteHuey'}), "
          f"rounds of {args.block} alternating; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
