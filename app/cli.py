"""Service commands of ``liftmon``: keys, migrate, worker, serve, upload, demo.

``register(subparsers)`` adds them to a parser; every command sets ``func`` and returns an exit
status. :func:`main` (the ``liftmon`` console script, also ``python -m app.cli``) composes them with
liftcore's domain commands (simulate, estimate, study, warmup). The commands parse and call: the
upload client is :mod:`app.client`, the demo fleet :mod:`app.demo`, logging :mod:`app.core.logs`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
from pathlib import Path
from typing import Sequence

log = logging.getLogger("liftmon")


def _settings(args: argparse.Namespace):
    from app.core.settings import get_settings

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


def _logging(settings) -> dict:
    """The one logging configuration (app.core.logs), at the settings' level and format; returned for uvicorn."""
    from app.core.logs import configure

    return configure(settings.log_level, settings.log_format)


# -- keys -------------------------------------------------------------------------------------------------

def cmd_keys_create(args: argparse.Namespace) -> int:
    from app.core.db import make_engine, make_sessionmaker, session_scope
    from app.core.errors import ServiceError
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
    from app.core.db import make_engine, make_sessionmaker, session_scope
    from app.core.errors import ServiceError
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

def cmd_reingest(args: argparse.Namespace) -> int:
    from app.jobs.reconciler import cmd_reingest as reingest

    _export_env(args)
    return reingest(args)


def cmd_retention(args: argparse.Namespace) -> int:
    """Run the retention sweep once (the workers' reconcilers run it every retention_sweep_interval_s)."""
    from app.core.db import make_engine, make_sessionmaker
    from app.services import rawstore, retention

    _export_env(args)
    settings = _settings(args)
    try:
        rawstore.check(settings)
    except rawstore.StoreMisconfigured as exc:
        print(f"liftmon retention: error: {exc}", file=sys.stderr)
        return 2
    engine = make_engine(settings)
    try:
        counts = retention.sweep(make_sessionmaker(engine), settings)
    finally:
        engine.dispose()
    print(f"retention: {counts['expired']} raw file(s) expired, {counts['kept_back']} kept back "
          f"(an alarm or a calibration came to rest on them)")
    return 0


def _migrate(settings, url: str, revision: str = "head") -> None:
    """The migrations, then (at head) what is derived from stored rows with live code, which the
    migrations themselves never import (``app.services.alarms.map_unmapped_profiles``)."""
    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.services.alarms import map_unmapped_profiles

    migrate(url, revision)
    if revision != "head":
        return
    engine = make_engine(settings, url)
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            map_unmapped_profiles(s)
    finally:
        engine.dispose()


def cmd_migrate(args: argparse.Namespace) -> int:
    settings = _settings(args)
    _migrate(settings, settings.effective_database_url, args.revision)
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
    settings = _settings(args)
    _logging(settings)
    exit_process(run_worker(settings, args.threads or settings.worker_threads, supervisor_pid=args.supervisor_pid))


# -- serve ------------------------------------------------------------------------------------------------

def _seed_demo(settings, args: argparse.Namespace) -> None:
    """For `serve --demo`: once the API answers, create an admin key for tenant 'demo' (printed once)
    and seed the demo fleet through the HTTP API, like `liftmon demo`."""
    from app.client import wait_until_ready
    from app.demo import demo_admin_key, seed_demo

    url = f"http://{args.host or settings.host}:{args.port or settings.port}"
    try:
        if not wait_until_ready(url, path="/healthz", timeout_s=60):
            raise TimeoutError(f"the API at {url} did not answer within 60 s")
        key = demo_admin_key(settings)
        print(f"\ndashboard: {url}/   (sign in with this key)\ndemo tenant admin key (shown once): {key}\n"
              f"API docs: {url}/docs   fleet API: {url}/api/v1/fleet\n", flush=True)
        n = 1000 if args.demo_installations is None else args.demo_installations
        failed = [o for o in seed_demo(url, key, installations=n, trips=args.demo_trips) if not o.ok]
        for o in failed:
            log.warning("demo: %s", o.describe())
    except Exception:
        log.exception("seeding the demo fleet failed")


def cmd_serve(args: argparse.Namespace) -> int:
    from app.jobs import supervisor

    _export_env(args)
    settings = _settings(args)
    log_config = _logging(settings)
    url = settings.effective_database_url
    from app.services import rawstore

    try:
        store = rawstore.check(settings)
    except rawstore.StoreMisconfigured as exc:
        print(f"liftmon serve: error: {exc}", file=sys.stderr)
        return 2
    if url.startswith("sqlite") or args.migrate:
        _migrate(settings, url)
    n = settings.workers if args.workers is None else args.workers
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "LIFTMON_DATA_DIR": str(settings.data_dir)}
    if args.demo:
        threading.Thread(target=_seed_demo, args=(settings, args), daemon=True, name="demo").start()
    host, port = args.host or settings.host, args.port or settings.port
    log.info("liftmon: dashboard on http://%s:%s/ (sign in with an API key; the API's docs at /docs), "
             "%d worker process(es), data in %s, raw trips in %s", host, port, n, settings.data_dir,
             store.describe())
    supervisor.exit_process(supervisor.serve(settings, host=host, port=port, workers=n,
                                             api_processes=args.api_processes or settings.api_processes,
                                             shutdown_timeout_s=settings.shutdown_timeout_s, env=env,
                                             log_config=log_config))


# -- upload -----------------------------------------------------------------------------------------------

def _client_key(args: argparse.Namespace, command: str, what: str) -> str | None:
    key = args.key or _settings(argparse.Namespace()).api_key
    if not key:
        print(f"liftmon {command}: error: --key ({what}; or $LIFTMON_API_KEY) is required", file=sys.stderr)
    return key


def cmd_upload(args: argparse.Namespace) -> int:
    from app.client import upload_paths
    from liftcore.progress import progress_bar

    key = _client_key(args, "upload", "an uploader or admin key")
    if not key:
        return 2
    with progress_bar(len(args.paths), "upload", unit="file", disable=len(args.paths) < 2) as bar:
        def done(outcome) -> None:
            bar.update(1)
            if not args.json:
                bar.write(outcome.describe(), file=sys.stdout if outcome.ok else sys.stderr)

        outcomes = upload_paths(args.url, key, args.installation, args.paths, retries=args.retries,
                                timeout=args.timeout, on_done=done)
    if args.json:
        json.dump([o.to_dict() for o in outcomes], sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0 if all(o.ok for o in outcomes) else 1


# -- demo -------------------------------------------------------------------------------------------------

def cmd_demo(args: argparse.Namespace) -> int:
    """Seed a demo fleet through the HTTP API: installations (admin key) and simulated trips."""
    from app.demo import DEMO_FLEET, seed_demo
    from liftcore.progress import progress_bar

    key = _client_key(args, "demo", "an admin key; `liftmon keys create --role admin`")
    if not key:
        return 2
    n = min(args.installations, len(DEMO_FLEET))
    with progress_bar(n * args.trips, "demo", unit="trip") as bar:
        def done(name, k, outcome) -> None:
            bar.update(1)
            if not args.json:
                bar.write(f"{name} trip {k}: " + ("ok" if outcome.ok else
                          f"failed ({outcome.status}): {outcome.body.get('detail')}"))

        outcomes = seed_demo(args.url, key, installations=n, trips=args.trips, rate_hz=args.rate,
                             threshold=args.threshold, on_trip=done)
    if args.json:
        json.dump([o.to_dict() for o in outcomes], sys.stdout, indent=2)
        sys.stdout.write("\n")
    return 0 if all(o.ok for o in outcomes) else 1


# -- registration -----------------------------------------------------------------------------------------

#: What `pip install 'liftmon[service]'` adds; a service command without them says so instead of a traceback.
SERVICE_MODULES = {"fastapi", "uvicorn", "sqlalchemy", "alembic", "huey", "psycopg", "redis", "prometheus_client",
                   "plotly", "httpx", "pydantic_settings", "starlette"}


def _needs_service(func):
    """A service command: run it, or explain that the service extra is missing."""
    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] not in SERVICE_MODULES:
                raise
            print(f"liftmon {args.command}: error: this command needs the service's packages (missing "
                  f"{exc.name!r}); install them with: pip install 'liftmon[service]'", file=sys.stderr)
            return 3
    run.__doc__ = func.__doc__
    return run


def register(sub: argparse._SubParsersAction) -> None:
    """Add the service commands to a ``liftmon`` sub-parser set."""
    k = sub.add_parser("keys", help="API keys: create (printed once) or revoke")
    ksub = k.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    kc = ksub.add_parser("create", help="create a key and print it once on stdout")
    kc.add_argument("--tenant", required=True, help="tenant name (created if new)")
    kc.add_argument("--role", required=True, choices=("uploader", "viewer", "operator", "admin"),
                    help="uploader: sends trips (of its installation if bound); viewer: reads; operator: reads "
                         "and acknowledges/resolves alarms; admin: everything")
    kc.add_argument("--installation", type=int, help="bind an uploader key to one installation id (a device)")
    kc.add_argument("--label", help="free text, e.g. the device's serial number")
    _service_options(kc)
    kc.set_defaults(func=_needs_service(cmd_keys_create))
    kr = ksub.add_parser("revoke", help="revoke a key by its id (the part after 'lm_'); API processes may "
                                         "still accept it for LIFTMON_API_KEY_CACHE_TTL_S (default 5 s)")
    kr.add_argument("key_id", help="the key's id: the part after 'lm_' and before the first '.'")
    _service_options(kr)
    kr.set_defaults(func=_needs_service(cmd_keys_revoke))

    ri = sub.add_parser("reingest", help="re-ingest raw trip files the orphan sweep moved to the quarantine folder "
                                          "(e.g. after a database restore): trips, jobs, dispatch")
    ri.add_argument("--no-dispatch", action="store_true", help="insert the jobs, leave dispatching to the reconciler")
    _service_options(ri)
    ri.set_defaults(func=_needs_service(cmd_reingest))

    rt = sub.add_parser("retention", help="delete the raw trip files past their tenant's retention now (their KPIs, "
                                          "profiles and alarms stay); the workers do it every hour")
    _service_options(rt)
    rt.set_defaults(func=_needs_service(cmd_retention))

    m = sub.add_parser("migrate", help="bring the database schema up to date (alembic upgrade)")
    m.add_argument("--revision", default="head", help="alembic revision to upgrade to")
    _service_options(m)
    m.set_defaults(func=_needs_service(cmd_migrate))

    w = sub.add_parser("worker", help="run a job worker (any number, on any machine)")
    w.add_argument("--threads", type=int, help="concurrent jobs in this process (default $LIFTMON_WORKER_THREADS or 1)")
    _shutdown_option(w)
    w.add_argument("--supervisor-pid", type=int, help=argparse.SUPPRESS)  # set by `serve`: exit when it dies
    _service_options(w)
    w.set_defaults(func=_needs_service(cmd_worker))

    s = sub.add_parser("serve", help="migrate (SQLite), start the API and the worker processes")
    s.add_argument("--host", help="address to bind (default $LIFTMON_HOST or 127.0.0.1)")
    s.add_argument("--port", type=int, help="port to bind (default $LIFTMON_PORT or 8000)")
    s.add_argument("--workers", type=int, help="worker processes (default $LIFTMON_WORKERS or 2)")
    s.add_argument("--api-processes", type=int, help="API server processes (default $LIFTMON_API_PROCESSES or 1)")
    s.add_argument("--migrate", action="store_true", help="also migrate a non-SQLite database")
    s.add_argument("--demo", action="store_true",
                   help="also seed a demo fleet (some installations with rail faults) through the API")
    s.add_argument("--demo-trips", type=int, default=6, metavar="N", help="trips per demo installation")
    s.add_argument("--demo-installations", type=int, default=None, metavar="N",
                   help="seed only the first N demo installations (default: all; the test-bench ones come first)")
    _shutdown_option(s)
    _service_options(s)
    s.set_defaults(func=_needs_service(cmd_serve))

    u = sub.add_parser("upload", help="upload trip files (retries; safe to re-run)")
    u.add_argument("paths", nargs="+", metavar="PATH", help="trip logs (.parquet, .csv or .json)")
    u.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    u.add_argument("--key", help="uploader or admin key (default $LIFTMON_API_KEY)")
    u.add_argument("--installation", type=int, required=True, help="installation id")
    u.add_argument("--retries", type=int, default=5, help="retries per file on connection errors and 429/5xx")
    u.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for one answer")
    u.add_argument("--json", action="store_true", help="print every file's outcome as JSON on stdout")
    u.set_defaults(func=_needs_service(cmd_upload))

    d = sub.add_parser("demo", help="seed a demo fleet (some with rail faults) through the HTTP API")
    d.add_argument("--url", default="http://127.0.0.1:8000", help="service base URL")
    d.add_argument("--key", help="admin key (default $LIFTMON_API_KEY)")
    d.add_argument("--installations", type=int, default=1000, metavar="N",
                   help="seed only the first N demo installations (default: all; the test-bench ones come first)")
    d.add_argument("--trips", type=int, default=6, help="trips per installation")
    d.add_argument("--rate", type=float, default=500.0, help="log rate (Hz)")
    d.add_argument("--threshold", type=float, default=None,
                   help="alarm threshold (N) of every installation (default: each its own, 5 N on the test "
                        "bench, 20 N on mid-rise lifts)")
    d.add_argument("--json", action="store_true", help="print every trip's upload outcome as JSON on stdout")
    d.set_defaults(func=_needs_service(cmd_demo))


def main(argv: Sequence[str] | None = None) -> int:
    """The whole ``liftmon`` command: liftcore's domain commands plus the service commands above
    (composed here because liftcore never imports app)."""
    from liftcore import cli as core_cli

    return core_cli.run(argv, core_cli.build_parser(extra=[register]))


if __name__ == "__main__":
    sys.exit(main())
