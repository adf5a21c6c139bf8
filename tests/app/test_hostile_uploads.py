"""A corpus of hostile uploads against a real API process (uvicorn, as `liftmon serve` runs it).

Every upload gets a 4xx naming the problem, the service keeps serving after each, and the API
process's peak resident memory (``VmHWM`` of /proc/<pid>/status, which the kernel tracks for the
process's whole life) stays under 300 MB throughout. The files are generated here; the cases are the
ones issue 14 reproduced (a 131,000-character CSV cell, a 100-million-row Parquet of 0.45 MB, 10
million valid rows, JSON nested 100,000 deep, a BOM before JSON, no start height, start times in
year 1 and 9999) and more: compression and dictionary bombs, mixed dtypes, NaN/inf, duplicated and
empty columns, wrong units, time going backwards, absurd rates.

SQLite only: the database backend does not change what the API process parses or holds.
"""

from __future__ import annotations

import base64
import datetime as _dt
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from app.core.db import make_engine, make_sessionmaker, migrate, session_scope
from app.core.settings import Settings
from app.services.tenants import create_key
from liftcore.trip.codecs import META_KEY, write_trip_bytes
from liftcore.trip.triplog import TripLog, TripMeta
from liftcore.trip.validation import DEFAULT_LIMITS
from tests.app.factories import trip_log

ROOT = Path(__file__).resolve().parents[2]
PEAK_RSS_LIMIT_MB = 300.0
UPLOAD_CAP = 32 * 1024 * 1024
CHANNELS = ("t", "w_ref", "phi", "alpha", "i_q", "i_d", "v_q", "v_d")
PARQUET = "application/vnd.apache.parquet"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmHWM in /proc/<pid>/status")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A migrated SQLite service, an admin and an uploader key, an installation, and the API process."""
    data = tmp_path_factory.mktemp("hostile")
    url = f"sqlite:///{data / 'liftmon.db'}"
    migrate(url)
    settings = Settings(data_dir=data, database_url=url)
    engine = make_engine(settings)
    with session_scope(make_sessionmaker(engine)) as s:
        _, admin = create_key(s, "hostile", "admin")
        _, uploader = create_key(s, "hostile", "uploader")
    engine.dispose()
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1", "LIFTMON_DATA_DIR": str(data),
           "LIFTMON_DATABASE_URL": url, "LIFTMON_MAX_UPLOAD_BYTES": str(UPLOAD_CAP),
           "LIFTMON_TENANT_UPLOADS_PER_MINUTE": "100000"}
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host",
                             "127.0.0.1", "--port", str(port), "--log-level", "warning"], env=env, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        else:
            pytest.fail("the API process did not start")
        with httpx.Client(base_url=base, timeout=120) as c:
            inst = c.post("/api/v1/installations", json={"name": "target", "preset": "test-bench"},
                          headers={"X-API-Key": admin})
            assert inst.status_code == 201, inst.text
            yield {"client": c, "pid": proc.pid, "inst": inst.json()["id"], "up": {"X-API-Key": uploader},
                   "admin": {"X-API-Key": admin}, "data": data}
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


# -- the corpus ------------------------------------------------------------------------------------

def _valid():
    return trip_log("hostile-base")


def _with(cols=None, meta=None, **updates) -> TripLog:
    base = _valid()
    columns = {k: np.array(v) for k, v in base.columns.items()} if cols is None else cols
    m = meta or base.meta
    return TripLog(m.model_copy(update=updates) if updates else m, columns)


def _cols():
    return {k: np.array(v) for k, v in _valid().columns.items()}


def _parquet_table(table: pa.Table, meta: TripMeta, **kw) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table.replace_schema_metadata({META_KEY: meta.model_dump_json()}), sink, **kw)
    return sink.getvalue().to_pybytes()


def _parquet_rows(n_rows: int, columns: tuple[str, ...], meta: TripMeta, chunk: int = 1_000_000) -> bytes:
    """``n_rows`` constant rows written in chunks (the generator never holds the whole table)."""
    piece = pa.table({c: pa.array(np.zeros(chunk)) for c in columns})
    schema = piece.schema.with_metadata({META_KEY: meta.model_dump_json()})
    sink = pa.BufferOutputStream()
    with pq.ParquetWriter(sink, schema, compression="zstd") as w:
        for _ in range(n_rows // chunk):
            w.write_table(piece.replace_schema_metadata(schema.metadata), row_group_size=chunk)
    return sink.getvalue().to_pybytes()


def _csv_cell(cell: str) -> bytes:
    lines = write_trip_bytes(_valid(), "csv").decode().split("\n")
    row = lines[2 + 7].split(",")
    row[3] = cell
    lines[2 + 7] = ",".join(row)
    return "\n".join(lines).encode()


def _deep_json(depth: int) -> bytes:
    return b'{"meta": {"trip_id": "x", "extra": {"a": ' + b"[" * depth + b"]" * depth + b"}}, \"columns\": {}}"


def _no_start_height() -> bytes:
    log = _valid()
    meta = log.meta.model_copy(update={"extra": {k: v for k, v in log.meta.extra.items() if k != "start_height_m"}})
    return write_trip_bytes(TripLog(meta, {k: v for k, v in log.columns.items() if k != "z_cabin"}), "parquet")


def _dictionary_bomb() -> bytes:
    """The largest table the limits accept (8 channels x max_cells / 8 rows: 4 million values) of
    65,536 distinct values in dictionary pages: 10 MB on the wire, 32 MB decoded. Parsed in full,
    then refused by validation (random values)."""
    rows = DEFAULT_LIMITS.max_cells // len(CHANNELS)
    rng = np.random.default_rng(0)
    pool = rng.normal(size=65536)
    table = pa.table({c: pa.array(pool[rng.integers(0, 65536, rows)]) for c in CHANNELS})
    return _parquet_table(table, _valid().meta, use_dictionary=True, compression="zstd")


def _string_bomb() -> bytes:
    table = pa.table({c: pa.array(["0" * 1_000_000] * 60) for c in CHANNELS})  # 480 MB of text, 0.1 MB zstd
    return _parquet_table(table, _valid().meta, compression="zstd")


def _mixed() -> bytes:
    log = _valid()
    table = pa.table({**{k: pa.array(v) for k, v in log.columns.items()},
                      "i_q": pa.array([str(x) for x in log["i_q"]])})
    return _parquet_table(table, log.meta)


def _nested() -> bytes:
    log = _valid()
    table = pa.table({**{k: pa.array(v) for k, v in log.columns.items()},
                      "v_d": pa.array([[float(x)] for x in log["v_d"]])})
    return _parquet_table(table, log.meta)


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def _case(name, body, ctype, expect, status=422, params=None, channel=None):
    return pytest.param(body, ctype, params or {}, status, expect, channel, id=name)


def _bad_column(kind: str) -> bytes:
    c = _cols()
    if kind == "nan":
        c["v_q"][17] = np.nan
    elif kind == "inf":
        c["alpha"][5] = -np.inf
    elif kind == "mA":
        c["i_q"] = c["i_q"] * 1000.0
        c["i_q"][3] = 1e6
    elif kind == "backwards":
        c["t"][300] = c["t"][299] - 0.001
    elif kind == "empty":
        return json.dumps({"meta": _valid().meta.model_dump(mode="json"),
                           "columns": {**{k: v.tolist() for k, v in c.items()}, "i_d": []}}).encode()
    elif kind == "unknown":
        c["temperature_c"] = np.zeros_like(c["t"])
    return write_trip_bytes(TripLog(_valid().meta, c), "parquet")


def _csv_header(names: list[str]) -> bytes:
    meta = json.dumps(_valid().meta.model_dump(mode="json"))
    return (f"# liftmon.meta: {meta}\n" + ",".join(names) + "\n" + ",".join(["0"] * len(names)) + "\n").encode()


CORPUS = [
    _case("csv-131k-character-cell", lambda: _csv_cell("0" * 131_000 + "1.5"), "text/csv", "longer than 8192"),
    _case("csv-quoted-200KiB-field", lambda: _csv_cell('"' + "9" * 200 * 1024 + '"'), "text/csv", "characters"),
    _case("csv-2M-rows", lambda: b"# liftmon.meta: " + _valid().meta.model_dump_json().encode() + b"\nt\n"
          + b"0.002\n" * 2_000_000, "text/csv", "at most 1000000"),
    _case("csv-200-columns", lambda: _csv_header([f"true_c{k}" for k in range(200)]), "text/csv", "200 columns"),
    _case("csv-duplicated-column", lambda: _csv_header(list(CHANNELS) + ["i_q"]), "text/csv", "more than once",
          channel="i_q"),
    _case("csv-text-in-number-column", lambda: _csv_cell("12,5"[:2] + "abc"), "text/csv", "cannot parse",
          channel="alpha"),
    _case("csv-not-utf8", lambda: b"t,phi\n\xff\xfe\x00\x01\n", "text/csv", "UTF-8", params={
          "trip_id": "u", "start_time": "2026-01-01T00:00:00Z", "rate_hz": 500, "mode": "service"}),
    _case("csv-meta-line-100KB", lambda: b"# liftmon.meta: {\"x\": \"" + b"a" * 100_000 + b"\"}\nt\n0\n",
          "text/csv", "metadata line"),
    _case("parquet-100M-constant-rows", lambda: _parquet_rows(100_000_000, ("t",), _valid().meta), PARQUET,
          "100000000 rows"),
    _case("parquet-10M-valid-rows", lambda: _parquet_rows(10_000_000, CHANNELS, _valid().meta), PARQUET,
          "10000000 rows"),
    _case("parquet-600k-rows-x-8", lambda: _parquet_rows(600_000, CHANNELS, _valid().meta, chunk=100_000),
          PARQUET, "at most 4000000"),
    _case("parquet-string-compression-bomb", _string_bomb, PARQUET, "Arrow type string"),
    _case("parquet-dictionary-bomb", _dictionary_bomb, PARQUET, "not strictly increasing"),
    _case("parquet-mixed-dtypes", _mixed, PARQUET, "Arrow type string", channel="i_q"),
    _case("parquet-nested-column", _nested, PARQUET, "expected numbers", channel="v_d"),
    _case("parquet-garbage", lambda: b"PAR1" + os.urandom(5000), PARQUET, "Parquet"),
    _case("parquet-truncated", lambda: write_trip_bytes(_valid(), "parquet")[:-200], PARQUET, "Parquet"),
    _case("nan", lambda: _bad_column("nan"), PARQUET, "NaN", channel="v_q"),
    _case("inf", lambda: _bad_column("inf"), PARQUET, "-inf", channel="alpha"),
    _case("wrong-units-mA", lambda: _bad_column("mA"), PARQUET, "mA instead of A", channel="i_q"),
    _case("time-going-backwards", lambda: _bad_column("backwards"), PARQUET, "not strictly increasing",
          channel="t"),
    _case("empty-column", lambda: _bad_column("empty"), "application/json", "rows", channel="i_d"),
    _case("unknown-channel", lambda: _bad_column("unknown"), PARQUET, "unknown channel", channel="temperature_c"),
    _case("absurdly-low-rate", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET, "at most 3600 s",
          params={"rate_hz": 1e-4}),
    _case("absurdly-high-rate", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET, "does not match",
          params={"rate_hz": 1e6}),
    _case("json-nested-100000-deep", lambda: _deep_json(100_000), "application/json", "nested"),
    _case("json-nested-40-deep", lambda: _deep_json(40), "application/json", "32 levels"),
    _case("json-5000-digit-integer", lambda: b'{"meta": {}, "columns": {"t": [1' + b"0" * 5000 + b"]}}",
          "application/json", "not valid JSON"),
    _case("json-duplicate-keys", lambda: b'{"meta": {}, "columns": {"t": [0], "t": [1]}}', "application/json",
          "more than once", channel="t"),
    _case("json-17MB", lambda: b"{" + b" " * (17 * 1024 * 1024) + b"}", "application/json", "Parquet or CSV"),
    _case("no-start-height", _no_start_height, PARQUET, "no start height"),
    _case("start-height-outside-travel", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET,
          "outside the installation's travel", params={"start_height_m": 900}),
    _case("start-time-year-1-plus-5h", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET,
          "start_time", params={"start_time": "0001-01-01T00:00:00+05:00"}),
    _case("start-time-9999-12-31", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET, "start_time",
          params={"start_time": "9999-12-31T00:00:00Z"}),
    _case("start-time-2100-in-file", lambda: write_trip_bytes(_with(start_time=_dt.datetime(
          2100, 1, 1, tzinfo=_dt.timezone.utc)), "parquet"), PARQUET, "plausible window"),
    _case("start-time-in-file-1970", lambda: write_trip_bytes(_with(start_time=_dt.datetime(
          1970, 1, 1, tzinfo=_dt.timezone.utc)), "parquet"), PARQUET, "plausible window"),
    _case("start-time-naive", lambda: write_trip_bytes(_valid(), "parquet"), PARQUET, "timezone",
          params={"start_time": "2026-01-01T00:00:00"}),
    _case("empty-body", lambda: b"", PARQUET, "empty body"),
    _case("over-the-size-cap", lambda: b"x" * (UPLOAD_CAP + 1), PARQUET, "exceeds the limit", status=413),
    _case("unsupported-content-type", lambda: b"GIF89a", "image/gif", "image/gif", status=415),
]


@pytest.mark.parametrize("make_body, ctype, params, status, expect, channel", CORPUS)
def test_hostile_upload_is_refused_naming_the_problem(server, make_body, ctype, params, status, expect, channel):
    c = server["client"]
    body = make_body()
    r = c.post(f"/api/v1/installations/{server['inst']}/trips", content=body,
               headers={**server["up"], "Content-Type": ctype}, params=params)
    del body
    assert r.status_code == status, r.text[:2000]
    detail = r.json()["detail"]
    assert expect.lower() in detail.lower(), detail[:2000]
    if channel is not None:
        assert channel in [p["channel"] for p in r.json()["problems"]], r.json()["problems"]
    assert c.get("/healthz").status_code == 200  # still serving
    peak = _peak_rss_mb(server["pid"])
    print(f" peak RSS so far {peak:.0f} MB", end="")
    assert peak < PEAK_RSS_LIMIT_MB


def test_concurrent_largest_uploads_stay_within_the_memory_bound(server):
    """Four of the largest acceptable tables at once: they are parsed one after the other (a large
    parse holds about twice its decoded table), so the peak is that of one."""
    from concurrent.futures import ThreadPoolExecutor

    body = _dictionary_bomb()
    url = f"/api/v1/installations/{server['inst']}/trips"

    def send(_):
        return server["client"].post(url, content=body, headers={**server["up"], "Content-Type": PARQUET})

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(send, range(4)))
    assert [r.status_code for r in answers] == [422] * 4, [r.text[:300] for r in answers]
    assert all("not strictly increasing" in r.json()["detail"] for r in answers)
    assert _peak_rss_mb(server["pid"]) < PEAK_RSS_LIMIT_MB


@pytest.mark.parametrize("path, params, expect", [
    ("kpis", {"since": "2026-01-01T00:00:00"}, "timezone"),
    ("kpis", {"until": "0001-01-01T00:00:00+05:00"}, "time outside"),
    ("kpis", {"cursor": _cursor("2026-01-01T00:00:00+00:00|²")}, "cursor"),
    ("kpis", {"cursor": _cursor("2026-01-01T00:00:00+00:00|" + "9" * 23)}, "cursor"),
    ("kpis", {"cursor": _cursor("2026-01-01T00:00:00|1")}, "cursor"),
    ("trips", {"cursor": _cursor("0001-01-01T00:00:00+05:00|1")}, "cursor"),
    ("trips", {"cursor": "%%%"}, "cursor"),
])
def test_hostile_query_parameters_are_422(server, path, params, expect):
    r = server["client"].get(f"/api/v1/installations/{server['inst']}/{path}", params=params, headers=server["admin"])
    assert r.status_code == 422 and expect in r.text, r.text


@pytest.mark.parametrize("url, cursor", [("/api/v1/jobs", "١"), ("/api/v1/jobs", "9" * 23),
                                         ("/api/v1/installations", "²")])
def test_hostile_id_cursors_are_422(server, url, cursor):
    r = server["client"].get(url, params={"cursor": _cursor(cursor)}, headers=server["admin"])
    assert r.status_code == 422 and "cursor" in r.json()["detail"], r.text


def test_service_still_accepts_good_trips_and_stayed_small(server):
    """After the corpus: good uploads are accepted (one JSON with a byte-order mark and leading
    whitespace sent as octet-stream, stored and later read as JSON), and the peak RSS held."""
    c = server["client"]
    url = f"/api/v1/installations/{server['inst']}/trips"
    good = c.post(url, content=write_trip_bytes(trip_log("after-corpus"), "parquet"),
                  headers={**server["up"], "Content-Type": PARQUET})
    assert good.status_code == 202, good.text
    bom = b"\xef\xbb\xbf" + b" " * 100 + write_trip_bytes(trip_log("bom-json"), "json")
    r = c.post(url, content=bom, headers={**server["up"], "Content-Type": "application/octet-stream"})
    assert r.status_code == 202, r.text
    trip = c.get(f"{url}/{r.json()['trip_id']}", headers=server["admin"]).json()
    assert trip["fmt"] == "json"
    again = c.post(url, content=bom, headers={**server["up"], "Content-Type": "application/json"})
    assert again.status_code == 202 and again.json()["created"] is False
    peak = _peak_rss_mb(server["pid"])
    print(f"\nAPI process peak RSS over the hostile corpus: {peak:.0f} MB (limit {PEAK_RSS_LIMIT_MB:.0f} MB)")
    assert peak < PEAK_RSS_LIMIT_MB
