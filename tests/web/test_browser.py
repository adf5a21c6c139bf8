"""The dashboard in a real browser (Chromium via playwright): every page loads with no console error
and no request to another host, plots carry the expected traces (read from the plotly graph objects
in the page), sign-in, upload, roles and tenant isolation."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tests.app.factories import trip_bytes

from .conftest import FAULT_HEIGHT, sign_in


def plot_data(page, div_id: str) -> list[dict]:
    # the plots are drawn on DOMContentLoaded; a poll of wait_for_function after that would be an
    # eval, which the pages' Content-Security-Policy refuses
    page.wait_for_load_state("load")
    page.wait_for_function(f"document.getElementById('{div_id}') && document.getElementById('{div_id}').data")
    return page.evaluate(f"""() => document.getElementById('{div_id}').data.map(t => ({{
        name: t.name, type: t.type || 'scatter', x: Array.from(t.x || []), y: Array.from(t.y || []),
        z: t.z ? t.z.map(r => Array.from(r)) : null}}))""")


def layout(page, div_id: str) -> dict:
    return page.evaluate(f"() => JSON.parse(JSON.stringify(document.getElementById('{div_id}').layout))")


def test_sign_in_keeps_a_session_cookie_never_the_key(new_page, demo):
    w = new_page(None)
    w.page.goto(demo.url + "/installations/%d" % demo.joint)
    assert "/login" in w.page.url  # a page without a session sends the browser to sign in, and back
    sign_in(w.page, demo.url, demo.keys["a_viewer"], f"/installations/{demo.joint}")
    assert w.page.url.endswith(f"/installations/{demo.joint}")
    cookies = w.page.context.cookies()
    [session] = [c for c in cookies if c["name"] == "liftmon_session"]
    assert session["httpOnly"] and session["sameSite"] == "Strict"
    key = demo.keys["a_viewer"]
    secret = key.split("_", 2)[2]
    assert secret not in session["value"] and secret not in w.page.url
    assert w.page.evaluate("() => document.cookie").find("liftmon_session") == -1  # not readable by scripts
    assert w.page.evaluate("() => JSON.stringify(localStorage) + JSON.stringify(sessionStorage)") == "{}{}"
    w.clean()


def test_a_wrong_key_is_refused_in_words(new_page, demo):
    w = new_page(None)
    w.page.goto(demo.url + "/login")
    w.page.fill("#key", "lm_000000000000_not-a-key")
    w.page.click("button[type=submit]")
    assert "not valid" in w.page.inner_text("#key-error")
    assert not [c for c in w.page.context.cookies() if c["name"] == "liftmon_session"]


def test_every_page_loads_clean(new_page, demo):
    w = new_page("a_admin")
    trip = demo.commissioning
    for path, heading in [("/", "Fleet"), ("/?sort=due", "Fleet"), (f"/installations/{demo.joint}", "bench-joint"),
                          (f"/installations/{demo.joint}/trips/{trip}", "Trip joint-comm"),
                          ("/alarms", "Alarms"), ("/plan", "Maintenance plan"), ("/upload", "Upload trips"), ("/study", "selection studies"),
                          ("/study/demo", "Study demo")]:
        w.page.goto(demo.url + path)
        w.page.wait_for_load_state("networkidle")
        assert heading in w.page.inner_text("h1"), path
        for div in w.page.query_selector_all("[data-plot]"):
            plot_data(w.page, div.get_attribute("id"))  # every plot rendered
    for path, sel in [("/docs", ".swagger-ui .info"), ("/redoc", "redoc, .api-info, h1")]:
        w.page.goto(demo.url + path)
        w.page.wait_for_selector(sel, timeout=20000)
    w.clean()


def test_fleet_ranks_the_faulty_lift_first_with_its_alarm_height(new_page, demo):
    w = new_page("a_viewer")
    rows = w.page.query_selector_all("#fleet tbody tr")
    names = [r.query_selector("td:nth-child(2) a").inner_text() for r in rows]
    assert names == ["bench-joint", "bench-healthy"]  # tenant B's lift is not listed
    chips = rows[0].query_selector_all(".alarm-chip")
    # one alarm per defect: up and down trips agree on the joint, so it is one alarm for both
    assert [c.inner_text().split()[0] for c in chips] == ["both"]
    for c in chips:  # the defect's heights span the joint and it peaks at it
        lo, hi = (float(x) for x in re.search(r"(\d+\.\d+)–(\d+\.\d+) m", c.inner_text()).groups())
        assert lo < FAULT_HEIGHT < hi
        assert abs(float(c.query_selector(".peak").inner_text()) - FAULT_HEIGHT) <= 0.15, c.inner_text()
    assert "none" in rows[1].query_selector("td:nth-child(5)").inner_text()
    # local time shown, UTC on hover
    t = rows[0].query_selector("time")
    assert t.get_attribute("title").endswith("UTC (hover: UTC)") and "UTC" not in t.inner_text()
    # filter by name and by alarm state (bookmarkable URLs)
    w.page.goto(demo.url + "/?name=HEALTHY")
    assert [r.inner_text() for r in w.page.query_selector_all("#fleet tbody td:nth-child(2) a")] == ["bench-healthy"]
    w.page.goto(demo.url + "/?alarm=open")
    assert [r.inner_text() for r in w.page.query_selector_all("#fleet tbody td:nth-child(2) a")] == ["bench-joint"]
    w.clean()


def test_installation_heatmap_shows_the_joint_band_and_the_joints(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(f"{demo.url}/installations/{demo.joint}")
    hist = plot_data(w.page, "plot-history")
    assert {t["name"] for t in hist} >= {"up: max |deviation|", "down: max |deviation|", "up: RMS deviation"}
    heat = plot_data(w.page, "plot-heatmap")
    maps = [t for t in heat if t["type"] == "heatmap"]
    assert [t["name"] for t in maps] == ["up: deviation", "down: deviation"]
    for t in maps:
        z = np.array([[np.nan if v is None else v for v in row] for row in t["z"]], dtype=float)
        assert z.shape == (len(t["y"]), len(t["x"]))
        band = np.nanmean(np.abs(z), axis=1)  # mean |deviation| per height over the trips
        assert abs(t["y"][int(np.nanargmax(band))] - FAULT_HEIGHT) <= 0.15  # the band is at the joint
    lay = layout(w.page, "plot-heatmap")
    joint_lines = sorted({round(s["y0"], 3) for s in lay["shapes"]})
    assert joint_lines == [0.625, 1.25, 1.875]  # test-bench rail joints marked on the height axis
    assert lay["yaxis"]["title"]["text"] == "up: height (m)" and "local time" in lay["xaxis2"]["title"]["text"]
    w.clean()


def test_trip_page_figure_7_with_measured_friction(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(f"{demo.url}/installations/{demo.joint}/trips/{demo.commissioning}")
    assert "done" in w.page.inner_text("#job-status")
    data = plot_data(w.page, "plot-friction")
    names = [t["name"] for t in data]
    assert names == ["up: estimated (EKF)", "up: twin-predicted", "up: measured", "up: deviation (estimated − twin)",
                     "up: counterweight, twin friction"]
    dev = data[3]
    x = np.array([np.nan if v is None else v for v in dev["x"]], dtype=float)
    assert abs(dev["y"][int(np.nanargmax(np.abs(x)))] - FAULT_HEIGHT) <= 0.15
    # the cabin goes up, so the counterweight goes down: its guide friction acts upwards (> 0), of
    # the order of the cabin's (the twin's rails: the same friction coefficients, a lighter shoe load)
    cw = np.array([np.nan if v is None else v for v in data[4]["x"]], dtype=float)
    cab = np.array([np.nan if v is None else v for v in data[1]["x"]], dtype=float)
    assert np.nanmedian(cw) > 0 and 0.1 < np.nanmedian(cw) / abs(np.nanmedian(cab)) < 10
    lay = layout(w.page, "plot-friction")
    assert lay["xaxis"]["title"]["text"] == "cabin friction (N)" and lay["yaxis"]["title"]["text"] == "cabin height (m)"
    assert lay["xaxis3"]["title"]["text"] == "counterweight friction, twin (N)"
    # the trip's own rail defects, in the planner's words: the joint's height, its rail (or
    # "undetermined"), its size in mm; one row per defect and direction
    rows = [r.split("\t") for r in w.page.inner_text("#trip-defects tbody").splitlines() if r.strip()]
    at_joint = [r for r in rows if abs(float(r[0].split()[0]) - FAULT_HEIGHT) <= 0.15]
    assert at_joint and at_joint[0][1].startswith(f"{FAULT_HEIGHT:.2f} m"), rows
    assert at_joint[0][2] in ("undetermined", "cabin-left", "cabin-right"), rows
    assert " mm" in at_joint[0][3] and abs(float(at_joint[0][3].split()[0]) - 1.0) < 0.5, rows  # the 1 mm joint
    w.clean()


def test_trip_page_figure_8_estimated_against_measured(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(f"{demo.url}/installations/{demo.joint}/trips/{demo.commissioning}")
    data = {t["name"]: t for t in plot_data(w.page, "plot-signals")}
    assert set(data) == {"rope tension at the cabin: measured", "rope tension at the cabin: estimated (EKF)",
                         "cabin acceleration: measured", "cabin acceleration: estimated (EKF)"}
    for label, tol in (("rope tension at the cabin", 0.01), ("cabin acceleration", 0.15)):
        m = np.array(data[f"{label}: measured"]["y"], float)
        e = np.array(data[f"{label}: estimated (EKF)"]["y"], float)
        assert 50 <= m.size <= 500 and m.size == e.size  # downsampled for the page
        # the smoothed state's prediction follows the sensor the estimator never read (y6: encoder and drive)
        assert np.sqrt(np.mean((e - m) ** 2)) < tol * np.sqrt(np.mean(m ** 2)), label
    assert data["cabin acceleration: measured"]["x"][-1] > 1.0  # seconds since departure
    lay = layout(w.page, "plot-signals")
    assert lay["yaxis"]["title"]["text"] == "rope tension at the cabin (N)"
    assert lay["yaxis2"]["title"]["text"] == "cabin acceleration (m/s²)"
    assert lay["xaxis"]["title"]["text"] == "time since departure (s)"
    rows = [r.inner_text() for r in w.page.query_selector_all("#signal-errors tbody tr")]
    assert len(rows) == 2 and all(re.search(r"\d+\.\d\d %", r) for r in rows)
    w.clean()


def test_a_service_trip_has_no_figure_8(new_page, demo):
    w = new_page("a_viewer")
    with demo.api("a_viewer") as c:
        trip = c.get(f"/api/v1/installations/{demo.healthy}/trips").json()["items"][0]
        body = c.get(f"/api/v1/installations/{demo.healthy}/trips/{trip['id']}").json()
    assert body["signals"] == [] and body["profiles"][0]["cw_twin"]
    w.page.goto(f"{demo.url}/installations/{demo.healthy}/trips/{trip['id']}")
    plot_data(w.page, "plot-friction")
    assert w.page.query_selector("#plot-signals") is None
    w.clean()


def test_upload_of_a_good_file_ends_on_its_trip_page_done(new_page, demo, tmp_path):
    path = tmp_path / "fresh.parquet"
    path.write_bytes(trip_bytes(trip_id="browser-upload-1", fault_height=None, seed=3))
    w = new_page("a_uploader")
    assert w.page.url.endswith("/upload")  # an uploader key lands on the upload page
    w.page.select_option("#u-inst", str(demo.healthy))
    w.page.set_input_files("#files", str(path))
    link = w.page.wait_for_selector(".upload-item.ok a.trip-link", timeout=30000)
    assert w.page.evaluate("() => document.querySelector('.upload-item progress').value") == 100
    w2 = new_page("a_viewer")  # the viewer who follows the link sees the job finish
    w2.page.goto(demo.url + link.get_attribute("href"))
    w2.page.wait_for_function("document.querySelector('#job-status').innerText.includes('done')", timeout=120000)
    plot_data(w2.page, "plot-friction")
    w.clean()
    w2.clean()


def test_upload_of_a_bad_file_shows_its_problem_beside_it(new_page, demo, tmp_path):
    bad = tmp_path / "no-current.parquet"
    bad.write_bytes(trip_bytes(trip_id="browser-bad", drop=("i_q",)))
    good = tmp_path / "notes.txt"
    good.write_text("not a trip")
    w = new_page("a_admin")
    w.page.goto(f"{demo.url}/upload?installation={demo.healthy}")
    w.page.set_input_files("#files", [str(bad), str(good)])
    w.page.wait_for_selector(".upload-item.failed >> nth=1", timeout=30000)
    items = {i.query_selector(".file-name").inner_text(): i for i in w.page.query_selector_all(".upload-item")}
    problems = items["no-current.parquet"].inner_text()
    assert "i_q" in problems and "rejected (422)" in problems
    assert ".parquet, .csv or .json" in items["notes.txt"].inner_text()
    # the failed uploads are errors the page shows, not console errors of the page's own code
    w.errors = [e for e in w.errors if "status of 422" not in e]
    w.clean()


def test_a_viewer_cannot_acknowledge_an_alarm(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(demo.url + "/alarms")
    assert w.page.query_selector_all("#alarm-table tbody tr")
    assert not w.page.query_selector_all("input[name=alarm]") and not w.page.query_selector_all("button[value=acknowledge]")
    with demo.api("a_admin") as c:
        alarm = c.get("/api/v1/alarms", params={"status": "open"}).json()[0]
    # a forged post from the viewer's own signed-in page, with a valid CSRF token
    csrf = w.page.get_attribute("input[name=csrf]", "value")
    r = w.page.request.post(demo.url + "/alarms/bulk", form={"csrf": csrf, "alarm": str(alarm["id"]),
                                                              "action": "acknowledge"})
    assert r.status == 403 and "admin" in r.text()
    with demo.api("a_admin") as c:
        assert c.get("/api/v1/alarms", params={"status": "open"}).json()[0]["id"] == alarm["id"]


def test_an_admin_acknowledges_in_bulk_and_needs_the_csrf_token(new_page, demo):
    w = new_page("a_admin")
    w.page.goto(demo.url + "/alarms?status=open")
    boxes = [b.get_attribute("value") for b in w.page.query_selector_all("input.pick")]
    assert len(boxes) == 1  # bench-joint's one defect: one alarm, for up and down trips alike
    n_open = sum(len(v.split(",")) for v in boxes)  # each box stands for the bins of its run
    with demo.api("a_admin") as c:
        assert n_open == len(c.get("/api/v1/alarms", params={"status": "open"}).json())
    csrf = w.page.get_attribute("input[name=csrf]", "value")
    first = w.page.get_attribute("input.pick", "value")
    r = w.page.request.post(demo.url + "/alarms/bulk", form={"alarm": first, "action": "acknowledge"})
    assert r.status == 403  # no token
    r = w.page.request.post(demo.url + "/alarms/bulk", form={"csrf": csrf, "alarm": first, "action": "acknowledge"},
                            headers={"Origin": "https://evil.example"})
    assert r.status == 403  # cross-site origin
    w.page.check("#select-all")
    w.page.click("button[value=acknowledge]")
    assert f"{n_open} alarm(s) acknowledged" in w.page.inner_text(".notice")
    with demo.api("a_admin") as c:
        assert len(c.get("/api/v1/alarms", params={"status": "acknowledged"}).json()) == n_open
        assert c.get("/api/v1/alarms", params={"status": "open"}).json() == []
    w.page.goto(demo.url + "/")
    assert "(ack)" in w.page.inner_text("#fleet tbody tr:first-child")
    w.clean()


def test_configuration_errors_are_shown_next_to_their_field(new_page, demo):
    w = new_page("a_admin")
    w.page.goto(f"{demo.url}/installations/{demo.healthy}#configuration")
    w.page.fill("#c-alarms-threshold_n", "-2")
    w.page.click("text=Save configuration")
    err = w.page.inner_text("#e-alarms-threshold_n")
    assert "greater than 0" in err
    w.page.fill("#c-alarms-threshold_n", "4")
    w.page.fill("#c-alarms-k", "7")
    w.page.click("text=Save configuration")
    assert "k (7) must not exceed n" in w.page.inner_text("fieldset:has(legend:text('Alarm rule'))")
    w.page.fill("#c-alarms-k", "2")
    w.page.click("text=Save configuration")
    assert "Configuration saved" in w.page.inner_text("#saved")  # not the learning notice above it
    # the re-rendered forms answered 422 (the browser logs that status); nothing else went wrong
    w.errors = [e for e in w.errors if "status of 422" not in e]
    with demo.api("a_admin") as c:
        rule = c.get(f"/api/v1/installations/{demo.healthy}").json()["alarms"]
        # what the form changed, and nothing else: the rule stays absolute (the form once reset it to
        # the schema's default, a learned baseline, behind the user's back)
        assert (rule["threshold_n"], rule["k"], rule["mode"]) == (4.0, 2, "absolute")
    v = new_page("a_viewer")
    v.page.goto(f"{demo.url}/installations/{demo.healthy}")
    assert v.page.is_disabled("#c-alarms-threshold_n") and not v.page.query_selector("text=Save configuration")
    w.clean()
    v.clean()


@pytest.mark.parametrize("path", ["/installations/{b}", "/installations/{b}/trips/{bt}", "/upload?installation={b}",
                                  "/api/v1/installations/{b}/kpis/export?format=csv",
                                  "/api/v1/installations/{b}/trips/{bt}/raw"])
def test_tenant_a_cannot_reach_tenant_b_by_editing_urls(new_page, demo, path):
    w = new_page("a_admin")
    url = demo.url + path.format(b=demo.b_inst, bt=demo.b_trip)
    r = w.page.goto(url)
    body = w.page.inner_text("body")
    assert "b-lift" not in body and "b-0" not in body
    if "upload" in path:
        assert str(demo.b_inst) not in w.page.inner_html("#u-inst")
    else:
        assert r.status == 404
    # and tenant A's trip under tenant B's installation id is not found either
    r = w.page.goto(f"{demo.url}/installations/{demo.b_inst}/trips/{demo.commissioning}")
    assert r.status == 404 and "not found" in w.page.inner_text(".error-text")


def test_tablet_width_keeps_the_page_usable(new_page, demo):
    w = new_page("a_viewer", width=800, height=1100)
    w.page.goto(f"{demo.url}/installations/{demo.joint}")
    plot_data(w.page, "plot-heatmap")
    # nothing wider than the viewport but the scrollable tables
    assert w.page.evaluate("() => document.documentElement.scrollWidth") <= 800
    w.page.keyboard.press("Tab")
    assert w.page.evaluate("() => document.activeElement.className") == "skip"
    w.clean()


def test_study_page_renders_results_json(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(demo.url + "/study/demo")
    [rmse] = plot_data(w.page, "plot-rmse")
    assert rmse["type"] == "heatmap" and rmse["x"] == ["y5", "y6"] and rmse["y"] == ["x1", "x5np"]
    assert rmse["z"] == [[2.0, 9.0], [None, 1.5]]  # the excluded pair is an empty cell
    [pbh] = plot_data(w.page, "plot-pbh")
    assert pbh["z"][0] == pytest.approx([np.log10(12.0), np.log10(30.0)])
    assert "x5np (abefg) with y6" in w.page.inner_text(".recs")
    assert "yes" in w.page.inner_text("#findings")
    w.clean()


def test_an_admin_starts_a_study_and_watches_it_finish(new_page, demo):
    """A one-pair study on one synthetic trip: the form starts a job, the page shows its progress and
    then the results (read from the study's results.json)."""
    w = new_page("a_admin")
    w.page.goto(demo.url + "/study")
    w.page.fill("#s-name", "bad name!")
    w.page.click("text=Start the study")
    assert "should match pattern" in w.page.inner_text(".field.invalid")  # the API's message at the field
    w.errors = [e for e in w.errors if "status of 422" not in e]
    w.page.fill("#s-name", "browser-tiny")
    w.page.fill("#s-models", "x5np")
    w.page.fill("#s-sensors", "y6")
    w.page.fill("#s-trips", "1")
    w.page.click("text=Start the study")
    assert w.page.url.endswith("/study/browser-tiny")
    if w.page.query_selector("#study-job"):  # still queued or running: the progress is shown
        assert w.page.query_selector("#study-progress") is not None
        assert w.page.get_attribute("#study-job", "data-status") in ("queued", "running")
    w.page.wait_for_selector("#plot-rmse", timeout=180000)  # reloaded with the results when the job is done
    rmse = plot_data(w.page, "plot-rmse")
    assert rmse[0]["x"] == ["y6"] and rmse[0]["y"] == ["x5np"] and 0 < rmse[0]["z"][0][0] < 10  # N
    assert "x5np" in w.page.inner_text(".recs")
    with demo.api("a_viewer") as c:
        jobs = [j for j in c.get("/api/v1/jobs").json()["items"] if j["kind"] == "study"]
        got = c.get(f"/api/v1/studies/{jobs[0]['id']}").json()
    assert got["status"] == "done" and got["progress"] == {"done": 1, "total": 1, "note": got["progress"]["note"]}
    w.page.goto(demo.url + "/study")
    assert "browser-tiny" in w.page.inner_text("#study-jobs") and "1 of 1 pairs" in w.page.inner_text("#study-jobs")
    w.clean()


def test_a_viewer_cannot_start_a_study(new_page, demo):
    w = new_page("a_viewer")
    w.page.goto(demo.url + "/study")
    assert w.page.query_selector("#s-name") is None
    csrf = w.page.get_attribute("form[action='/logout'] input[name=csrf]", "value")
    r = w.page.request.post(demo.url + "/study/start", form={"csrf": csrf, "name": "viewer-study", "models": "x5np",
                                                              "sensors": "y6", "trips": "1"})
    assert r.status == 403 and "admin" in r.text()
    assert w.page.goto(demo.url + "/study/viewer-study").status == 404
    w.errors = [e for e in w.errors if "status of 404" not in e]  # the browser logs the page's 404
    w.clean()


def test_an_admin_adds_an_installation_of_a_posted_lift_type_from_the_fleet_page(new_page, demo):
    """Issue 24: the fleet page's form offers the tenant's lift types and the shipped ones; an installation
    of a 2:1 lift type comes out with the lift type's travel. (Last in this file: it adds to the demo fleet.)"""
    from liftcore.physics import datasheet as ds

    text = (ds.LIFT_TYPES_DIR / "low-rise-mrl.toml").read_text().replace('name = "low-rise-mrl"', 'name = "acme-mrl"')
    with demo.api("a_admin") as c:
        lt = c.post("/api/v1/lift-types", json={"toml": text}).json()
    w = new_page("a_admin")
    w.page.goto(demo.url + "/")
    w.page.click("details summary")
    options = w.page.eval_on_selector_all("#new-kind option", "els => els.map(e => e.value)")
    assert options[0] == f"type:{lt['id']}" and "preset:goods" in options and "preset:high-rise" in options
    w.page.fill("#new-name", "acme-lift-1")
    w.page.select_option("#new-kind", f"type:{lt['id']}")
    w.page.click("form.inline-form button[type=submit]")
    w.page.wait_for_url(re.compile(r"/installations/\d+$"))
    iid = int(w.page.url.rsplit("/", 1)[1])
    with demo.api("a_admin") as c:
        inst = c.get(f"/api/v1/installations/{iid}").json()
        assert inst["lift_type"]["name"] == "acme-mrl" and inst["bins"]["z_max"] == 10.5
    with demo.api("b_admin") as c:  # another tenant's fleet page does not offer it
        assert all(x["name"] != "acme-mrl" for x in c.get("/api/v1/lift-types").json())
    w.clean()


def test_the_plan_lists_the_overdue_joint_and_downloads_csv_and_icalendar(new_page, demo, tmp_path):
    """bench-joint's 1 mm joint is over its 0.5 mm limit: the plan shows the visit (overdue, height,
    rail, mm), and its two downloads, through the session, are a CSV of that defect and an iCalendar
    file that the icalendar library reads."""
    import csv

    import icalendar

    w = new_page("a_viewer")
    w.page.goto(demo.url + "/plan")
    rows = w.page.query_selector_all("#plan-table tbody tr")
    assert len(rows) == 1, w.page.inner_text("main")
    text = rows[0].inner_text()
    assert "bench-joint" in text and "overdue" in text and " mm" in text
    height = float(re.search(r"(\d+\.\d+) m", text).group(1))
    assert abs(height - FAULT_HEIGHT) < 0.15
    assert re.search(r"cabin-(left|right)|undetermined", text)
    with w.page.expect_download() as got:
        w.page.click("text=Download CSV")
    table = list(csv.DictReader(open(got.value.path())))
    assert [r["installation"] for r in table] == ["bench-joint"] and table[0]["overdue"] == "True"
    assert float(table[0]["misalignment_mm"]) > 0.5
    with w.page.expect_download() as got:
        w.page.click("text=Calendar (iCal)")
    (event,) = icalendar.Calendar.from_ical(open(got.value.path(), "rb").read()).walk("VEVENT")
    assert "bench-joint" in str(event["SUMMARY"])
    w.page.select_option("#p-horizon", "7d")
    w.page.click("form.filters button[type=submit]")
    assert "horizon=7d" in w.page.url and len(w.page.query_selector_all("#plan-table tbody tr")) == 1
    w.clean()


def test_the_installation_page_draws_the_defect_growth_and_an_operator_records_a_repair(new_page, demo):
    w = new_page("a_operator")
    w.page.goto(f"{demo.url}/installations/{demo.joint}")
    traces = plot_data(w.page, "plot-growth")
    sizes = [t for t in traces if t["name"].endswith("size per trip")]
    assert sizes and all(0.5 < y < 2.0 for y in sizes[0]["y"])  # the 1 mm joint, per trip
    assert any("growth" in t["name"] for t in traces) and any("limit 0.5 mm" in t["name"] for t in traces)
    w.page.select_option("#m-kind", "realign")
    w.page.fill("#m-height", str(FAULT_HEIGHT))
    w.page.fill("#m-note", "shim under the bracket")
    w.page.click("#record-maintenance button[type=submit]")
    assert "being verified by the next trips" in w.page.inner_text("main .notice")
    row = w.page.inner_text("#actions tbody tr")
    assert "realigned a rail joint" in row and "verifying" in row and "alarm" in row
    w.page.fill("#m-height", "")
    w.page.click("#record-maintenance button[type=submit]")  # realign without a height: refused in words
    assert "height_m" in w.page.inner_text("main")
    w.errors = [e for e in w.errors if "status of 422" not in e]
    w.clean()
