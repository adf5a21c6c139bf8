"""The dashboard's server side without a browser, on SQLite and PostgreSQL: the fleet page's ranked
keyset query against the API's own ranking, the exports against the KPI API, the session tokens."""

from __future__ import annotations

import datetime as dt
import io
import random

import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from app.auth.session import SESSION_TTL_S, Sessions
from app.core.db import session_scope
from app.models import Alarm, Installation, Trip, TripKpi, TripProfile
from app.services import dashboard, history
from app.services.tenants import Principal

T0 = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)


def _seed_fleet(sessions, tenant_id: int, n: int, seed: int = 1) -> None:
    """``n`` installations with random latest KPIs (some without trips, some with alarms, ties)."""
    rng = random.Random(seed)
    with session_scope(sessions) as s:
        for i in range(n):
            thr = rng.choice([2.0, 5.0, 10.0])
            inst = Installation(tenant_id=tenant_id, name=f"lift-{i:03d}", preset=rng.choice(["test-bench", "mid-rise"]),
                                twin_version=1, estimator={}, alarm_config={"threshold_n": thr, "k": 1, "n": 1},
                                bins={"z_min": 0, "z_max": 2, "width_m": 0.5})
            s.add(inst)
            s.flush()
            n_trips = rng.choice([0, 1, 3])
            for k in range(n_trips):
                t = Trip(tenant_id=tenant_id, installation_id=inst.id, trip_uid=f"t{k}", started_at=T0 + dt.timedelta(hours=k),
                         mode="service", fmt="parquet", sha256="0" * 64, size_bytes=1, storage_path="x", n_samples=1,
                         duration_s=1.0, meta={})
                s.add(t)
                s.flush()
                for d in ("up", "down"):
                    dev = rng.choice([None, 1.0, 4.0, rng.uniform(0, 20)])  # repeated values make ties
                    s.add(TripKpi(tenant_id=tenant_id, installation_id=inst.id, trip_id=t.id, direction=d,
                                  started_at=t.started_at, n_samples=1, max_abs_deviation=dev, rms_deviation=dev))
            for j in range(rng.choice([0, 0, 1, 2])):
                s.add(Alarm(tenant_id=tenant_id, installation_id=inst.id, direction="up", rule="k_of_n", bin_index=1 + j,
                            height_m=0.75, height_lo_m=0.5, height_hi_m=1.0, deviation_n=5.0,
                            status=rng.choice(["open", "acknowledged", "resolved"]), message="m",
                            due_at=rng.choice([None, T0 + dt.timedelta(days=rng.choice([1, 2, 2, 30]))])))


@pytest.fixture
def tenant(sessions, keys):
    from sqlalchemy import select

    from app.models import Tenant

    with sessions() as s:
        tid = s.scalar(select(Tenant.id).where(Tenant.name == "A"))
    _seed_fleet(sessions, tid, 57)
    return Principal(tenant_id=tid, role="viewer", key_id="k")


def test_fleet_pages_follow_the_api_ranking_and_cover_every_installation_once(sessions, tenant):
    with sessions() as s:
        expected = [(e.installation.id, e.condition) for e in history.fleet(s, tenant)]  # the API's ranking
        got, cursor, pages = [], None, 0
        while True:
            rows, cursor, total = dashboard.fleet_page(s, tenant, limit=10, cursor=cursor)
            got += [(r.id, r.condition) for r in rows]
            pages += 1
            if cursor is None:
                break
    assert total == 57 and pages == 6
    assert [i for i, _ in got] == [i for i, _ in expected]
    for (_, c_got), (_, c_exp) in zip(got, expected):
        assert (c_got is None) == (c_exp is None) and (c_got is None or c_got == pytest.approx(c_exp))


def test_fleet_ranked_by_due_date_covers_every_installation_once_earliest_first(sessions, tenant):
    from sqlalchemy import select

    from app.models import Alarm, Installation

    with sessions() as s:
        due = {i: None for i in s.scalars(select(Installation.id).where(Installation.tenant_id == tenant.tenant_id))}
        for a in s.scalars(select(Alarm).where(Alarm.status.in_(("open", "acknowledged")), Alarm.due_at.is_not(None))):
            due[a.installation_id] = min(filter(None, (due.get(a.installation_id), a.due_at)))
        got, cursor, pages = [], None, 0
        while True:
            rows, cursor, total = dashboard.fleet_page(s, tenant, limit=10, cursor=cursor, sort="due")
            got += [r.id for r in rows]
            pages += 1
            if cursor is None:
                break
        with pytest.raises(Exception, match="sort must be one of"):
            dashboard.fleet_page(s, tenant, sort="alphabetical")
    far = dt.datetime.max.replace(tzinfo=dt.timezone.utc)
    assert sorted(got) == sorted(due) and len(got) == len(set(got)) == total == 57 and pages == 6
    assert got == sorted(due, key=lambda i: (due[i] or far, i))
    assert sum(d is not None for d in due.values()) >= 5  # the seed has due dates to rank


def test_fleet_filters(sessions, tenant):
    with sessions() as s:
        everyone = {e.installation.id: e for e in history.fleet(s, tenant)}
        rows, _, total = dashboard.fleet_page(s, tenant, preset="mid-rise", limit=1000)
        assert {r.id for r in rows} == {i for i, e in everyone.items() if e.installation.preset == "mid-rise"}
        rows, _, _ = dashboard.fleet_page(s, tenant, alarm="none", limit=1000)
        assert {r.id for r in rows} == {i for i, e in everyone.items() if not e.open_alarms}
        rows, _, _ = dashboard.fleet_page(s, tenant, alarm="open", limit=1000)
        assert {r.id for r in rows} == {i for i, e in everyone.items() if any(a.status == "open" for a in e.open_alarms)}
        rows, _, total = dashboard.fleet_page(s, tenant, name="LIFT-00", limit=1000)
        assert total == 10 and all(r.name.startswith("lift-00") for r in rows)
        rows, _, total = dashboard.fleet_page(s, tenant, name="%", limit=1000)  # LIKE wildcards are literal
        assert total == 0
        other = Principal(tenant_id=tenant.tenant_id + 100, role="viewer", key_id="k")
        assert dashboard.fleet_page(s, other)[2] == 0


def test_heatmap_averages_trips_into_columns(sessions, keys, installation):
    from sqlalchemy import select

    from app.models import Tenant

    with sessions() as s:
        tid = s.scalar(select(Tenant.id).where(Tenant.name == "A"))
    edges = [0.0, 0.5, 1.0, 1.5]
    with session_scope(sessions) as s:
        for k in range(7):
            t = Trip(tenant_id=tid, installation_id=installation["id"], trip_uid=f"h{k}", started_at=T0 + dt.timedelta(hours=k),
                     mode="service", fmt="parquet", sha256="0" * 64, size_bytes=1, storage_path="x", n_samples=1,
                     duration_s=1.0, meta={})
            s.add(t)
            s.flush()
            s.add(TripProfile(tenant_id=tid, installation_id=installation["id"], trip_id=t.id, direction="up",
                              started_at=t.started_at, bin_edges=edges, counts=[1, 1, 1], estimated=[0, 0, 0],
                              twin=[0, 0, 0], deviation=[float(k), None, 2.0 * k], measured=None))
    with sessions() as s:
        [m] = dashboard.deviation_heatmap(s, installation["id"], max_columns=3)
    assert m.trips_per_column == 3 and m.n_trips == 7 and m.centres == [0.25, 0.75, 1.25]
    assert m.z.shape == (3, 3)
    assert m.z[0].tolist() == [1.0, 4.0, 6.0]  # means of trips 0-2, 3-5, 6
    assert all(v != v for v in m.z[1])  # no sample: NaN, drawn empty
    assert m.times[1] == T0 + dt.timedelta(hours=3)


def _upload_two(client, keys, installation):
    from tests.app.factories import upload

    for k in range(2):
        r = upload(client, installation["id"], keys["a_admin"], trip_id=f"x{k}", up=k == 0,
                   start=T0 + dt.timedelta(hours=k))
        assert r.status_code == 202, r.text


def test_exports_match_the_kpi_api(client, keys, installation, sessions, app, settings):
    from app.jobs import runner

    queue = app.state.liftmon.queue
    queue.context = runner.JobContext.create(settings)
    try:
        _upload_two(client, keys, installation)
        queue.drain()
    finally:
        queue.context.engine.dispose()
    iid = installation["id"]
    api = client.get(f"/api/v1/installations/{iid}/kpis", headers=keys["a_viewer"]).json()["items"]
    r = client.get(f"/api/v1/installations/{iid}/kpis/export", params={"format": "csv"}, headers=keys["a_viewer"])
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    t = pacsv.read_csv(io.BytesIO(r.content))
    assert t.num_rows == len(api) == 2
    by = {(row["trip_id"], row["direction"]): row for row in api}
    for row in t.to_pylist():
        ref = by[(row["trip_id"], row["direction"])]
        assert row["max_abs_deviation"] == pytest.approx(ref["max_abs_deviation"])
        assert row["trip_uid"] in ("x0", "x1")
    r = client.get(f"/api/v1/installations/{iid}/profiles/export", params={"format": "parquet"}, headers=keys["a_viewer"])
    p = pq.read_table(io.BytesIO(r.content))
    trip = client.get(f"/api/v1/installations/{iid}/trips/{api[0]['trip_id']}", headers=keys["a_viewer"]).json()
    prof = trip["profiles"][0]
    rows = [x for x in p.to_pylist() if x["trip_id"] == trip["id"] and x["direction"] == prof["direction"]
            and x["height_basis"] == prof["height_basis"]]
    assert [x["deviation_n"] for x in rows] == pytest.approx(prof["deviation"], nan_ok=True)
    assert [x["cw_twin_n"] for x in rows] == pytest.approx(prof["cw_twin"], nan_ok=True)  # the counterweight's too
    assert [x["bin_lo_m"] for x in rows] == prof["bin_edges"][:-1]
    raw = client.get(f"/api/v1/installations/{iid}/trips/{trip['id']}/raw", headers=keys["a_viewer"])
    assert raw.status_code == 200 and raw.content[:4] == b"PAR1"
    import hashlib

    assert hashlib.sha256(raw.content).hexdigest() == trip["sha256"]
    # other tenants and uploader keys get nothing; no credentials at all is 401
    assert client.get(f"/api/v1/installations/{iid}/kpis/export", headers=keys["b_admin"]).status_code == 404
    assert client.get(f"/api/v1/installations/{iid}/kpis/export", headers=keys["a_uploader"]).status_code == 403
    assert client.get(f"/api/v1/installations/{iid}/kpis/export").status_code == 401
    assert client.get(f"/api/v1/installations/{iid}/kpis/export?format=xlsx", headers=keys["a_viewer"]).status_code == 422


def test_session_tokens_are_signed_short_lived_and_end_with_the_key(client, keys, sessions):
    import time

    sess = Sessions(b"s" * 32, 0)
    who = Principal(tenant_id=1, role="viewer", key_id="abc")
    tok = sess.issue(who, "A", now=1000.0)
    assert sess.verify(tok, now=1000.0 + SESSION_TTL_S - 1).principal == who
    assert sess.verify(tok, now=1000.0 + SESSION_TTL_S) is None  # expired
    body, sig = tok.split(".")
    forged = body.replace(body[5], "A" if body[5] != "A" else "B") + "." + sig
    assert sess.verify(forged, now=1000.0) is None
    assert Sessions(b"t" * 32, 0).verify(tok, now=1000.0) is None  # another server's secret
    # through the app: sign in, then revoke the key: the session ends
    from app.services.tenants import revoke_key

    key = keys["a_viewer"]["X-API-Key"]
    r = client.post("/login", data={"key": key}, follow_redirects=False)
    assert r.status_code == 303 and "liftmon_session" in r.cookies
    assert client.get("/alarms").status_code == 200
    with session_scope(sessions) as s:
        revoke_key(s, key.split("_")[1])
    time.sleep(client.app.state.liftmon.settings.api_key_cache_ttl_s + 0.1)
    r = client.get("/alarms", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/login")


def test_pages_answer_errors_in_words(client, keys):
    r = client.post("/login", data={"key": keys["a_admin"]["X-API-Key"]}, follow_redirects=False)
    assert r.status_code == 303
    r = client.get("/installations/424242")
    assert r.status_code == 404 and "installation 424242 not found" in r.text and "Traceback" not in r.text
    r = client.get("/?alarm=sometimes")
    assert r.status_code == 422 and "alarm filter must be one of" in r.text
    r = client.get("/?cursor=bm90LWEtY3Vyc29y")
    assert r.status_code == 422 and "cursor" in r.text


def test_learning_is_said_by_the_api_and_the_pages(client, keys, sessions):
    from app.models import DeviationBaseline
    from liftcore.monitoring import baseline as lb

    learned = client.post("/api/v1/installations", json={"name": "learns", "preset": "test-bench"},
                          headers=keys["a_admin"]).json()
    absolute = client.post("/api/v1/installations", json={"name": "absolute", "preset": "test-bench",
                                                           "alarms": {"mode": "absolute"}}, headers=keys["a_admin"]).json()
    assert learned["baseline"] == {"learning": True, "trips_learned": 0, "trips_needed": 10}
    assert absolute["baseline"]["learning"] is False  # the absolute rule learns nothing
    edges = [0.0, 0.5, 1.0]
    rule = lb.BaselineRule()
    done = lb.learn([[1.0, 2.0]] * 10, edges, rule)  # every bin learned from 10 trips
    half = lb.learn([[1.0, 2.0]] * 7, edges, rule)  # 7 of 10: still learning
    assert not done.learning and half.learning
    with session_scope(sessions) as s:
        tenant_id = s.get(Installation, learned["id"]).tenant_id
        for direction, b, n in (("up", done, 10), ("down", half, 7)):
            s.add(DeviationBaseline(tenant_id=tenant_id, installation_id=learned["id"], direction=direction, trips=n,
                                    state=b.to_dict()))
    seen = client.get(f"/api/v1/installations/{learned['id']}", headers=keys["a_viewer"]).json()["baseline"]
    assert seen == {"learning": True, "trips_learned": 7, "trips_needed": 10}
    listed = {i["id"]: i["baseline"] for i in client.get("/api/v1/installations", headers=keys["a_viewer"]).json()["items"]}
    fleet = {e["installation"]["id"]: e["installation"]["baseline"]
             for e in client.get("/api/v1/fleet", headers=keys["a_viewer"]).json()["items"]}
    assert listed[learned["id"]] == fleet[learned["id"]] == seen
    assert client.post("/login", data={"key": keys["a_admin"]["X-API-Key"]}, follow_redirects=False).status_code == 303
    assert "learning 7/10" in client.get("/").text
    page = client.get(f"/installations/{learned['id']}").text
    assert 'id="learning"' in page and "7 of 10 trips" in page
    assert 'id="learning"' not in client.get(f"/installations/{absolute['id']}").text
    with session_scope(sessions) as s:  # the down direction learns its last three trips
        row = s.query(DeviationBaseline).filter_by(installation_id=learned["id"], direction="down").one()
        row.state, row.trips = done.to_dict(), 10
    seen = client.get(f"/api/v1/installations/{learned['id']}", headers=keys["a_viewer"]).json()["baseline"]
    assert seen == {"learning": False, "trips_learned": 10, "trips_needed": 10}
    assert 'id="learning"' not in client.get(f"/installations/{learned['id']}").text
