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
             (MID_RISE.replace('[guides]\nshoe = "sliding"', '[guides]\nshoe = "roller"'), "guides.shoe", "not modelled"),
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


LOW_RISE = (ds.LIFT_TYPES_DIR / "low-rise-mrl.toml").read_text()


def test_an_installation_from_a_lift_type_has_its_parameters_travel_and_bins(client, keys):
    from liftcore.physics.params import preset

    sheet = tomllib.loads(LOW_RISE) | {"name": "acme-mrl-2to1"}
    sheet["travel"]["landings_m"] = [1.5, 4.7, 7.9, 11.1, 14.3]  # one more stop than the shipped type
    lt = client.post("/api/v1/lift-types", json={"datasheet": sheet}, headers=keys["a_admin"]).json()
    r = client.post("/api/v1/installations", json={"name": "acme-1", "lift_type": lt["id"],
                                                   "overrides": {"motor": {"resistance": 2.5}}},
                    headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    inst = r.json()
    assert inst["lift_type"] == {"id": lt["id"], "name": "acme-mrl-2to1"}
    # its parameters are the lift type's, the override on top: rebuilt from what the API stores
    stored = preset(inst["preset"]).with_overrides(inst["overrides"])
    derived = ds.derive(sheet).params
    assert stored.rope.roping == 2 and stored.rope == derived.rope and stored.cabin == derived.cabin
    assert stored.load_height == derived.load_height and stored.motor.resistance == 2.5
    assert (inst["bins"]["z_min"], inst["bins"]["z_max"], inst["bins"]["width_m"]) == (1.5, 14.3, 0.25)
    assert client.get(f"/api/v1/installations/{inst['id']}", headers=keys["a_viewer"]).json()["lift_type"]["id"] == lt["id"]
    # another tenant's lift type is unknown to it; a lift type and a preset together are ambiguous
    for body, who in (({"name": "b-1", "lift_type": lt["id"]}, "b_admin"),
                      ({"name": "a-2", "lift_type": lt["id"], "preset": "mid-rise"}, "a_admin")):
        r = client.post("/api/v1/installations", json=body, headers=keys[who])
        assert r.status_code == 422 and r.json()["problems"][0]["channel"] == "lift_type", r.text
    assert [i["name"] for i in client.get("/api/v1/installations", headers=keys["b_admin"]).json()["items"]] == []


def test_the_shipped_lift_types_are_presets_of_the_api(client, keys):
    for name in ds.builtin_names():
        r = client.post("/api/v1/installations", json={"name": f"x-{name}", "preset": name}, headers=keys["a_admin"])
        assert r.status_code == 201, r.text
        lift = ds.builtin(name)
        assert (r.json()["bins"]["z_min"], r.json()["bins"]["z_max"]) == (lift.landings[0], lift.landings[-1])
    r = client.post("/api/v1/installations", json={"name": "y", "preset": "no-such-lift"}, headers=keys["a_admin"])
    assert r.status_code == 422 and "low-rise-mrl" in r.text
