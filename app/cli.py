"""Service commands of ``liftmon``: keys, migrate, worker, serve, upload, demo.

``register(subparsers)`` adds them to a parser; every command sets ``func`` and returns an exit
status. :func:`main` (the ``liftmon`` console script, also ``python -m app.cli``) composes them with
liftcore's domain commands (simulate, estimate, study, warmup).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

log = logging.getLogger("liftmon")


def _settings(args: argparse.Namespace):
    from app.settings import get_settings

    over = {}
    if getattr(args, "data_dir", None):
        over["data_dir"] = args.data_dir
    if getattr(args, "database_url", None):
        over["database_url"] = args.database_url
    if getattr(args, "redis_url", None):
        over["redis_url"] = args.redis_url
    if getattr(args, "shutdown_timeout", None) is not None:
        over["shutdown_timeout_s"] = args.shutdown_timeout
    return get_settings(**over)


def _service_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", help="data directory (default: $LIFTMON_DATA_DIR or ./data)")
    p.add_argument("--database-url", help="SQLAlchemy URL (default: $LIFTMON_DATABASE_URL or SQLite in the data dir)")
    p.add_argument("--redis-url", help="dispatch through Redis (default: $LIFTMON_REDIS_URL, else SqliteHuey)")


def _shutdown_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shutdown-timeout", type=float, metavar="SECONDS",
                   help="on SIGTERM/SIGINT, running jobs finish or are handed back and the process exits within "
                        "this; then what is left is killed (default $LIFTMON_SHUTDOWN_TIMEOUT_S or 30)")


def _export_env(args: argparse.Namespace) -> None:
    """Hand command-line service options to child processes (workers) through the environment."""
    for opt, env in (("data_dir", "LIFTMON_DATA_DIR"), ("database_url", "LIFTMON_DATABASE_URL"),
                     ("redis_url", "LIFTMON_REDIS_URL"), ("shutdown_timeout", "LIFTMON_SHUTDOWN_TIMEOUT_S")):
        v = getattr(args, opt, None)
        if v:
            os.environ[env] = str(Path(v).resolve()) if opt == "data_dir" else str(v)


def _logging(level: str = "INFO") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


# -- keys -------------------------------------------------------------------------------------------------

def cmd_keys_create(args: argparse.Namespace) -> int:
    from app.db import make_engine, make_sessionmaker, session_scope
    from app.errors import ServiceError
    from app.services.tenants import create_key

    settings = _settings(args)
    engine = make_engine(settings)
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            row, key = create_key(s, args.tenant, args.role, installation_id=args.installation, label=args.label)
    except ServiceError as exc:
        print(f"liftmon keys create: error: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    # The key is shown once, on stdout alone so it can be captured; it is stored only as a hash.
    print(key)
    print(f"created {args.role} key {row.key_id} for tenant {args.tenant!r}; store it now, it is not shown again",
          file=sys.stderr)
    return 0


def cmd_keys_revoke(args: argparse.Namespace) -> int:
    from app.db import make_engine, make_sessionmaker, session_scope
    from app.errors import ServiceError
    from app.services.tenants import revoke_key

    engine = make_engine(_settings(args))
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            revoke_key(s, args.key_id)
    except ServiceError as exc:
        print(f"liftmon keys revoke: error: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    settings = _settings(args)
    print(f"revoked key {args.key_id} (running API processes stop accepting it within "
          f"{settings.api_key_cache_ttl_s:g} s, LIFTMON_API_KEY_CACHE_TTL_S)", file=sys.stderr)
    return 0


# -- migrate ----------------------------------------------------------------------------------------------

def cmd_migrate(args: argparse.Namespace) -> int:
    from app.db import migrate

    settings = _settings(args)
    migrate(settings.effective_database_url, args.revision)
    return 0


# -- worker -----------------------------------------------------------------------------------------------

def cmd_worker(args: argparse.Namespace) -> int:
    from app.jobs.supervisor import exit_process
    from app.jobs.worker import run_worker

    # Small matrices get ~30x slower with threaded BLAS; the variable must be set before numpy loads,
    # so re-exec once with it when we were started without it.
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        os.environ["OPENBLAS_NUM_THREADS"] = "1"
        _export_env(args)
        argv = [sys.executable, "-m", "app.cli", "worker"] + (["--threads", str(args.threads)] if args.threads else [])
        argv += ["--supervisor-pid", str(args.supervisor_pid)] if args.supervisor_pid else []
        os.execv(sys.executable, argv)
    _export_env(args)
    _logging(os.environ.get("LIFTMON_LOG_LEVEL", "INFO"))
    settings = _settings(args)
    exit_process(run_worker(settings, args.threads or settings.worker_threads, supervisor_pid=args.supervisor_pid))


# -- serve ------------------------------------------------------------------------------------------------

def _seed_demo(settings, args: argparse.Namespace) -> None:
    """For `serve --demo`: once the API answers, create an admin key for tenant 'demo' (printed once)
    and seed the demo fleet through the HTTP API, like `liftmon demo`."""
    import httpx

    from app.db import make_engine, make_sessionmaker, session_scope
    from app.services.tenants import create_key

    url = f"http://{args.host or settings.host}:{args.port or settings.port}"
    for _ in range(300):
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    engine = make_engine(settings)
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            _, key = create_key(s, "demo", "admin", label="serve --demo")
    finally:
        engine.dispose()
    print(f"\ndemo tenant admin key (shown once): {key}\nAPI docs: {url}/docs   fleet: {url}/api/v1/fleet\n",
          flush=True)
    ns = argparse.Namespace(url=url, key=key, installations=len(DEMO_FLEET), trips=args.demo_trips, rate=500.0,
                            threshold=5.0)
    try:
        cmd_demo(ns)
    except Exception:
        log.exception("seeding the demo fleet failed")


def cmd_serve(args: argparse.Namespace) -> int:
    from app.db import migrate
    from app.jobs import supervisor

    _export_env(args)
    _logging(os.environ.get("LIFTMON_LOG_LEVEL", "INFO"))
    settings = _settings(args)
    url = settings.effective_database_url
    if url.startswith("sqlite") or args.migrate:
        migrate(url)
    n = settings.workers if args.workers is None else args.workers
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "LIFTMON_DATA_DIR": str(settings.data_dir)}
    if args.demo:
        threading.Thread(target=_seed_demo, args=(settings, args), daemon=True, name="demo").start()
    host, port = args.host or settings.host, args.port or settings.port
    log.info("liftmon: API on http://%s:%s (docs at /docs), %d worker process(es), data in %s",
             host, port, n, settings.data_dir)
    supervisor.exit_process(supervisor.serve(settings, host=host, port=port, workers=n,
                                             api_processes=args.api_processes or settings.api_processes,
                                             shutdown_timeout_s=settings.shutdown_timeout_s, env=env))


# -- upload -----------------------------------------------------------------------------------------------

CONTENT_TYPE = {".parquet": "application/vnd.apache.parquet", ".csv": "text/csv", ".json": "application/json"}
RETRY_STATUS = {429, 502, 503, 504}


def upload_file(client, url: str, installation: int, path: Path, *, retries: int = 5, backoff: float = 0.5,
                params: dict | None = None) -> tuple[int, dict]:
    """POST one trip file; retries connection errors and 429/5xx with exponential backoff (honouring
    Retry-After). Re-sending is safe: the server answers an identical re-upload with the same ids."""
    import httpx

    ctype = CONTENT_TYPE.get(path.suffix.lower())
    if ctype is None:
        raise ValueError(f"{path}: unknown extension {path.suffix!r}; use .parquet, .csv or .json")
    data = path.read_bytes()
    endpoint = f"{url.rstrip('/')}/api/v1/installations/{installation}/trips"
    delay = backoff
    for attempt in range(retries + 1):
        try:
            r = client.post(endpoint, content=data, headers={"Content-Type": ctype}, params=params or {})
        except httpx.TransportError as exc:
            if attempt == retries:
                return 0, {"detail": f"{type(exc).__name__}: {exc}"}
        else:
            if r.status_code not in RETRY_STATUS or attempt == retries:
                try:
                    body = r.json()
                except ValueError:
                    body = {"detail": r.text[:500]}
                return r.status_code, body
            ra = r.headers.get("retry-after")
            if ra and ra.isdigit():
                delay = max(delay, float(ra))
        time.sleep(delay)
        delay = min(delay * 2, 30.0)
    return 0, {"detail": "unreachable"}  # pragma: no cover


def cmd_upload(args: argparse.Namespace) -> int:
    import httpx

    key = args.key or os.environ.get("LIFTMON_API_KEY")
    if not key:
        print("liftmon upload: error: --key (or $LIFTMON_API_KEY) is required", file=sys.stderr)
        return 2
    failed = 0
    with httpx.Client(headers={"Authorization": f"Bearer {key}"}, timeout=args.timeout) as client:
        for p in args.paths:
            path = Path(p)
            if not path.is_file():
                print(f"{p}: error: no such file", file=sys.stderr)
                failed += 1
                continue
            try:
                status, body = upload_file(client, args.url, args.installation, path, retries=args.retries)
            except ValueError as exc:
                print(f"error: {exc}", file=sys.stderr)
                failed += 1
                continue
            if status == 202:
                what = "accepted" if body.get("created") else "already stored"
                print(f"{p}: {what}: trip {body['trip_id']} ({body['trip_uid']}), job {body['job_id']}")
            else:
                failed += 1
                print(f"{p}: failed ({status or 'no response'}): {body.get('detail')}", file=sys.stderr)
                for prob in body.get("problems") or []:
                    print(f"    channel {prob.get('channel')!s} row {prob.get('row')!s}: {prob.get('message')}",
                          file=sys.stderr)
    return 1 if failed else 0


# -- demo -------------------------------------------------------------------------------------------------

DEMO_FLEET = [  # name, faults (liftcore.physics.rails.parse_fault specs)
    ("bench-healthy", []),
    ("bench-joint-1.25", ["joint:1.25:1.0"]),
    ("bench-joint-0.625", ["joint:0.625:1.5"]),
    ("bench-healthy-2", []),
]


def cmd_demo(args: argparse.Namespace) -> int:
    """Seed a demo fleet through the HTTP API: installations (admin key) and simulated trips."""
    import datetime as dt
    import tempfile

    import httpx

    from liftcore import io
    from liftcore.physics import params
    from liftcore.physics import rails
    from liftcore.physics import sensors
    from liftcore.physics import twin

    key = args.key or os.environ.get("LIFTMON_API_KEY")
    if not key:
        print("liftmon demo: error: --key (an admin key; `liftmon keys create --role admin`) is required",
              file=sys.stderr)
        return 2
    p = params.preset("test-bench")
    lo, hi = p.motion.lowest + 0.05, p.motion.highest - 0.05
    start = dt.datetime.now(dt.timezone.utc) - dt.timedelta(hours=args.trips)
    failed = 0
    with httpx.Client(headers={"Authorization": f"Bearer {key}"}, timeout=60) as client, \
            tempfile.TemporaryDirectory() as tmp:
        base = args.url.rstrip("/")
        for name, specs in DEMO_FLEET[: args.installations]:
            r = client.get(f"{base}/api/v1/installations", params={"limit": 1000})
            r.raise_for_status()
            found = [i for i in r.json()["items"] if i["name"] == f"demo-{name}"]
            if found:
                inst = found[0]
            else:
                r = client.post(f"{base}/api/v1/installations", json={
                    "name": f"demo-{name}", "preset": "test-bench",
                    "alarms": {"threshold_n": args.threshold, "k": 2, "n": 3}})
                r.raise_for_status()
                inst = r.json()
            faults = [rails.parse_fault(s) for s in specs]
            for k in range(args.trips):
                h0, h1 = (lo, hi) if k % 2 == 0 else (hi, lo)
                res = twin.simulate_trip(p, h0, h1, faults=faults, rate_hz=args.rate)
                tl = sensors.trip_log(res, trip_id=f"demo-{name}-{k:04d}", mode="service", faults=faults, seed=k,
                                      start_time=start + dt.timedelta(hours=k), installation=inst["name"])
                path = Path(tmp) / f"{name}-{k}.parquet"
                io.write_trip(tl, path)
                status, body = upload_file(client, base, inst["id"], path)
                ok = status == 202
                failed += not ok
                print(f"{inst['name']} trip {k}: {'ok' if ok else f'failed ({status}): ' + str(body.get('detail'))}")
    return 1 if failed else 0


# -- registration -----------------------------------------------------------------------------------------

def register(sub: argparse._SubParsersAction) -> None:
    """Add the service commands to a ``liftmon`` sub-parser set."""
    k = sub.add_parser("keys", help="API keys: create (printed once) or revoke")
    ksub = k.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    kc = ksub.add_parser("create", help="create a key and print it once on stdout")
    kc.add_argument("--tenant", required=True, help="tenant name (created if new)")
    kc.add_argument("--role", required=True, choices=("uploader", "viewer", "admin"))
    kc.add_argument("--installation", type=int, help="bind an uploader key to one installation id (a device)")
    kc.add_argument("--label", help="free text, e.g. the device's serial number")
    _service_options(kc)
    kc.set_defaults(func=cmd_keys_create)
    kr = ksub.add_parser("revoke", help="revoke a key by its id (the part after 'lm_'); API processes may "
                                         "still accept it for LIFTMON_API_KEY_CACHE_TTL_S (default 5 s)")
    kr.add_argument("key_id")
    _service_options(kr)
    kr.set_defaults(func=cmd_keys_revoke)

    m = sub.add_parser("migrate", help="bring the database schema up to date (alembic upgrade)")
    m.add_argument("--revision", default="head")
    _service_options(m)
    m.set_defaults(func=cmd_migrate)

    w = sub.add_parser("worker", help="run a job worker (any number, on any machine)")
    w.add_argument("--threads", type=int, help="concurrent jobs in this process (default $LIFTMON_WORKER_THREADS or 1)")
    _shutdown_option(w)
    w.add_argument("--supervisor-pid", type=int, help=argparse.SUPPRESS)  # set by `serve`: exit when it dies
    _service_options(w)
    w.set_defaults(func=cmd_worker)

    s = sub.add_parser("serve", help="migrate (SQLite), start the API and the worker processes")
    s.add_argument("--host")
    s.add_argument("--port", type=int)
    s.add_argument("--workers", type=int, help="worker processes (default $LIFTMON_WORKERS or 2)")
    s.add_argument("--api-processes", type=int, help="API server processes (default $LIFTMON_API_PROCESSES or 1)")
    s.add_argument("--migrate", action="store_true", help="also migrate a non-SQLite database")
    s.add_argument("--demo", action="store_true",
                   help="also seed a demo fleet (some installations with rail faults) through the API")
    s.add_argument("--demo-trips", type=int, default=6, metavar="N", help="trips per demo installation")
    _shutdown_option(s)
    _service_options(s)
    s.set_defaults(func=cmd_serve)

    u = sub.add_parser("upload", help="upload trip files (retries; safe to re-run)")
    u.add_argument("paths", nargs="+", metavar="PATH")
    u.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    u.add_argument("--key", help="uploader or admin key (default $LIFTMON_API_KEY)")
    u.add_argument("--installation", type=int, required=True, help="installation id")
    u.add_argument("--retries", type=int, default=5)
    u.add_argument("--timeout", type=float, default=60.0)
    u.set_defaults(func=cmd_upload)

    d = sub.add_parser("demo", help="seed a demo fleet (some with rail faults) through the HTTP API")
    d.add_argument("--url", default="http://127.0.0.1:8000")
    d.add_argument("--key", help="admin key (default $LIFTMON_API_KEY)")
    d.add_argument("--installations", type=int, default=len(DEMO_FLEET))
    d.add_argument("--trips", type=int, default=6, help="trips per installation")
    d.add_argument("--rate", type=float, default=500.0, help="log rate (Hz)")
    d.add_argument("--threshold", type=float, default=5.0, help="alarm threshold (N)")
    d.set_defaults(func=cmd_demo)


def main(argv: Sequence[str] | None = None) -> int:
    """The whole ``liftmon`` command: liftcore's domain commands plus the service commands above
    (composed here because liftcore never imports app)."""
    from liftcore import cli as core_cli

    return core_cli.run(argv, core_cli.build_parser(extra=[register]))


if __name__ == "__main__":
    sys.exit(main())
