"""Installations CRUD."""


def test_create_defaults(client, keys):
    r = client.post("/api/v1/installations", json={"name": "lift-7", "preset": "mid-rise"}, headers=keys["a_admin"])
    assert r.status_code == 201, r.text
    inst = r.json()
    assert inst["estimator"] == {"model": "x5np", "sensors": "y6", "cw_friction": "twin",
                                 "load_level": "auto"}
    assert inst["bins"] == {"z_min": 1.5, "z_max": 21.5, "width_m": 0.25}
    assert inst["alarms"]["threshold_n"] == 10.0 and inst["twin_version"] == "1"
    assert client.get(f"/api/v1/installations/{inst['id']}", headers=keys["a_viewer"]).json() == inst


def test_overrides_are_checked_against_the_preset(client, keys):
    ok = client.post("/api/v1/installations", json={"name": "a", "overrides": {"motor": {"resistance": 0.6}}},
                     headers=keys["a_admin"])
    assert ok.status_code == 201 and ok.json()["overrides"] == {"motor": {"resistance": 0.6}}
    bad = client.post("/api/v1/installations", json={"name": "b", "overrides": {"motor": {"resistence": 0.6}}},
                      headers=keys["a_admin"])
    assert bad.status_code == 422 and "resistence" in bad.json()["detail"]
    bad = client.post("/api/v1/installations", json={"name": "c", "overrides": {"engine": {"x": 1}}},
                      headers=keys["a_admin"])
    assert bad.status_code == 422 and "engine" in bad.json()["detail"]


def test_invalid_bodies_name_the_field(client, keys):
    cases = [({"name": "x", "estimator": {"model": "x99"}}, "estimator.model"),
             ({"name": "x", "estimator": {"sensors": "y19"}}, "estimator.sensors"),
             ({"name": "x", "alarms": {"k": 6, "n": 5}}, "alarms"),
             ({"name": "x", "bins": {"z_min": 2, "z_max": 1, "width_m": 0.1}}, "bins"),
             ({"name": "x", "preset": "skyscraper"}, "preset"),
             ({"name": ""}, "name")]
    for body, field in cases:
        r = client.post("/api/v1/installations", json=body, headers=keys["a_admin"])
        assert r.status_code == 422, body
        assert any(p["channel"].startswith(field) for p in r.json()["problems"]), (body, r.json())


def test_update_and_name_conflict(client, keys, installation):
    iid = installation["id"]
    # twin_version names the active twin version: new overrides make (and activate) version 2
    r = client.patch(f"/api/v1/installations/{iid}", json={"overrides": {"motor": {"resistance": 0.6}}, "estimator": {
                     "model": "x7", "sensors": "y13"}, "alarms": {"threshold_n": 5, "k": 1, "n": 1}},
                     headers=keys["a_admin"])
    assert r.status_code == 200, r.text
    assert r.json()["twin_version"] == "2" and r.json()["estimator"]["model"] == "x7"
    assert r.json()["alarms"]["k"] == 1
    r = client.patch(f"/api/v1/installations/{iid}", json={"twin_version": "1"}, headers=keys["a_admin"])
    assert r.status_code == 200 and r.json()["twin_version"] == "1"  # activates version 1 again
    r = client.patch(f"/api/v1/installations/{iid}", json={"twin_version": "7"}, headers=keys["a_admin"])
    assert r.status_code == 422 and "no twin version 7" in r.json()["detail"]
    client.post("/api/v1/installations", json={"name": "other"}, headers=keys["a_admin"])
    r = client.patch(f"/api/v1/installations/{iid}", json={"name": "other"}, headers=keys["a_admin"])
    assert r.status_code == 409
    r = client.post("/api/v1/installations", json={"name": "other"}, headers=keys["a_admin"])
    assert r.status_code == 409
    # the same name in another tenant is fine
    assert client.post("/api/v1/installations", json={"name": "other"}, headers=keys["b_admin"]).status_code == 201


def test_list_pagination(client, keys):
    ids = [client.post("/api/v1/installations", json={"name": f"i{k}"}, headers=keys["a_admin"]).json()["id"]
           for k in range(5)]
    seen, cursor = [], None
    while True:
        r = client.get("/api/v1/installations", params={"limit": 2, **({"cursor": cursor} if cursor else {})},
                       headers=keys["a_viewer"]).json()
        seen += [i["id"] for i in r["items"]]
        cursor = r["next_cursor"]
        if not cursor:
            break
    assert seen == ids
    assert client.get("/api/v1/installations", params={"cursor": "!!"}, headers=keys["a_viewer"]).status_code == 422
