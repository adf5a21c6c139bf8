"""Tenant and role probes for every route of the API.

:data:`MAY` names, for every route the app serves, the roles that may call it. The test fails when
a route has no entry (a new route must say who may call it). Every role of tenant A then calls every
route on tenant B's objects and gets 404 where its role may act (B's objects do not exist for A)
and 403 where it may not; on tenant A's own objects it gets 403 where it may not act and neither
401, 403 nor 404 where it may. List routes show A nothing of B's.
"""

from __future__ import annotations

import pytest

from app.core.db import session_scope
from app.models import Alarm
from tests.app.factories import CTYPE, trip_bytes

ALL = ("admin", "operator", "viewer", "uploader")
READ = ("admin", "operator", "viewer")
MAY: dict[tuple[str, str], tuple[str, ...]] = {
    ("POST", "/api/v1/installations"): ("admin",),
    ("GET", "/api/v1/installations"): ALL,
    ("GET", "/api/v1/installations/{installation_id}"): ALL,
    ("PATCH", "/api/v1/installations/{installation_id}"): ("admin",),
    ("POST", "/api/v1/installations/{installation_id}/trips"): ("admin", "uploader"),
    ("GET", "/api/v1/installations/{installation_id}/trips"): READ,
    ("GET", "/api/v1/installations/{installation_id}/trips/{trip_id}"): READ,
    ("GET", "/api/v1/installations/{installation_id}/trips/{trip_id}/plot"): READ,
    ("GET", "/api/v1/installations/{installation_id}/kpis"): READ,
    ("GET", "/api/v1/installations/{installation_id}/kpis/plot"): READ,
    ("GET", "/api/v1/fleet"): READ,
    ("GET", "/api/v1/alarms"): READ,
    ("POST", "/api/v1/alarms/{alarm_id}/acknowledge"): ("admin", "operator"),
    ("POST", "/api/v1/alarms/{alarm_id}/resolve"): ("admin", "operator"),
    ("GET", "/api/v1/alarms/{alarm_id}/sizes"): READ,
    ("GET", "/api/v1/plan"): READ,
    ("GET", "/api/v1/storage"): READ,
    ("PUT", "/api/v1/storage"): ("admin",),
    ("POST", "/api/v1/installations/{installation_id}/maintenance-actions"): ("admin", "operator"),
    ("GET", "/api/v1/installations/{installation_id}/maintenance-actions"): READ,
    ("GET", "/api/v1/jobs"): ALL,
    ("GET", "/api/v1/jobs/{job_id}"): ALL,
    ("POST", "/api/v1/jobs/{job_id}/retry"): ("admin",),
    ("GET", "/metrics"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/kpis/export"): READ,
    ("GET", "/api/v1/installations/{installation_id}/profiles/export"): READ,
    ("GET", "/api/v1/installations/{installation_id}/trips/{trip_id}/profiles/export"): READ,
    ("GET", "/api/v1/installations/{installation_id}/trips/{trip_id}/raw"): READ,
    ("GET", "/api/v1/installations/{installation_id}/baseline"): READ,
    ("POST", "/api/v1/installations/{installation_id}/baseline/reset"): ("admin",),
    ("POST", "/api/v1/installations/{installation_id}/baseline/relearn"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/alarm-rule"): READ,
    ("PUT", "/api/v1/installations/{installation_id}/alarm-rule"): ("admin",),
    ("POST", "/api/v1/webhooks"): ("admin",),
    ("GET", "/api/v1/webhooks"): ("admin",),
    ("DELETE", "/api/v1/webhooks/{webhook_id}"): ("admin",),
    ("POST", "/api/v1/webhooks/{webhook_id}/test"): ("admin",),
    ("GET", "/api/v1/webhooks/{webhook_id}/deliveries"): ("admin",),
    ("PUT", "/api/v1/installations/{installation_id}/twin-fmu"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/twin-fmu"): ALL,
    ("DELETE", "/api/v1/installations/{installation_id}/twin-fmu"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/twin-fmu/checks"): READ,
    ("GET", "/api/v1/installations/{installation_id}/twin-fmu/checks/{job_id}"): READ,
    ("POST", "/api/v1/studies"): ("admin",),
    ("GET", "/api/v1/studies/{study_job_id}"): READ,
    ("GET", "/api/v1/installations/{installation_id}/twins"): READ,
    ("POST", "/api/v1/installations/{installation_id}/twins"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/twins/{version}"): READ,
    ("POST", "/api/v1/installations/{installation_id}/twins/{version}/activate"): ("admin",),
    ("POST", "/api/v1/installations/{installation_id}/twins/rollback"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/calibrations"): READ,
    ("POST", "/api/v1/installations/{installation_id}/calibrations"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/calibrations/{calibration_id}"): READ,
    ("GET", "/api/v1/installations/{installation_id}/reanalyses"): READ,
    ("POST", "/api/v1/installations/{installation_id}/reanalyses"): ("admin",),
    ("GET", "/api/v1/installations/{installation_id}/reanalyses/{reanalysis_id}"): READ,
    ("POST", "/api/v1/installations/{installation_id}/whatif"): READ,
    ("POST", "/api/v1/lift-types"): ("admin",),
    ("GET", "/api/v1/lift-types"): ALL,
    ("GET", "/api/v1/lift-types/{lift_type_id}"): ALL,
}
#: Routes whose object may not exist yet on a tenant's own installation (404 = "none").
NONE_YET = {("GET", "/api/v1/installations/{installation_id}/twin-fmu"),
            ("DELETE", "/api/v1/installations/{installation_id}/twin-fmu"),
            ("GET", "/api/v1/installations/{installation_id}/twin-fmu/checks/{job_id}"),
            ("GET", "/api/v1/installations/{installation_id}/calibrations/{calibration_id}")}
#: Routes that delete what the probe made: called on the tenant's own objects last.
DESTRUCTIVE = {("DELETE", "/api/v1/webhooks/{webhook_id}")}
#: Routes anyone may call, without a key.
PUBLIC = {("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/openapi.json"), ("GET", "/docs"),
          ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc")}


def _routes(app) -> set[tuple[str, str]]:
    """Every (method, path) the app serves, from its OpenAPI document (all routes are in it)."""
    return {(m.upper(), path) for path, ops in app.openapi()["paths"].items() for m in ops}


def _objects(client, keys, sessions, tenant: str) -> dict[str, int]:
    """An installation, a trip with its job, and an open alarm of ``tenant`` ('a' or 'b')."""
    admin = keys[f"{tenant}_admin"]
    inst = client.post("/api/v1/installations", json={"name": f"probe-{tenant}"}, headers=admin).json()
    acc = client.post(f"/api/v1/installations/{inst['id']}/trips", content=trip_bytes(trip_id=f"probe-{tenant}"),
                      headers={**admin, "Content-Type": CTYPE["parquet"]}).json()
    with session_scope(sessions) as s:
        alarm = Alarm(tenant_id=_tenant_id(s, inst["id"]), installation_id=inst["id"], direction="up", rule="k_of_n", bin_index=3, height_m=1.0,
                      height_lo_m=0.95, height_hi_m=1.05, deviation_n=9.0, status="open", message="probe")
        s.add(alarm)
        s.flush()
        alarm_id = alarm.id
    hook = client.post("/api/v1/webhooks", json={"url": "http://93.184.216.34/hook", "description": f"probe-{tenant}"},
                       headers=admin).json()
    study = client.post("/api/v1/studies", json={"name": f"probe-{tenant}", "models": ["x5np"], "sensors": ["y6"],
                                                 "trips": 1}, headers=admin).json()
    reanalysis = client.post(f"/api/v1/installations/{inst['id']}/reanalyses", json={}, headers=admin).json()
    lift_type = client.post("/api/v1/lift-types", json={"toml": _lift_type_toml(f"probe-{tenant}")}, headers=admin).json()
    return {"installation_id": inst["id"], "trip_id": acc["trip_id"], "job_id": acc["job_id"], "alarm_id": alarm_id,
            "webhook_id": hook["id"], "study_job_id": study["job_id"], "version": 1, "calibration_id": acc["job_id"],
            "reanalysis_id": reanalysis["id"], "lift_type_id": lift_type["id"]}


def _lift_type_toml(name: str) -> str:
    from liftcore.physics.datasheet import LIFT_TYPES_DIR

    return (LIFT_TYPES_DIR / "mid-rise.toml").read_text().replace('name = "mid-rise"', f'name = "{name}"')


def _tenant_id(s, installation_id: int) -> int:
    from app.models import Installation

    return s.get(Installation, installation_id).tenant_id


def _call(client, method: str, path: str, ids: dict[str, int], headers: dict, role: str):
    url = path.format(**ids)
    if method == "POST" and path.endswith("/trips"):
        return client.post(url, content=trip_bytes(trip_id=f"probe-{role}"),
                           headers={**headers, "Content-Type": CTYPE["parquet"]})
    if method == "POST" and path == "/api/v1/installations":
        return client.post(url, json={"name": f"probe-new-{role}"}, headers=headers)
    if method == "PATCH":
        return client.patch(url, json={"twin_version": f"v-{role}"}, headers=headers)
    if method == "PUT" and path == "/api/v1/storage":
        return client.put(url, json={"raw_retention_days": 90}, headers=headers)
    if method == "PUT" and path.endswith("/alarm-rule"):
        return client.put(url, json={}, headers=headers)
    if method == "PUT" and path.endswith("/twin-fmu"):
        return client.put(url, json={"fmu_base64": "UEsFBgAAAAAAAAAAAAAAAAAAAAAAAA==", "mapping": {}}, headers=headers)
    if method == "POST" and path == "/api/v1/studies":
        return client.post(url, json={"name": f"probe-{role}-{ids['installation_id']}", "models": ["x5np"],
                                      "sensors": ["y6"], "trips": 1}, headers=headers)
    if method == "POST" and path.endswith("/calibrations"):
        return client.post(url, json={"trip_ids": [ids["trip_id"]]}, headers=headers)
    if method == "POST" and path.endswith("/reanalyses"):
        return client.post(url, json={}, headers=headers)
    if method == "POST" and path.endswith("/twins"):
        return client.post(url, json={"format": "not a twin"}, headers=headers)
    if method == "POST" and path.endswith("/whatif"):  # a segment the bench does not have: 422 before any run
        return client.post(url, json={"actions": ["mu:cabin-left:99:0.3"]}, headers=headers)
    if method == "POST" and path == "/api/v1/webhooks":
        return client.post(url, json={"url": "http://93.184.216.34/hook"}, headers=headers)
    if method == "POST" and path.endswith("/maintenance-actions"):
        return client.post(url, json={"kind": "lubricate", "note": f"probe-{role}"}, headers=headers)
    if method == "POST" and path == "/api/v1/lift-types":
        return client.post(url, json={"toml": _lift_type_toml(f"probe-new-{role}")}, headers=headers)
    return client.request(method, url, headers=headers)


def test_every_route_says_who_may_call_it(app):
    served = _routes(app) - PUBLIC
    assert served == set(MAY), {"without an entry": served - set(MAY), "gone": set(MAY) - served}


def test_tenant_a_roles_against_tenant_b_objects_and_their_own(client, keys, sessions):
    b = _objects(client, keys, sessions, "b")
    a = _objects(client, keys, sessions, "a")
    failures = []
    for (method, path), may in sorted(MAY.items(), key=lambda kv: (kv[0] in DESTRUCTIVE, kv[0])):
        for role in ALL:
            h = keys[f"a_{role}"]
            has_ids = "{" in path
            r = _call(client, method, path, b, h, role)
            if role not in may:
                want = {403}
            elif has_ids:
                want = {404}
            else:  # a list or a create: A's own scope
                want = {200, 201, 202}
            if r.status_code not in want:
                failures.append((role, method, path, "B", r.status_code, r.text[:200]))
            if role in may and not has_ids and method == "GET" and path != "/metrics":
                assert "probe-b" not in r.text, (role, path)  # nothing of B's in A's lists
            r = _call(client, method, path, a, h, role)
            own_ok = (401, 403) if (method, path) in NONE_YET else (401, 403, 404)
            bad = r.status_code != 403 if role not in may else r.status_code in own_ok
            if bad:
                failures.append((role, method, path, "A", r.status_code, r.text[:200]))
    assert not failures, "\n".join(map(str, failures))


def test_device_key_sees_only_its_installation_on_every_route(client, keys, sessions):
    """An uploader key bound to one installation gets 404 for every other installation's objects of
    its own tenant, like a foreign tenant's."""
    from app.services.tenants import create_key

    mine = _objects(client, keys, sessions, "a")
    other = client.post("/api/v1/installations", json={"name": "other"}, headers=keys["a_admin"]).json()
    acc = client.post(f"/api/v1/installations/{other['id']}/trips", content=trip_bytes(trip_id="other"),
                      headers={**keys["a_admin"], "Content-Type": CTYPE["parquet"]}).json()
    with session_scope(sessions) as s:
        _, key = create_key(s, "A", "uploader", installation_id=mine["installation_id"])
    dev = {"X-API-Key": key}
    ids = {"installation_id": other["id"], "trip_id": acc["trip_id"], "job_id": acc["job_id"],
           "alarm_id": mine["alarm_id"]}
    for (method, path), may in MAY.items():
        if "uploader" not in may or ("{installation_id}" not in path and "{job_id}" not in path):
            continue
        r = _call(client, method, path, ids, dev, "device")
        assert r.status_code == 404, (method, path, r.status_code)


@pytest.mark.parametrize("path", ["/api/v1/jobs", "/api/v1/installations"])
def test_lists_never_show_another_tenants_rows(client, keys, sessions, path):
    _objects(client, keys, sessions, "b")
    for role in ALL:
        items = client.get(path, headers=keys[f"a_{role}"]).json()["items"]
        assert items == [], (role, items)
