"""Service benchmarks of issue 5: trip-upload throughput/latency and KPI-history query latency.

Registered from ``run.py`` by :func:`register` (``run.py`` passes itself, so the benchmarks land in the
runner's registry whether it runs as ``__main__`` or is imported).

* ``upload``: a real ``uvicorn`` server of the app (subprocess, 127.0.0.1, an ephemeral port) with the
  embedded defaults (SQLite database and SqliteHuey queue in a temporary data dir), and, when PostgreSQL
  is reachable, the same against a scratch PostgreSQL database with RedisHuey. The load generator
  (asyncio + httpx) runs in this process on loopback and shares the machine's CPUs with the server.
  No worker runs: an upload only writes the file, commits the trip and job rows and enqueues the id.
* ``history``: ``GET /api/v1/installations/{id}/kpis`` on an installation with 100 000 trips in a scratch
  PostgreSQL database (bulk insert, ANALYZE), through the same real server.

Everything started here (server processes, scratch databases, Redis keys, temp dirs) is removed in
``finally`` blocks, also when a benchmark fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parent.parent

H: ModuleType  # the runner module (Report, Row, Target, Timing, Context, benchmark), set by register()

# Targets of issue 5
UPLOAD_TARGET_RATE = 100.0  # accepted uploads/s ...
UPLOAD_TARGET_P99_MS = 200.0  # ... with p99 latency under 200 ms
HISTORY_TARGET_P95_MS = 50.0  # history query p95 under 50 ms, 100 000 trips on PostgreSQL

# Load bounds per (backend, concurrency): whichever comes first. Split into ``--repeat`` rounds.
UPLOAD_MAX_COUNT = int(os.environ.get("LIFTMON_BENCH_UPLOADS", "600"))
UPLOAD_MAX_SECONDS = float(os.environ.get("LIFTMON_BENCH_SECONDS", "60"))
UPLOAD_CONCURRENCY = tuple(int(c) for c in os.environ.get("LIFTMON_BENCH_CONCURRENCY", "4,8").split(","))
UPLOAD_WARMUP = 40
API_PROCESSES = int(os.environ.get("LIFTMON_BENCH_API_PROCESSES", "1"))  # `liftmon serve`'s default
UPLOAD_CLIENT = os.environ.get("LIFTMON_BENCH_CLIENT", "raw")  # the load generator: raw (asyncio) or httpx
UPLOAD_BACKENDS = set(os.environ.get("LIFTMON_BENCH_BACKENDS", "sqlite,postgresql").split(","))
# Another checkout (with its own .venv) whose server is measured alongside, e.g. /work/main
BASELINE = Path(os.environ["LIFTMON_BENCH_BASELINE"]).resolve() if os.environ.get("LIFTMON_BENCH_BASELINE") else None
HISTORY_TRIPS = 100_000
HISTORY_QUERIES = int(os.environ.get("LIFTMON_BENCH_QUERIES", "200"))

PG_DEFAULT = "postgresql+psycopg://postgres@127.0.0.1:5432/test"  # trust auth, this machine kind
REDIS_DEFAULT = "redis://127.0.0.1:6379/0"
PARQUET = "application/vnd.apache.parquet"


def register(harness: ModuleType) -> None:
    global H
    H = harness
    harness.benchmark("upload", "trip uploads (5.9 s test-bench trips, Parquet) against a real uvicorn "
                                "server: SQLite + SqliteHuey, and PostgreSQL + Redis if reachable")(bench_upload)
    harness.benchmark("history", "KPI-history query latency, 100 000 trips on PostgreSQL, through the "
                                 "real server")(bench_history)


# --- helpers ---------------------------------------------------------------------------------------

def _loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _pct(values: list[float], p: float) -> float:
    """Nearest-rank percentile (values in s, result in ms)."""
    if not values:
        return float("nan")
    v = sorted(values)
    return 1000.0 * v[min(len(v) - 1, max(0, int(round(p / 100.0 * len(v) + 0.5)) - 1))]


def _pg_admin_url() -> str | None:
    """The admin URL when PostgreSQL should be used, else None. ``LIFTMON_BENCH_PG``: a SQLAlchemy URL
    of a database to connect to for CREATE/DROP DATABASE, ``1`` for the default, ``0`` to skip."""
    env = os.environ.get("LIFTMON_BENCH_PG")
    if env in ("0", "off", "no"):
        return None
    return env if env and "://" in env else PG_DEFAULT


def _pg_reachable(admin: str) -> str | None:
    """None if reachable, else the reason."""
    from sqlalchemy import create_engine, text

    eng = create_engine(admin, connect_args={"connect_timeout": 3})
    try:
        with eng.connect() as c:
            c.execute(text("SELECT 1"))
        return None
    except Exception as exc:  # noqa: BLE001 - any failure means "skip"
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    finally:
        eng.dispose()


@contextlib.contextmanager
def scratch_pg(admin: str, tag: str) -> Iterator[str]:
    """A fresh PostgreSQL database (URL) dropped afterwards, whatever happens."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"liftmon_bench_{tag}_{os.getpid()}"
    eng = create_engine(admin, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 5})
    try:
        with eng.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
            c.execute(text(f'CREATE DATABASE "{name}"'))
        try:
            yield make_url(admin).set(database=name).render_as_string(hide_password=False)
        finally:
            with eng.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        eng.dispose()


@contextlib.contextmanager
def redis_queue(url: str, tag: str = "") -> Iterator[str | None]:
    """A queue name unique to this run on Redis at ``url`` (None if Redis is unreachable); its huey keys
    are deleted afterwards."""
    import redis

    name = f"liftmonbench{os.getpid()}{tag}"
    try:
        r = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=5)
        r.ping()
    except Exception:  # noqa: BLE001
        yield None
        return
    try:
        yield name
    finally:
        keys = list(r.scan_iter(match=f"huey.*{name}*"))
        if keys:
            r.delete(*keys)
        r.close()


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of ``pid`` and its descendants, from /proc (0 where unreadable)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += _own_cpu(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return total


def _own_cpu(pid: int) -> float:
    """CPU seconds (user + system) of ``pid`` itself, all its threads, none of its children (0 where unreadable)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        fields = stat[stat.rindex(")") + 2:].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    """A uvicorn server of the app in a subprocess (its own process group), with its data dir."""

    data_dir: Path
    env: dict[str, str]
    processes: int = 1
    checkout: Path = ROOT
    port: int = 0
    proc: subprocess.Popen | None = None
    log_path: Path = field(init=False)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 90.0) -> None:
        from app.client import wait_until_ready

        self.log_path = self.data_dir / "uvicorn.log"
        for _attempt in range(3):  # the ephemeral port may be taken between probe and bind
            self.port = _free_port()
            log = self.log_path.open("ab")
            self.proc = subprocess.Popen(
                [_python_of(self.checkout), "-m", "uvicorn", "app.main:create_app", "--factory", "--host", "127.0.0.1",
                 "--port", str(self.port), "--workers", str(self.processes), "--log-level", "warning",
                 "--no-access-log"],
                cwd=self.checkout, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            log.close()
            if wait_until_ready(self.url, timeout_s=timeout, alive=lambda: self.proc.poll() is None):
                return
            tail = self.log_path.read_text(errors="replace")[-2000:]
            self.stop()
            if "address already in use" not in tail.lower():
                raise RuntimeError(f"uvicorn did not become ready on {self.url}:\n{tail}")
        raise RuntimeError("uvicorn: no free port after 3 attempts")

    def stop(self) -> None:
        """SIGTERM to the server's process group (uvicorn and its worker processes), SIGKILL after 15 s."""
        p, self.proc = self.proc, None
        if p is None or p.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def _service_env(data_dir: Path, database_url: str | None, redis_url: str | None, queue: str | None,
                 checkout: Path = ROOT) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIFTMON_")}
    env.update({"LIFTMON_DATA_DIR": str(data_dir), "LIFTMON_LOG_LEVEL": "warning",
                "PYTHONPATH": str(checkout), "OPENBLAS_NUM_THREADS": "1"})
    if database_url:
        env["LIFTMON_DATABASE_URL"] = database_url
    if redis_url:
        env["LIFTMON_REDIS_URL"] = redis_url
    if queue:
        env["LIFTMON_QUEUE_NAME"] = queue
    return env


# --- benchmark: upload -------------------------------------------------------------------------------

@dataclass
class LoadResult:
    latencies: list[float]  # s, of every completed request
    accepted: int
    errors: dict[str, int]
    elapsed: float

    @property
    def rate(self) -> float:
        return self.accepted / self.elapsed if self.elapsed > 0 else 0.0


async def _load(url: str, key: str, installation: int, bodies: list[bytes], concurrency: int,
                max_seconds: float) -> LoadResult:
    """POST each body once with ``concurrency`` requests in flight; no new request after ``max_seconds``."""
    if UPLOAD_CLIENT == "httpx":
        return await _load_httpx(url, key, installation, bodies, concurrency, max_seconds)
    return await _load_raw(url, key, installation, bodies, concurrency, max_seconds)


async def _load_httpx(url: str, key: str, installation: int, bodies: list[bytes], concurrency: int,
                      max_seconds: float) -> LoadResult:
    """The load generator on httpx.AsyncClient (``LIFTMON_BENCH_CLIENT=httpx``)."""
    import httpx

    lat: list[float] = []
    errors: dict[str, int] = {}
    accepted = 0
    it = iter(bodies)
    endpoint = f"{url}/api/v1/installations/{installation}/trips"
    async with httpx.AsyncClient(headers={"X-API-Key": key, "Content-Type": PARQUET}, timeout=60.0,
                                 limits=httpx.Limits(max_connections=concurrency,
                                                     max_keepalive_connections=concurrency)) as client:
        t0 = time.perf_counter()
        deadline = t0 + max_seconds

        async def worker() -> None:
            nonlocal accepted
            for body in it:
                if time.perf_counter() >= deadline:
                    return
                t = time.perf_counter()
                try:
                    r = await client.post(endpoint, content=body)
                except httpx.HTTPError as exc:
                    errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                    continue
                lat.append(time.perf_counter() - t)
                if r.status_code == 202:
                    accepted += 1
                else:
                    errors[str(r.status_code)] = errors.get(str(r.status_code), 0) + 1

        await asyncio.gather(*(worker() for _ in range(concurrency)))
        elapsed = time.perf_counter() - t0
    return LoadResult(lat, accepted, errors, elapsed)


class _HTTPConnection:
    """A minimal HTTP/1.1 keep-alive client connection on asyncio streams: sends a complete request
    (Content-Length body) and reads the complete response (status line, headers, Content-Length or
    chunked body). Reconnects when the server closes. Enough for this benchmark and much cheaper per
    request than a general client, so the client's share of the 2 CPUs is small."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await self.writer.wait_closed()
        self.reader = self.writer = None

    async def request(self, method: str, target: str, headers: dict[str, str], body: bytes) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        head = [f"{method} {target} HTTP/1.1", f"Host: {self.host}:{self.port}", f"Content-Length: {len(body)}"]
        head += [f"{k}: {v}" for k, v in headers.items()]
        self.writer.write(("\r\n".join(head) + "\r\n\r\n").encode("latin-1"))
        self.writer.write(body)
        await self.writer.drain()
        reader = self.reader
        status_line = await reader.readline()
        if not status_line:
            await self.close()
            raise ConnectionError("server closed the connection")
        status = int(status_line.split(None, 2)[1])
        length, chunked, close = None, False, False
        while True:
            line = await reader.readline()
            if line in (b"\r\n", b"\n", b""):
                break
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"transfer-encoding":
                chunked = b"chunked" in value.lower()
            elif name == b"connection":
                close = b"close" in value.lower()
        if chunked:
            parts = []
            while True:
                size = int((await reader.readline()).split(b";")[0], 16)
                data = await reader.readexactly(size + 2)
                if size == 0:
                    break
                parts.append(data[:-2])
            payload = b"".join(parts)
        elif length is not None:
            payload = await reader.readexactly(length)
        else:  # body until close
            payload, close = await reader.read(), True
        if close:
            await self.close()
        return status, payload


async def _load_raw(url: str, key: str, installation: int, bodies: list[bytes], concurrency: int,
                    max_seconds: float) -> LoadResult:
    """The load generator on :class:`_HTTPConnection`: one keep-alive connection per concurrent request."""
    from urllib.parse import urlsplit

    u = urlsplit(url)
    lat: list[float] = []
    errors: dict[str, int] = {}
    accepted = 0
    it = iter(bodies)
    target = f"/api/v1/installations/{installation}/trips"
    headers = {"X-API-Key": key, "Content-Type": PARQUET}
    t0 = time.perf_counter()
    deadline = t0 + max_seconds

    async def worker() -> None:
        nonlocal accepted
        conn = _HTTPConnection(u.hostname, u.port)
        try:
            for body in it:
                if time.perf_counter() >= deadline:
                    return
                t = time.perf_counter()
                try:
                    status, _ = await conn.request("POST", target, headers, body)
                except (OSError, ConnectionError, asyncio.IncompleteReadError, ValueError, IndexError) as exc:
                    errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                    await conn.close()
                    continue
                lat.append(time.perf_counter() - t)
                if status == 202:
                    accepted += 1
                else:
                    errors[str(status)] = errors.get(str(status), 0) + 1
        finally:
            await conn.close()

    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return LoadResult(lat, accepted, errors, time.perf_counter() - t0)


def _create_installation(url: str, key: str, name: str) -> int:
    import httpx

    r = httpx.post(f"{url}/api/v1/installations", json={"name": name, "preset": "test-bench"},
                   headers={"X-API-Key": key}, timeout=30)
    r.raise_for_status()
    return int(r.json()["id"])


def _trip_bodies(n: int) -> tuple[list[bytes], dict[str, Any]]:
    """``n`` distinct Parquet trip logs: the project's test factory (twin + sensors), a full-stroke
    test-bench ride at 1 kHz with a rail joint fault, a different trip id and noise seed each."""
    sys.path.insert(0, str(ROOT))
    from tests.app.factories import trip_bytes, trip_log

    log = trip_log("probe", rate_hz=1000.0)
    n_samples = len(next(iter(log.columns.values())))
    bodies = [trip_bytes("parquet", trip_id=f"bench-{i:05d}", rate_hz=1000.0, seed=i, up=bool(i % 2))
              for i in range(n)]
    return bodies, {"samples": n_samples, "duration_s": (n_samples - 1) / 1000.0, "rate_hz": 1000.0,
                    "mean_bytes": statistics.mean(len(b) for b in bodies)}


@dataclass
class _Subject:
    """One server under test: this checkout, or the baseline checkout (``LIFTMON_BENCH_BASELINE``)."""

    name: str
    checkout: Path
    server: Server
    key: str = ""


def _python_of(checkout: Path) -> str:
    venv = checkout / ".venv" / "bin" / "python"
    return str(venv) if checkout != ROOT and venv.exists() else sys.executable


# the checkout's own modules: app.core since the layout step (issue 22), app.db and app.settings before it.
# Probed by file, not by import: the venv's editable install would answer a missing app.core with this
# checkout's, and migrate the baseline's database with the wrong migrations.
_PREPARE = """
import os, sys
if os.path.exists(os.path.join("app", "core", "db.py")):
    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.core.settings import Settings
else:
    from app.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.settings import Settings
from app.services.tenants import create_key
settings = Settings()
migrate(settings.effective_database_url)
engine = make_engine(settings)
with session_scope(make_sessionmaker(engine)) as s:
    _, key = create_key(s, "bench", "admin")
engine.dispose()
sys.stdout.write(key)
"""


def _prepare_subject(checkout: Path, env: dict[str, str]) -> str:
    """Migrate the subject's database with its own code and create an admin key (printed once)."""
    out = subprocess.run([_python_of(checkout), "-c", _PREPARE], cwd=checkout, env=env, capture_output=True,
                         text=True, timeout=300)
    if out.returncode != 0:
        raise RuntimeError(f"preparing the database for {checkout} failed:\n{out.stderr[-2000:]}")
    return out.stdout.strip()


def _upload_variant(report: Any, ctx: Any, label: str, bodies: list[bytes], database_urls: list[str | None],
                    redis_url: str | None, queues: list[str | None]) -> dict[str, Any]:
    """Upload figures of this checkout's server and, with a baseline, of the baseline's, the two
    measured in alternating rounds (same bodies, same machine state)."""
    checkouts = [("this", ROOT)] + ([("baseline", BASELINE)] if BASELINE else [])
    subjects: list[_Subject] = []
    out: dict[str, Any] = {}
    try:
        for (name, checkout), db_url, queue in zip(checkouts, database_urls, queues):
            data_dir = Path(tempfile.mkdtemp(prefix=f"liftmon-bench-upload-{name}-"))
            env = _service_env(data_dir, db_url, redis_url, queue, checkout)
            subj = _Subject(name, checkout, Server(data_dir, env, processes=API_PROCESSES, checkout=checkout))
            subjects.append(subj)
            subj.key = _prepare_subject(checkout, env)
            t = time.perf_counter()
            subj.server.start()
            startup = time.perf_counter() - t
            # warm-up on its own installation: first requests (imports, pool connections, pyarrow) not timed
            inst = _create_installation(subj.server.url, subj.key, f"{label}-warmup")
            warm = asyncio.run(_load(subj.server.url, subj.key, inst, bodies[:UPLOAD_WARMUP], 4, UPLOAD_MAX_SECONDS))
            report.rows.append(H.Row(f"{label} [{name}]: server start + warm-up", H.Timing((startup,)),
                                     {"warm-up uploads": warm.accepted, "warm-up /s": warm.rate,
                                      "errors": sum(warm.errors.values())},
                                     note=f"{checkout}; start = until /readyz answers; {UPLOAD_WARMUP} uploads at "
                                          "concurrency 4, not counted"))
        rounds = max(1, ctx.repeat)
        per_round = max(1, UPLOAD_MAX_COUNT // rounds)
        for conc in UPLOAD_CONCURRENCY:
            # a fresh installation per level, so the same bodies (trip ids) are new uploads, not re-uploads
            insts = [_create_installation(sj.server.url, sj.key, f"{label}-c{conc}") for sj in subjects]
            results: dict[str, list[LoadResult]] = {sj.name: [] for sj in subjects}
            cpu = {sj.name: [0.0, 0.0] for sj in subjects}  # client, server
            for r_i in range(rounds):
                chunk = bodies[r_i * per_round:(r_i + 1) * per_round]
                for sj, inst in zip(subjects if r_i % 2 == 0 else subjects[::-1],
                                    insts if r_i % 2 == 0 else insts[::-1]):
                    c0, s0 = time.process_time(), _proc_cpu(sj.server.proc.pid)
                    results[sj.name].append(asyncio.run(_load(sj.server.url, sj.key, inst, chunk, conc,
                                                              UPLOAD_MAX_SECONDS / rounds)))
                    cpu[sj.name][0] += time.process_time() - c0
                    cpu[sj.name][1] += _proc_cpu(sj.server.proc.pid) - s0
            for sj in subjects:
                res = results[sj.name]
                lat = [x for r in res for x in r.latencies]
                errors: dict[str, int] = {}
                for r in res:
                    for k, v in r.errors.items():
                        errors[k] = errors.get(k, 0) + v
                rates = [r.rate for r in res]
                figures = {
                    "accepted/s (median)": statistics.median(rates),
                    "p50 ms": _pct(lat, 50), "p95 ms": _pct(lat, 95), "p99 ms": _pct(lat, 99),
                    "accepted": sum(r.accepted for r in res), "errors": sum(errors.values()),
                }
                wall = sum(r.elapsed for r in res)
                n_acc = max(1, figures["accepted"])
                figures["server CPU ms/upload"] = 1000.0 * cpu[sj.name][1] / n_acc
                figures["client CPU ms/upload"] = 1000.0 * cpu[sj.name][0] / n_acc
                note = (f"{rounds} round(s) of <= {per_round} uploads / {UPLOAD_MAX_SECONDS / rounds:g} s; "
                        f"accepted/s [min..max] {min(rates):.1f}..{max(rates):.1f}; latency over all "
                        f"{len(lat)} requests; {wall:.1f} s; load avg after {_loadavg()}")
                if errors:
                    note += f"; errors {errors}"
                tag = f"{label}" if sj.name == "this" else f"{label} [baseline {sj.checkout}]"
                report.rows.append(H.Row(f"{tag}: concurrency {conc}", None, figures, note=note))
                out.setdefault(sj.name, {})[conc] = figures
                if sj.name != "this":
                    continue
                report.targets += [
                    H.Target(f"{label}, concurrency {conc}: accepted uploads/s (median of rounds)",
                             figures["accepted/s (median)"], ">=", UPLOAD_TARGET_RATE, "/s"),
                    H.Target(f"{label}, concurrency {conc}: p99 latency", figures["p99 ms"], "<=",
                             UPLOAD_TARGET_P99_MS, " ms"),
                ]
                if errors:
                    report.targets.append(H.Target(f"{label}, concurrency {conc}: errors",
                                                   float(sum(errors.values())), "<=", 0.0))
            if BASELINE:
                mine, base = out["this"][conc], out["baseline"][conc]
                report.rows.append(H.Row(f"{label}: concurrency {conc}, this / baseline", None, {
                    "accepted/s x": mine["accepted/s (median)"] / max(1e-9, base["accepted/s (median)"]),
                    "p99 x": mine["p99 ms"] / base["p99 ms"],
                    "server CPU/upload x": mine["server CPU ms/upload"] / max(1e-9, base["server CPU ms/upload"]),
                }, note="ratios of the two rows above (rounds alternated between the servers)"))
        for sj in subjects:
            out.setdefault(sj.name, {})["data_dir_mb"] = sum(
                f.stat().st_size for f in sj.server.data_dir.rglob("*") if f.is_file()) / 1e6
    finally:
        for sj in subjects:
            sj.server.stop()
            shutil.rmtree(sj.server.data_dir, ignore_errors=True)
    return out


def bench_upload(ctx: Any) -> Any:
    """Issue 5: upload throughput and p99 latency for test-bench trips against a real server."""
    n_bodies = UPLOAD_MAX_COUNT
    t = time.perf_counter()
    bodies, trip = _trip_bodies(max(n_bodies, UPLOAD_WARMUP))
    gen = time.perf_counter() - t
    report = H.Report(f"upload: POST .../trips, {trip['duration_s']:.1f} s test-bench trips "
                      f"({trip['samples']} samples at 1 kHz, Parquet, {trip['mean_bytes'] / 1e3:.0f} kB), "
                      f"uvicorn with {API_PROCESSES} process(es) on 127.0.0.1, load generator ({UPLOAD_CLIENT}) "
                      "in this process")
    report.rows.append(H.Row(f"input: {len(bodies)} distinct trip files (tests.app.factories.trip_bytes)",
                             H.Timing((gen,)), note="twin + sensors, one trip id and noise seed each; not a "
                                                    "measurement of the service"))
    report.notes += [
        f"load average at start {_loadavg()} (2 shared CPUs: the server and the load generator compete for them)",
        "no worker process runs: an upload receives the body, writes it to a temp file (sha256, fsync, rename), "
        "validates it, commits the trip and job rows and enqueues the job id; analysis cost is not in these figures",
        f"bounds per concurrency level: {UPLOAD_MAX_COUNT} uploads or {UPLOAD_MAX_SECONDS:g} s, whichever first, "
        f"split into --repeat rounds; accepted/s is the median over rounds, latency percentiles pool all requests",
        "load generator: " + ("httpx.AsyncClient" if UPLOAD_CLIENT == "httpx" else
                              "raw asyncio HTTP/1.1, one keep-alive connection per concurrent request"),
    ]
    if BASELINE:
        report.notes.append(f"baseline: the server of {BASELINE} (its own .venv and migrations), measured in rounds "
                            "alternating with this checkout's; targets apply to this checkout")
    info: dict[str, Any] = {"trip": trip, "api_processes": API_PROCESSES, "concurrency": list(UPLOAD_CONCURRENCY),
                            "max_count": UPLOAD_MAX_COUNT, "max_seconds": UPLOAD_MAX_SECONDS,
                            "client": UPLOAD_CLIENT, "baseline": str(BASELINE) if BASELINE else None}
    n = 2 if BASELINE else 1
    if UPLOAD_BACKENDS & {"sqlite"}:
        info["sqlite"] = _upload_variant(report, ctx, "SQLite + SqliteHuey", bodies, [None] * n, None, [None] * n)

    admin = _pg_admin_url()
    why = _pg_reachable(admin) if admin else "disabled (LIFTMON_BENCH_PG=0)"
    if "postgresql" not in UPLOAD_BACKENDS:
        pass
    elif why:
        report.notes.append(f"PostgreSQL + Redis variant skipped: {why}")
    else:
        redis_url = os.environ.get("LIFTMON_BENCH_REDIS", REDIS_DEFAULT)
        with contextlib.ExitStack() as stack:
            db_urls = [stack.enter_context(scratch_pg(admin, f"upload{i}")) for i in range(n)]
            queues = [stack.enter_context(redis_queue(redis_url, f"{i}")) for i in range(n)]
            label = "PostgreSQL + Redis" if queues[0] else "PostgreSQL + SqliteHuey"
            if not queues[0]:
                report.notes.append(f"Redis at {redis_url} unreachable: the PostgreSQL variant uses SqliteHuey")
            info["postgresql"] = _upload_variant(report, ctx, label, bodies, db_urls,
                                                 redis_url if queues[0] else None, queues)
    report.notes.append(f"load average at end {_loadavg()}")
    report.info.update(info)
    return report


# --- benchmark: history ------------------------------------------------------------------------------

def _bulk_history(db_url: str, data_dir: Path, n: int) -> tuple[str, int, int]:
    """Migrate, create a viewer key, an installation with ``n`` trips + KPIs (and a second one with n/5,
    so the installation filter matters), ANALYZE. Returns (key, installation id, rows)."""
    from dataclasses import replace

    from sqlalchemy import insert, text

    from app import schemas
    from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
    from app.core.settings import Settings
    from app.models import Trip, TripKpi
    from app.services import installations
    from app.services.tenants import authenticate, create_key

    settings = Settings(data_dir=data_dir, database_url=db_url)
    migrate(db_url)
    engine = make_engine(settings)
    try:
        with session_scope(make_sessionmaker(engine)) as s:
            _, key = create_key(s, "bench", "viewer")
            who = replace(authenticate(s, key), role="admin")
            big = installations.create(s, who, schemas.InstallationCreate(name="big"))
            other = installations.create(s, who, schemas.InstallationCreate(name="other"))
            big_id, other_id, tenant = big.id, other.id, who.tenant_id
        t0 = dt.datetime(2020, 1, 1, tzinfo=dt.timezone.utc)
        with engine.begin() as c:
            for inst_id, count in ((big_id, n), (other_id, n // 5)):
                for lo in range(0, count, 20_000):
                    c.execute(insert(Trip), [
                        dict(tenant_id=tenant, installation_id=inst_id, trip_uid=f"t{i}",
                             started_at=t0 + dt.timedelta(minutes=10 * i), load_kg=None, mode="service",
                             fmt="parquet", sha256="0" * 64, size_bytes=1, storage_path="x", n_samples=1,
                             duration_s=5.9, meta={}, created_at=t0)
                        for i in range(lo, min(count, lo + 20_000))])
            ids = c.execute(text("SELECT id, installation_id, started_at FROM trips ORDER BY id")).all()
            for lo in range(0, len(ids), 20_000):
                c.execute(insert(TripKpi), [
                    dict(tenant_id=tenant, installation_id=r[1], trip_id=r[0], direction="up" if r[0] % 2 else "down",
                         started_at=r[2], n_samples=1000, rms_deviation=1.0, max_abs_deviation=2.0,
                         max_deviation_height=1.2, mean_f_estimated=-24.0, mean_f_twin=-24.0)
                    for r in ids[lo:lo + 20_000]])
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as c:
            c.execute(text("ANALYZE"))
        return key, big_id, len(ids)
    finally:
        engine.dispose()


def bench_history(ctx: Any) -> Any:
    """Issue 5: KPI-history query latency for an installation with 100 000 trips on PostgreSQL."""
    report = H.Report(f"history: GET /api/v1/installations/{{id}}/kpis, {HISTORY_TRIPS} trips on PostgreSQL, "
                      f"real uvicorn server ({API_PROCESSES} process), {HISTORY_QUERIES} sequential queries per case")
    report.notes.append(f"load average at start {_loadavg()}")
    admin = _pg_admin_url()
    why = _pg_reachable(admin) if admin else "disabled (LIFTMON_BENCH_PG=0)"
    if why:
        report.notes.append(f"SKIPPED: PostgreSQL unreachable at {admin}: {why}" if admin else f"SKIPPED: {why}")
        report.rows.append(H.Row("skipped: no PostgreSQL", None))
        return report
    import httpx

    data_dir = Path(tempfile.mkdtemp(prefix="liftmon-bench-history-"))
    server: Server | None = None
    try:
        with scratch_pg(admin, "history") as db_url:
            t = time.perf_counter()
            key, iid, rows = _bulk_history(db_url, data_dir, HISTORY_TRIPS)
            setup = time.perf_counter() - t
            report.rows.append(H.Row("setup: migrate + bulk insert + ANALYZE (not a measurement)", H.Timing((setup,)),
                                     {"trip rows (= KPI rows), both installations": rows},
                                     note=f"{HISTORY_TRIPS} trips on the measured installation, {HISTORY_TRIPS // 5} "
                                          "on a second one; one KPI row per trip, alternating up/down"))
            server = Server(data_dir, _service_env(data_dir, db_url, None, None), processes=API_PROCESSES)
            server.start()
            url = f"{server.url}/api/v1/installations/{iid}/kpis"
            with httpx.Client(headers={"X-API-Key": key}, timeout=30) as client:
                def get(params: dict[str, Any]) -> dict[str, Any]:
                    r = client.get(url, params=params)
                    r.raise_for_status()
                    return r.json()

                # a cursor deep in the history: walk 400 pages of 100
                page = get({"limit": 100})
                for _ in range(399):
                    page = get({"limit": 100, "cursor": page["next_cursor"]})
                deep = page["next_cursor"]
                cases = [
                    ("newest 100", {"limit": 100}, True),
                    ("newest 100, direction=up", {"limit": 100, "direction": "up"}, True),
                    ("1-month range (since/until), 100", {"limit": 100, "since": "2021-01-01T00:00:00Z",
                                                          "until": "2021-02-01T00:00:00Z"}, True),
                    ("1-month range, direction=down, 100", {"limit": 100, "direction": "down",
                                                            "since": "2021-01-01T00:00:00Z",
                                                            "until": "2021-02-01T00:00:00Z"}, True),
                    ("page 401 via cursor (rows 40 001-40 100)", {"limit": 100, "cursor": deep}, True),
                    ("newest 1000 (the maximum page)", {"limit": 1000}, False),
                ]
                for _ in range(20):  # warm-up: connection pool, plan cache
                    get(cases[0][1])
                for label, params, target in cases:
                    lat = []
                    items = 0
                    for _ in range(HISTORY_QUERIES):
                        t = time.perf_counter()
                        body = get(params)
                        lat.append(time.perf_counter() - t)
                        items = len(body["items"])
                    figures = {"p50 ms": _pct(lat, 50), "p95 ms": _pct(lat, 95), "p99 ms": _pct(lat, 99),
                               "items": items}
                    report.rows.append(H.Row(label, None, figures, note=f"{HISTORY_QUERIES} queries, params {params}"
                                             if "cursor" not in params else f"{HISTORY_QUERIES} queries"))
                    if target:
                        report.targets.append(H.Target(f"history '{label}': p95 latency", figures["p95 ms"], "<=",
                                                       HISTORY_TARGET_P95_MS, " ms"))
            report.notes.append(_plan(db_url, iid, None, key))
            report.notes.append(_plan(db_url, iid, deep, key))
            server.stop()
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(data_dir, ignore_errors=True)
    report.notes.append(f"latency = HTTP round trip on loopback (httpx, keep-alive) incl. auth, tenant check, "
                        f"query and JSON; load average at end {_loadavg()}")
    return report


def _plan(db_url: str, iid: int, cursor: str | None, key: str) -> str:
    """EXPLAIN ANALYZE of the SQL the endpoint sends: app.services.history.kpi_history is called and
    its last statement, as sent with its parameters, is explained."""
    from sqlalchemy import create_engine, event
    from sqlalchemy.orm import Session

    from app.services import history
    from app.services.tenants import authenticate

    sent: list[tuple[str, Any]] = []
    eng = create_engine(db_url)
    event.listen(eng, "before_cursor_execute",
                 lambda conn, cur, statement, params, context, many: sent.append((statement, params)))
    try:
        with Session(eng) as s:
            history.kpi_history(s, authenticate(s, key), iid, limit=100, cursor=cursor)
        statement, params = sent[-1]
        with eng.connect() as c:
            plan = [r[0] for r in c.exec_driver_sql(f"EXPLAIN (ANALYZE, BUFFERS) {statement}", params)]
    finally:
        eng.dispose()
    scan = next((p.strip() for p in plan if "Scan" in p), plan[0].strip())
    removed = next((p.strip() for p in plan if "Rows Removed" in p), "")
    total = next((p.strip() for p in plan if p.startswith("Execution Time")), "")
    what = "page 401 via cursor" if cursor else "newest 100"
    return f"SQL plan of '{what}': {scan.split('  (')[0].lstrip('-> ')}; {removed + '; ' if removed else ''}{total}"
