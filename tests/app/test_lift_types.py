"""Lift types through the HTTP API (issue 24): created from a datasheet (TOML text or its tables as JSON)
with every derived parameter and its source, refused naming the field with nothing stored, and seen
only by their tenant."""

from __future__ import annotations

import tomllib

from liftcore.physics import datasheet as ds

MID_RISE = (ds.LIFT_TYPES_DIR / "mid-rise.toml").read_text()


def test_a_lift_type_from_its_datasheet_with_the_sources_of_its_parameters(client, keys):
    r = client.post("/api/v1/lift-types", json={"toml": MID_RISE}, headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    lt = r.json()
    assert lt["name"] == "mid-rise" and lt["landings_m"][0] == 1.5 and lt["landings_m"][-1] == 21.5
    params = {p["parameter"]: p for p in lt["parameters"]}
    assert params["counterweight.mass"]["value"] == 1015.0 and params["counterweight.mass"]["source"] == "derived"
    assert params["motion.rated_load"]["source"] == "datasheet" and params["cabin_shoes.preload_head"]["source"] == "typical"
    assert params["controller.speed_kp"]["unit"] == "A s/rad" and "4 Hz" in params["controller.speed_kp"]["how"]
    # the same datasheet as JSON tables; any role of the tenant reads it, another tenant does not see it
    sheet = tomllib.loads(MID_RISE) | {"name": "mid-rise-json"}
    assert client.post("/api/v1/lift-types", json={"datasheet": sheet}, headers=keys["a_admin"]).status_code == 201
    listed = client.get("/api/v1/lift-types", headers=keys["a_viewer"]).json()
    assert [x["name"] for x in listed] == ["mid-rise", "mid-rise-json"]
    assert client.get(f"/api/v1/lift-types/{lt['id']}", headers=keys["a_uploader"]).json() == lt
    assert client.get(f"/api/v1/lift-types/{lt['id']}", headers=keys["b_admin"]).status_code == 404
    assert client.get("/api/v1/lift-types", headers=keys["b_admin"]).json() == []
    # names are unique in a tenant, not across tenants; only an admin creates
    assert client.post("/api/v1/lift-types", json={"toml": MID_RISE}, headers=keys["a_admin"]).status_code == 409
    assert client.post("/api/v1/lift-types", json={"toml": MID_RISE}, headers=keys["b_admin"]).status_code == 201
    assert client.post("/api/v1/lift-types", json={"toml": MID_RISE}, headers=keys["a_operator"]).status_code == 403


def test_a_bad_datasheet_is_refused_naming_the_field_and_nothing_is_stored(client, keys):
    cases = [(MID_RISE.replace("rated_speed_m_s = 1.0", "rated_speed_m_s = 60"), "ride.rated_speed_m_s", "m/min"),
             (MID_RISE.replace("mass_kg = 700          # the car with its sling\n", ""), "car.mass_kg", "missing"),
             (MID_RISE.replace('roping = "1:1"', 'roping = "2:1"'), "suspension.roping", "not modelled"),
             (MID_RISE.replace("rated_torque_n_m = 540", "rated_torque_n_m = 100"), "machine.rated_torque_n_m",
              "cannot move"),
             ("car = {mass_kg = 700", "toml", "not a TOML datasheet")]
    for text, field, words in cases:
        r = client.post("/api/v1/lift-types", json={"toml": text}, headers=keys["a_admin"])
        assert r.status_code == 422, (field, r.text)
        body = r.json()
        assert [p["channel"] for p in body["problems"]] == [field] and words in body["detail"], body
    both = client.post("/api/v1/lift-types", json={"toml": MID_RISE, "datasheet": {}}, headers=keys["a_admin"])
    assert both.status_code == 422 and both.json()["problems"][0]["channel"] == "toml"
    assert client.get("/api/v1/lift-types", headers=keys["a_admin"]).json() == []


def test_a_stored_datasheet_that_no_longer_derives_is_shown_with_the_reason(client, keys, sessions):
    from app.core.db import session_scope
    from app.models import LiftType

    r = client.post("/api/v1/lift-types", json={"toml": MID_RISE}, headers=keys["a_admin"])
    with session_scope(sessions) as s:  # as if a later liftmon's derivation refused what an older one took
        row = s.get(LiftType, r.json()["id"])
        row.datasheet = {**row.datasheet, "version": 0}
    shown = client.get(f"/api/v1/lift-types/{r.json()['id']}", headers=keys["a_admin"])
    assert shown.status_code == 200 and shown.json()["parameters"] == [] and "version" in shown.json()["problem"]
