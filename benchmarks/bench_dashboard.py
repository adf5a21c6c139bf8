"""Dashboard server times on PostgreSQL (issue 13): ``python benchmarks/bench_dashboard.py``.

Builds a scratch database with 10,000 installations, 500,000 trips and 1,000,000 KPI rows (100 per
installation, both directions), open alarms on 1 % of them, and one more installation with 5,000
trips and their 10,000 friction profiles (34 height bins), all with INSERT ... SELECT
generate_series. Then times, through the ASGI app in process (server time: request in, response
out, no network), with a signed-in session:

- the fleet page (first page, a deep page by its keyset cursor, a filtered page), target < 300 ms;
- the installation page with its 5,000-trip heatmap, target < 500 ms; the heatmap query alone;
- page weight: HTML as sent (gzip) and raw, plus the static assets a first visit loads;
- the trip page of a commissioning trip (Figure 7 with the counterweight's twin friction, Figure 8's
  two channels of 400 points), and its weight;
- reference, in the same run: the API's JSON ``/api/v1/fleet`` (which ranks at most 1,000
  installations in Python) and a ``SELECT 1`` round trip.

What the pages read besides the KPIs is seeded too, at realistic sizes: every installation's twin
version 1 and a learned (or, for one in five, still learning) deviation baseline per direction with
its 10-trip history, as ``liftcore.monitoring.baseline.Baseline.to_dict`` stores it (the fleet page reads each
one's learning flag); the heatmap installation has 8 calibration versions of ~10 kB of fit record
each, with their activations in the audit trail (the installation page's twin events).

Median of ``--repeat`` (default 15) after one warm-up request, [min..max]. The scratch database is
dropped at the end. PostgreSQL: ``$LIFTMON_BENCH_PG_URL`` (default the local server, database test
for the admin connection).
"""

from __future__ import annotations

import argparse
import gzip
import os
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sqlalchemy import create_engine, text  # noqa: E402
from sqlalchemy.engine import make_url  # noqa: E402

PG_URL = os.environ.get("LIFTMON_BENCH_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
N_INST, TRIPS_PER_INST, HEAT_TRIPS, N_BINS = 10_000, 50, 5_000, 34

SEED_SQL = [
    "INSERT INTO tenants (id, name, created_at) VALUES (1, 'bench', now())",
    f"""INSERT INTO installations (tenant_id, name, preset, overrides, twin_version, estimator, alarm_config, bins,
            created_at, updated_at)
        SELECT 1, 'lift-' || lpad(g::text, 5, '0'), CASE WHEN g % 3 = 0 THEN 'mid-rise' ELSE 'test-bench' END,
               '{{}}', '1', '{{}}', '{{"threshold_n": 5.0, "k": 2, "n": 3}}',
               '{{"z_min": 0.4, "z_max": 2.1, "width_m": 0.05}}', now(), now()
        FROM generate_series(1, {N_INST}) g""",
    f"""INSERT INTO trips (tenant_id, installation_id, trip_uid, started_at, load_kg, mode, fmt, sha256, size_bytes,
            storage_path, n_samples, duration_s, meta, created_at)
        SELECT 1, i.id, 't' || k, timestamptz '2026-01-01' + k * interval '6 hours' + (i.id % 360) * interval '1 minute',
               0, 'service', 'parquet', repeat('0', 64), 1, 'x', 3000, 6.0, '{{}}', now()
        FROM installations i CROSS JOIN generate_series(1, {TRIPS_PER_INST}) k""",
    """INSERT INTO trip_kpis (tenant_id, installation_id, trip_id, direction, started_at, n_samples, rms_deviation,
            max_abs_deviation, max_deviation_height, mean_f_estimated, mean_f_twin, mean_f_measured)
        SELECT 1, t.installation_id, t.id, d.d, t.started_at, 1500, random() * 2,
               random() * 4 + CASE WHEN t.installation_id % 100 = 0 THEN 8 ELSE 0 END, 0.4 + random() * 1.7,
               40 + random(), 40, NULL
        FROM trips t CROSS JOIN (VALUES ('up'), ('down')) AS d(d)""",
    """INSERT INTO alarms (tenant_id, installation_id, direction, rule, bin_index, height_m, height_lo_m, height_hi_m,
            deviation_n, status, message, raised_at)
        SELECT 1, i.id, 'up', 'k_of_n', b, 0.4 + 0.05 * b + 0.025, 0.4 + 0.05 * b, 0.45 + 0.05 * b, 9.0,
               CASE WHEN b = 17 THEN 'acknowledged' ELSE 'open' END, 'bench alarm', now()
        FROM installations i CROSS JOIN generate_series(16, 18) b WHERE i.id % 100 = 0""",
    # the heatmap's installation: 5,000 trips, KPIs and profiles with a band at bins 16-18 (1.2-1.35 m)
    """INSERT INTO installations (tenant_id, name, preset, overrides, twin_version, estimator, alarm_config, bins,
            created_at, updated_at)
        VALUES (1, 'heatmap-lift', 'test-bench', '{}', '1', '{}', '{"threshold_n": 5.0, "k": 2, "n": 3}',
                '{"z_min": 0.4, "z_max": 2.1, "width_m": 0.05}', now(), now())""",
    f"""INSERT INTO trips (tenant_id, installation_id, trip_uid, started_at, load_kg, mode, fmt, sha256, size_bytes,
            storage_path, n_samples, duration_s, meta, created_at)
        SELECT 1, (SELECT id FROM installations WHERE name = 'heatmap-lift'), 'h' || k,
               timestamptz '2025-01-01' + k * interval '2 hours', 0, 'service', 'parquet', repeat('0', 64), 1, 'x',
               3000, 6.0, '{{}}', now()
        FROM generate_series(1, {HEAT_TRIPS}) k""",
    """INSERT INTO trip_kpis (tenant_id, installation_id, trip_id, direction, started_at, n_samples, rms_deviation,
            max_abs_deviation, max_deviation_height, mean_f_estimated, mean_f_twin, mean_f_measured)
        SELECT 1, t.installation_id, t.id, d.d, t.started_at, 1500, random() * 2, random() * 6, 1.27, 40, 40, NULL
        FROM trips t CROSS JOIN (VALUES ('up'), ('down')) AS d(d)
        WHERE t.installation_id = (SELECT id FROM installations WHERE name = 'heatmap-lift')""",
    f"""INSERT INTO trip_profiles (tenant_id, installation_id, trip_id, direction, started_at, bin_edges, counts,
            estimated, twin, deviation, measured, meta)
        SELECT 1, t.installation_id, t.id, d.d, t.started_at,
               (SELECT json_agg(round((0.4 + 0.05 * b)::numeric, 2)) FROM generate_series(0, {N_BINS}) b),
               (SELECT json_agg(40) FROM generate_series(1, {N_BINS}) b),
               (SELECT json_agg(40) FROM generate_series(1, {N_BINS}) b),
               (SELECT json_agg(40) FROM generate_series(1, {N_BINS}) b),
               (SELECT json_agg(round((random() * 2 - 1 + 0 * t.id
                        + CASE WHEN b BETWEEN 16 AND 18 THEN 6.0 * t.id / {HEAT_TRIPS} ELSE 0 END)::numeric, 3))
                FROM generate_series(0, {N_BINS - 1}) b),
               NULL, '{{}}'
        FROM trips t CROSS JOIN (VALUES ('up'), ('down')) AS d(d)
        WHERE t.installation_id = (SELECT id FROM installations WHERE name = 'heatmap-lift')""",
    # twin version 1 of every installation (as installations.create and migration 0006 make it)
    """INSERT INTO twin_versions (tenant_id, installation_id, version, source, preset, overrides, mu, channel_gains,
            faults, calibration, activatable, refusal, source_trip_ids, created_at, activated_at)
        SELECT 1, i.id, 1, 'preset', i.preset, '{}', '{}', '{}', '[]', NULL, true, '[]', '[]',
               timestamptz '2025-01-01', timestamptz '2025-01-01'
        FROM installations i""",
    # the heatmap installation: 8 calibrations (fit records of ~10 kB), activated in turn; v9 active
    """INSERT INTO twin_versions (tenant_id, installation_id, version, source, preset, overrides, mu, channel_gains,
            faults, calibration, activatable, refusal, source_trip_ids, created_at, activated_at)
        SELECT 1, i.id, v, 'calibration', i.preset, '{}',
               json_build_object('cabin', (SELECT json_agg(0.1 + random() * 0.01) FROM generate_series(1, 8))),
               '{}', '[]',
               json_build_object('iterations', (SELECT json_agg(random()) FROM generate_series(1, 500)),
                                 'verdict', json_build_object('activate', true, 'reasons', '[]'::json)),
               true, '[]', '[1, 2]', timestamptz '2025-01-01' + v * interval '50 days',
               timestamptz '2025-01-01' + v * interval '50 days' + interval '1 hour'
        FROM installations i CROSS JOIN generate_series(2, 9) v WHERE i.name = 'heatmap-lift'""",
    """INSERT INTO audit_events (tenant_id, at, actor_key_id, actor_role, action, object_type, object_id, details)
        SELECT 1, tv.activated_at, 'bench', 'admin', 'activate', 'twin', tv.id, '{}'
        FROM twin_versions tv JOIN installations i ON i.id = tv.installation_id
        WHERE i.name = 'heatmap-lift' AND tv.version > 1""",
    "UPDATE installations SET twin_version = '9' WHERE name = 'heatmap-lift'",
    # a baseline per installation and direction, one in five still learning
    ("""INSERT INTO deviation_baselines (tenant_id, installation_id, direction, trips, state, created_at, updated_at)
        SELECT 1, i.id, d.d, CASE WHEN i.id % 5 = 0 THEN 4 ELSE 50 END,
               CAST(CASE WHEN i.id % 5 = 0 THEN :learning ELSE :learned END AS json), now(), now()
        FROM installations i CROSS JOIN (VALUES ('up'), ('down')) AS d(d)""", "baselines"),
    # a commissioning trip of the heatmap installation: its car profile (no rail row, so the heatmap
    # stays on the 5,000 trips' car height) and Figure 8's signals
    """INSERT INTO trips (tenant_id, installation_id, trip_uid, started_at, load_kg, mode, fmt, sha256, size_bytes,
            storage_path, n_samples, duration_s, meta, created_at, commissioning)
        SELECT 1, id, 'commissioning-1', timestamptz '2026-06-01', 20, 'commissioning', 'parquet', repeat('0', 64),
               1, 'x', 3000, 6.0, '{}', now(), true FROM installations WHERE name = 'heatmap-lift'""",
    f"""INSERT INTO trip_profiles (tenant_id, installation_id, trip_id, direction, height_basis, started_at, bin_edges,
            counts, estimated, twin, deviation, measured, cw_twin, defects, meta)
        SELECT 1, t.installation_id, t.id, 'up', b.basis, t.started_at,
               (SELECT json_agg(round((0.4 + 0.05 * k)::numeric, 2)) FROM generate_series(0, {N_BINS}) k),
               (SELECT json_agg(40) FROM generate_series(1, {N_BINS})),
               CASE WHEN b.basis = 'car' THEN (SELECT json_agg(-24 - random()) FROM generate_series(1, {N_BINS})) END,
               CASE WHEN b.basis = 'car' THEN (SELECT json_agg(-24.0) FROM generate_series(1, {N_BINS})) END,
               (SELECT json_agg(random() - 0.5) FROM generate_series(1, {N_BINS})),
               CASE WHEN b.basis = 'car' THEN (SELECT json_agg(-24 - random()) FROM generate_series(1, {N_BINS})) END,
               CASE WHEN b.basis = 'car' THEN (SELECT json_agg(14.5) FROM generate_series(1, {N_BINS})) END,
               CASE WHEN b.basis = 'rail' THEN '[]'::json END, '{{}}'
        FROM trips t CROSS JOIN (VALUES ('car')) AS b(basis) WHERE t.trip_uid = 'commissioning-1'""",
    """INSERT INTO trip_kpis (tenant_id, installation_id, trip_id, direction, started_at, n_samples, rms_deviation,
            max_abs_deviation, max_deviation_height, mean_f_estimated, mean_f_twin, mean_f_measured)
        SELECT 1, installation_id, id, 'up', started_at, 1500, 0.3, 0.5, 1.2, -24.5, -24, -24.5
        FROM trips WHERE trip_uid = 'commissioning-1'""",
    """INSERT INTO trip_signals (tenant_id, installation_id, trip_id, channel, unit, t, measured, estimated, rms_error,
            error_pct, n_samples)
        SELECT 1, t.installation_id, t.id, c.ch, c.unit,
               (SELECT json_agg(k * 0.015) FROM generate_series(0, 399) k),
               (SELECT json_agg(c.lvl + random() + 0 * k) FROM generate_series(0, 399) k),
               (SELECT json_agg(c.lvl + random() + 0 * k) FROM generate_series(0, 399) k), 0.8, 0.2, 2951
        FROM trips t CROSS JOIN (VALUES ('f_rope_cabin', 'N', 500.0), ('a_cabin', 'm/s²', 0.0)) AS c(ch, unit, lvl)
        WHERE t.trip_uid = 'commissioning-1'""",
    "ANALYZE",
]


def baseline_states() -> dict[str, str]:
    """The JSON a stored baseline carries (``liftcore.monitoring.baseline.Baseline.to_dict``) on the bench's 34
    bins: learned, and still learning (its 10-trip history not yet absorbed)."""
    import json

    import numpy as np

    rng = np.random.default_rng(13)
    edges = np.round(0.4 + 0.05 * np.arange(N_BINS + 1), 2)

    def state(learning: bool) -> str:
        return json.dumps({"edges": edges.tolist(), "centre": rng.normal(0, 0.3, N_BINS).tolist(),
                           "slope": rng.normal(0, 0.01, N_BINS).tolist(), "cusum_pos": [0.0] * N_BINS,
                           "cusum_neg": [0.0] * N_BINS, "spread": rng.uniform(0.5, 1.5, N_BINS).tolist(),
                           "count": [4 if learning else 10] * N_BINS,
                           "history": rng.normal(0, 0.5, (10, N_BINS)).tolist(), "history_load": [0.5] * 10,
                           "learning": learning, "learned_bins": 0 if learning else N_BINS,
                           "travelled_bins": N_BINS})

    return {"learning": state(True), "learned": state(False)}


def timed(fn, repeat: int) -> tuple[float, float, float, object]:
    out = fn()  # warm-up: first-request caches (templates, statements)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts), max(ts), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--keep", action="store_true", help="keep the scratch database (prints its name)")
    args = ap.parse_args()

    import warnings

    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from fastapi.testclient import TestClient

    from app.core.db import migrate, session_scope
    from app.core.settings import Settings
    from app.main import create_app
    from app.services import dashboard
    from app.services.tenants import Principal, create_key

    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    name = f"liftmon_bench_dash_{uuid.uuid4().hex[:8]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(PG_URL).set(database=name).render_as_string(hide_password=False)
    try:
        migrate(url)
        eng = create_engine(url)
        t0 = time.perf_counter()
        with eng.begin() as c:
            params = {"baselines": baseline_states()}
            for sql in SEED_SQL:
                sql, bind = sql if isinstance(sql, tuple) else (sql, None)
                c.execute(text(sql), params[bind] if bind else {})
        with eng.connect() as c:
            n_kpi = c.scalar(text("SELECT count(*) FROM trip_kpis"))
            n_inst = c.scalar(text("SELECT count(*) FROM installations"))
            n_prof = c.scalar(text("SELECT count(*) FROM trip_profiles"))
            heat_id = c.scalar(text("SELECT id FROM installations WHERE name = 'heatmap-lift'"))
            comm_id = c.scalar(text("SELECT id FROM trips WHERE trip_uid = 'commissioning-1'"))
        print(f"seeded {n_inst:,} installations, {n_kpi:,} KPI rows, {n_prof:,} profiles in "
              f"{time.perf_counter() - t0:.1f} s")
        with tempfile.TemporaryDirectory() as tmp:
            settings = Settings(data_dir=Path(tmp), database_url=url)
            app = create_app(settings)
            with TestClient(app) as client:
                with session_scope(app.state.liftmon.sessions) as s:
                    _, key = create_key(s, "bench", "admin")
                r = client.post("/login", data={"key": key}, follow_redirects=False)
                assert r.status_code == 303, r.text
                who = Principal(tenant_id=1, role="admin", key_id="bench")
                first = client.get("/")
                import re

                nxt = re.search(r'href="(/\?[^"]*cursor=[^"]+)"', first.text).group(1).replace("&amp;", "&")
                with app.state.liftmon.sessions() as s:  # a deep page: the cursor after 9,000 installations
                    _, deep, _ = dashboard.fleet_page(s, who, limit=9000)
                rows = []

                def page(path, headers=None):
                    def go():
                        r = client.get(path, headers=headers or {})
                        assert r.status_code == 200, (path, r.status_code, r.text[:300])
                        return r
                    return go

                def svc(fn):
                    def go():
                        with app.state.liftmon.sessions() as s:
                            return fn(s)
                    return go

                cases = [
                    ("fleet page 1 (50 of 10,000, ranked)", page("/"), 0.300),
                    ("fleet page 2 (by its cursor)", page(nxt), 0.300),
                    ("fleet page after 9,000 (cursor)", page(f"/?cursor={deep}&start=9001"), 0.300),
                    ("fleet filtered: open alarms", page("/?alarm=open"), 0.300),
                    ("fleet filtered: name contains '12'", page("/?name=12"), 0.300),
                    ("  fleet query alone (service)", svc(lambda s: dashboard.fleet_page(s, who, limit=50)), None),
                    (f"installation page, heatmap of {HEAT_TRIPS:,} trips", page(f"/installations/{heat_id}"), 0.500),
                    ("  heatmap query + binning alone", svc(lambda s: dashboard.deviation_heatmap(s, heat_id)), None),
                    ("trip page (commissioning: Figures 7 and 8)", page(f"/installations/{heat_id}/trips/{comm_id}"),
                     None),
                    ("reference: API /api/v1/fleet (JSON, 1,000 installations)",
                     page("/api/v1/fleet", {"X-API-Key": key}), None),
                    ("reference: SELECT 1 round trip", svc(lambda s: s.execute(text("SELECT 1")).scalar()), None),
                ]
                print(f"\n{'case':62s} {'median':>9s} {'[min..max]':>19s}  target")
                for label, fn, target in cases:
                    med, lo, hi, out = timed(fn, args.repeat)
                    verdict = "" if target is None else (f"< {target * 1000:.0f} ms "
                                                         f"{'PASS' if med < target else 'FAIL'}")
                    print(f"{label:62s} {med * 1000:7.1f} ms [{lo * 1000:6.1f}..{hi * 1000:6.1f}]  {verdict}")
                    rows.append((label, out))
                print("\npage weight (what the browser downloads):")
                for label, path in [("fleet page HTML", "/"),
                                    ("installation page HTML (heatmap inline)", f"/installations/{heat_id}"),
                                    ("trip page HTML (commissioning)", f"/installations/{heat_id}/trips/{comm_id}")]:
                    r = client.get(path)
                    sent = int(r.headers.get("content-length", len(r.content)))
                    print(f"  {label:44s} {len(r.content) / 1024:8.1f} kB raw, {sent / 1024:7.1f} kB sent "
                          f"({r.headers.get('content-encoding', 'identity')})")
                total = 0
                for asset in ("/vendor/plotly.min.js", "/static/app.js", "/static/app.css"):
                    r = client.get(asset)
                    sent = len(gzip.compress(r.content)) if r.headers.get("content-encoding") != "gzip" else \
                        int(r.headers.get("content-length", 0))
                    total += sent
                    print(f"  {asset:44s} {len(r.content) / 1024:8.1f} kB raw, {sent / 1024:7.1f} kB sent "
                          f"(cached a day after the first visit)")
                print(f"  static assets of a first visit: {total / 1024:.0f} kB")
        eng.dispose()
    finally:
        if not args.keep:
            with admin.connect() as c:
                c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        else:
            print("kept database", name)
        admin.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
