"""Issue 26's capacity plan, measured: the whole pipeline (upload -> object store -> analysis -> KPIs ->
alarms) on PostgreSQL + Redis + an S3 protocol server (moto's, its own process) with N worker processes,
for a fixed time, on a synthetic fleet mix.

The fleet: drawn lifts (``DrawnLift``) of both presets, their trips the day's mix of patterns
(``trip_patterns.DEFAULT_MIX``: floor-to-floor, full travel, re-levelling, inspection, interrupted) with
loads as passengers bring them, logged at ``--rate-hz``; each upload a distinct trip id. The API (its own
data directory) and the workers (each their own) share only PostgreSQL, Redis and the bucket. After a
warm-up (the workers' compile, each installation's first tuning), uploads are paced to keep a small
backlog (the workers never starve, the queue does not balloon) for ``--seconds``; then:

* trips analysed per second, per worker process and per worker CPU-second (user + system of the worker
  processes and their analysis children, from /proc);
* upload latency, median and p99, under that load;
* database growth per 1,000 trips (``pg_database_size``) and object-store growth per 1,000 trips.

    python benchmarks/capacity.py --workers 2 --seconds 120 --lifts 4
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import os
import statistics
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_service as svc  # noqa: E402

CREDENTIALS = {"AWS_ACCESS_KEY_ID": "liftmon-bench", "AWS_SECRET_ACCESS_KEY": "liftmon-bench-secret",
               "AWS_DEFAULT_REGION": "us-east-1"}


@contextlib.contextmanager
def moto_server():
    import socket

    port = svc._free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(300):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(10)


def fleet_trips(lifts: int, distinct: int, rate_hz: float, seed: int = 26) -> dict[str, list]:
    """Per drawn lift (``preset-seed``), ``distinct`` trip logs of the day's mix."""
    import numpy as np

    from liftcore.physics import trip_patterns
    from liftcore.physics.mismatch import DrawnLift

    out = {}
    presets = ["test-bench", "mid-rise"]
    for k in range(lifts):
        lift = DrawnLift.draw(presets[k % 2], seed + k)
        rng = np.random.default_rng(seed + k)
        stops = trip_patterns.landings(lift.params)
        plans = trip_patterns.plan_trips(rng, distinct, lift.params, stops, trip_patterns.DEFAULT_MIX)
        out[f"{lift.preset}-{lift.seed}"] = [trip_patterns.trip_log(lift, p, j, rate_hz=rate_hz)
                                            for j, p in enumerate(plans)]
        print(f"  {lift.preset}-{lift.seed}: {distinct} trips simulated", flush=True)
    return out


def bodies_for(logs, n: int, tag: str, t0: dt.datetime) -> list[bytes]:
    from liftcore.trip.codecs import write_trip_bytes

    out = []
    for i in range(n):
        log = logs[i % len(logs)]
        meta = log.meta.model_copy(update={"trip_id": f"{tag}-{i:06d}", "start_time": t0 + dt.timedelta(minutes=i)})
        out.append(write_trip_bytes(type(log)(meta, log.columns), "parquet"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--lifts", type=int, default=4, help="drawn lifts, presets alternating")
    ap.add_argument("--distinct", type=int, default=12, help="distinct simulated trips per lift")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--backlog", type=int, default=3, help="queued jobs kept per worker while measuring")
    args = ap.parse_args(argv)

    admin = svc._pg_admin_url()
    if admin is None or svc._pg_reachable(admin):
        print("needs PostgreSQL (LIFTMON_BENCH_PG)", file=sys.stderr)
        return 2
    print(f"simulating the fleet's trips ({args.lifts} lifts x {args.distinct}, {args.rate_hz:g} Hz)", flush=True)
    trips = fleet_trips(args.lifts, args.distinct, args.rate_hz)
    with svc.scratch_pg(admin, "capacity") as pg, svc.redis_queue(svc.REDIS_DEFAULT, "cap") as queue, \
            moto_server() as s3_url, contextlib.ExitStack() as stack:
        if queue is None:
            print("needs Redis at 127.0.0.1:6379", file=sys.stderr)
            return 2
        os.environ.update(CREDENTIALS)
        from app.services import rawstore

        bucket = f"liftmon-capacity-{uuid.uuid4().hex[:8]}"
        s3 = rawstore._s3_client(s3_url)
        s3.create_bucket(Bucket=bucket)
        import tempfile

        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="liftmon-capacity-")))
        base_env = {**svc._service_env(tmp / "api", pg, svc.REDIS_DEFAULT, queue), **CREDENTIALS,
                    "LIFTMON_STORAGE_URL": f"s3://{bucket}/raw", "LIFTMON_S3_ENDPOINT_URL": s3_url}
        subprocess.run([sys.executable, "-m", "app.cli", "migrate"], env=base_env, cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL)
        from app.core.db import make_engine, make_sessionmaker, session_scope
        from app.core.settings import Settings
        from app.services.tenants import create_key

        engine = make_engine(Settings(database_url=pg, data_dir=tmp / "api"))
        stack.callback(engine.dispose)
        sessions = make_sessionmaker(engine)
        with session_scope(sessions) as s:
            _, key = create_key(s, "capacity", "admin")
        server = svc.Server(tmp / "api", base_env)
        (tmp / "api").mkdir(parents=True, exist_ok=True)
        server.start()
        stack.callback(server.stop)
        import httpx

        insts = {}
        for name in trips:
            r = httpx.post(f"{server.url}/api/v1/installations", json={"name": name, "preset": name.rsplit("-", 1)[0]},
                           headers={"X-API-Key": key}, timeout=30)
            r.raise_for_status()
            insts[name] = r.json()["id"]
        workers = []
        for k in range(args.workers):
            env = {**base_env, "LIFTMON_DATA_DIR": str(tmp / f"worker-{k}")}
            log = (tmp / f"worker-{k}.log").open("ab")
            workers.append(subprocess.Popen([sys.executable, "-m", "app.cli", "worker"], env=env, cwd=ROOT,
                                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True))

        def stop_workers():
            for p in workers:
                p.terminate()
            for p in workers:
                try:
                    p.wait(40)
                except subprocess.TimeoutExpired:
                    p.kill()
        stack.callback(stop_workers)

        from sqlalchemy import func, select, text

        from app.models import Job

        def counts():
            with sessions() as s:
                done = s.scalar(select(func.count()).select_from(Job).where(Job.status == "done"))
                waiting = s.scalar(select(func.count()).select_from(Job).where(Job.status.in_(("queued", "running"))))
                failed = s.scalar(select(func.count()).select_from(Job).where(Job.status == "failed"))
                size = s.scalar(text("SELECT pg_database_size(current_database())"))
            return int(done), int(waiting), int(failed), int(size)

        def bucket_bytes():
            total = 0
            for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket):
                total += sum(o["Size"] for o in page.get("Contents", []))
            return total

        t0 = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=30)
        per_lift = max(4, int(args.seconds * 40 / len(trips)))
        queues = {name: bodies_for(logs, per_lift, name, t0) for name, logs in trips.items()}
        print(f"warm-up: {len(trips) * 2} trips (compile, each installation's first tuning)", flush=True)
        up = httpx.Client(timeout=60, headers={"X-API-Key": key, "Content-Type": svc.PARQUET})
        stack.callback(up.close)
        for name in trips:
            for _ in range(2):
                up.post(f"{server.url}/api/v1/installations/{insts[name]}/trips", content=queues[name].pop()).raise_for_status()
        deadline = time.monotonic() + 900
        while counts()[0] < len(trips) * 2 and time.monotonic() < deadline:
            time.sleep(1)
        done0, _, _, db0 = counts()
        store0 = bucket_bytes()
        cpu0 = sum(svc._proc_cpu(p.pid) for p in workers)
        print(f"measuring for {args.seconds:g} s with {args.workers} workers ...", flush=True)
        latencies: list[float] = []
        stop = threading.Event()

        def uploader():
            names = list(trips)
            i = 0
            while not stop.is_set():
                if counts()[1] >= args.backlog * args.workers:
                    time.sleep(0.1)
                    continue
                name = names[i % len(names)]
                i += 1
                if not queues[name]:
                    continue
                t = time.perf_counter()
                r = up.post(f"{server.url}/api/v1/installations/{insts[name]}/trips", content=queues[name].pop())
                latencies.append(time.perf_counter() - t)
                if r.status_code != 202:
                    print(f"upload answered {r.status_code}: {r.text[:200]}", flush=True)

        th = threading.Thread(target=uploader, daemon=True)
        start = time.monotonic()
        th.start()
        time.sleep(args.seconds)
        stop.set()
        th.join(30)
        elapsed = time.monotonic() - start
        done1, waiting, failed, db1 = counts()
        cpu1 = sum(svc._proc_cpu(p.pid) for p in workers)
        store1 = bucket_bytes()
        n = done1 - done0
        print(f"\ncapacity: {args.workers} worker processes on {os.cpu_count()} cores, {len(trips)} lifts "
              f"({', '.join(trips)}), day mix at {args.rate_hz:g} Hz; {elapsed:.0f} s measured")
        print(f"  trips analysed       {n} ({n / elapsed:.2f}/s, {n / elapsed / args.workers:.2f}/s per worker process)")
        print(f"  worker CPU           {cpu1 - cpu0:.1f} s: {n / max(cpu1 - cpu0, 1e-9):.2f} trips per worker CPU-second")
        if latencies:
            q = sorted(latencies)
            print(f"  upload latency       median {statistics.median(q) * 1000:.0f} ms, p99 "
                  f"{q[min(len(q) - 1, int(0.99 * len(q)))] * 1000:.0f} ms ({len(q)} uploads)")
        if n:
            print(f"  database growth      {(db1 - db0) / n * 1000 / 1e6:.1f} MB per 1,000 trips")
            print(f"  object-store growth  {(store1 - store0) / n * 1000 / 1e6:.1f} MB per 1,000 trips")
        print(f"  left queued/running {waiting}, failed {failed}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
