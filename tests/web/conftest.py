"""Browser tests of the dashboard: Python playwright driving Debian's Chromium against a live service
(uvicorn + an in-process worker running the real analysis) seeded through the HTTP API.

Without /usr/bin/chromium (or $LIFTMON_CHROMIUM) the browser tests are skipped with a message,
except under CI=true, where they fail: CI installs chromium (`apt-get install -y chromium`).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest

from tests.app.conftest import (  # noqa: F401
    app,
    backend,
    client,
    db_url,
    installation,
    keys,
    pg_template,
    sessions,
    settings,
    sqlite_template,
)
from tests.app.factories import CTYPE, START, trip_bytes

from .server import LiveService

CHROMIUM = os.environ.get("LIFTMON_CHROMIUM", "/usr/bin/chromium")
IN_CI = os.environ.get("CI", "").lower() == "true"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _need_chromium():
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        msg = (f"Chromium not found at {CHROMIUM}: the browser tests need Debian's chromium "
               "(apt-get install -y chromium)")
        if IN_CI:
            pytest.fail(msg + " (CI=true: required)")
        pytest.skip(msg)
    try:
        import playwright  # noqa: F401
    except ImportError:
        msg = "python package playwright is not installed (pip install playwright)"
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)


class Demo:
    """What the seeded service holds, for the tests to look up."""

    def __init__(self, svc: LiveService):
        self.svc = svc
        self.url = svc.url
        self.keys = {"a_admin": svc.key("A", "admin"), "a_viewer": svc.key("A", "viewer"), "a_operator": svc.key("A", "operator"),
                     "a_uploader": svc.key("A", "uploader"), "b_admin": svc.key("B", "admin")}

    def api(self, who: str) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"X-API-Key": self.keys[who]}, timeout=60)

    def upload(self, who: str, inst: int, **kw) -> dict:
        with self.api(who) as c:
            r = c.post(f"/api/v1/installations/{inst}/trips", content=trip_bytes(**kw),
                       headers={"Content-Type": CTYPE["parquet"]})
        assert r.status_code == 202, r.text
        return r.json()


FAULT_HEIGHT = 1.25


@pytest.fixture(scope="session")
def demo(tmp_path_factory):
    """Tenant A: 'bench-joint' (a 1 mm joint misalignment at 1.25 m: 4 service trips, alarms raised,
    and a commissioning trip), 'bench-healthy' (2 trips); tenant B: one installation with a trip."""
    svc = LiveService(tmp_path_factory.mktemp("web") / "data").start()
    d = Demo(svc)
    with d.api("a_admin") as c:
        rule = {"mode": "absolute", "threshold_n": 3.0, "k": 2, "n": 3}  # 4 trips: too few to learn a baseline
        # a 0.5 mm maintenance limit: its 1 mm joint is overdue, so the plan page has a visit to show
        d.joint = c.post("/api/v1/installations", json={"name": "bench-joint", "alarms": {
            **rule, "maintenance_limit_mm": 0.5}}).json()["id"]
        d.healthy = c.post("/api/v1/installations", json={"name": "bench-healthy", "alarms": rule}).json()["id"]
    with d.api("b_admin") as c:
        d.b_inst = c.post("/api/v1/installations", json={"name": "b-lift"}).json()["id"]
    for k in range(4):
        d.upload("a_admin", d.joint, trip_id=f"joint-{k}", up=k % 2 == 0, fault_height=FAULT_HEIGHT,
                 start=START + dt.timedelta(hours=k), seed=k)
    d.commissioning = d.upload("a_admin", d.joint, trip_id="joint-comm", up=True, fault_height=FAULT_HEIGHT,
                               mode="commissioning", start=START + dt.timedelta(hours=5), seed=9)["trip_id"]
    for k in range(2):
        d.upload("a_admin", d.healthy, trip_id=f"healthy-{k}", up=k % 2 == 0, fault_height=None,
                 start=START + dt.timedelta(hours=k), seed=k)
    d.b_trip = d.upload("b_admin", d.b_inst, trip_id="b-0", fault_height=None)["trip_id"]
    svc.wait_jobs()
    studies = svc.settings.data_dir / "studies" / "demo"
    studies.mkdir(parents=True)
    (studies / "results.json").write_text(json.dumps(STUDY_RESULTS))
    yield d
    svc.stop()


#: a two-model, two-sensor-set results.json with the fields liftcore.study.selection writes
STUDY_RESULTS = {
    "preset": "test-bench", "condition": {"label": "test-bench, exact parameters"}, "q0_basis": "magnitude",
    "models": ["x1", "x5np"], "sensors": ["y5", "y6"], "trips": ["up 0.4-2.1 m", "down 2.1-0.4 m"],
    "pairs": [
        {"model": "x1", "sensors": "y5", "verdict": "observable", "rmse": {"f_fric_c": 2.0},
         "rmse_relative": {"f_fric_c": 2.0}, "pbh_cond": 12.0, "covariance_growth": {"f_fric_c": 1.1}},
        {"model": "x1", "sensors": "y6", "verdict": "observable", "rmse": {"f_fric_c": 9.0},
         "rmse_relative": {"f_fric_c": 9.0}, "pbh_cond": 30.0, "covariance_growth": {"f_fric_c": 1.2}},
        {"model": "x5np", "sensors": "y5", "verdict": "excluded", "reason": "no tension sensor model"},
        {"model": "x5np", "sensors": "y6", "verdict": "observable", "rmse": {"f_fric_c": 1.5},
         "rmse_relative": {"f_fric_c": 1.5}, "pbh_cond": 8.0, "covariance_growth": {"f_fric_c": 1.0}},
    ],
    "recommendation": [{"model": "x5np", "groups": "abefg", "sensors": "y6", "reasons": ["lowest RMSE 1.5 N"]}],
    "findings": [{"id": 1, "paper": "A is inaccurate, B accurate", "reproduced": "yes", "statement": "x1: 9.0 / 2.0 N"}],
    "notes": [], "seconds": 3.0,
}


@pytest.fixture(scope="session")
def browser():
    _need_chromium()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                              args=ARGS, headless=True)
        yield b
        b.close()


class Watched:
    """A browser page that records console errors, page errors and requests to other hosts."""

    def __init__(self, page, base: str):
        self.page = page
        self.host = urlparse(base).netloc
        self.errors: list[str] = []
        self.foreign: list[str] = []
        page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on("request", self._request)

    def _request(self, req):
        u = urlparse(req.url)
        if u.scheme in ("data", "blob", "about"):
            return
        if u.netloc != self.host:
            self.foreign.append(req.url)

    def clean(self) -> None:
        assert not self.foreign, f"requests to other hosts: {self.foreign}"
        assert not self.errors, self.errors


def sign_in(page, base: str, key: str, next_path: str = "/") -> None:
    page.goto(f"{base}/login?next={next_path}")
    page.fill("#key", key)
    page.click("button[type=submit]")
    page.wait_for_load_state("networkidle")


@pytest.fixture
def new_page(browser, demo):
    contexts = []

    def make(who: str | None = "a_admin", width: int = 1366, height: int = 900) -> Watched:
        ctx = browser.new_context(viewport={"width": width, "height": height}, timezone_id="Europe/Berlin")
        contexts.append(ctx)
        w = Watched(ctx.new_page(), demo.url)
        if who:
            sign_in(w.page, demo.url, demo.keys[who])
        return w

    yield make
    for c in contexts:
        c.close()
