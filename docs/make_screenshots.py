"""Screenshots of every dashboard page for a demo fleet: ``python docs/make_screenshots.py``.

Starts the service (SQLite, in-process worker, the real analysis) in a temporary directory, seeds a
demo fleet through the HTTP API (simulated trips of the test bench: healthy lifts, misaligned rail
joints, one joint that worsens over the trips; one lift still learning its baseline), calibrates the
worsening lift's twin from its two commissioning round trips (a calibration job, activated if its verdict
allows), starts a small selection study as a study job (as an
admin does on the study page), and photographs each page with Debian's Chromium (playwright) into
docs/screenshots/*.png (palette PNGs, small), the study once while it runs and once done.

Options: ``--study DIR`` shows an existing study directory (its results.json) instead of running the
small one; ``--out DIR`` writes the PNGs elsewhere. Needs /usr/bin/chromium (apt-get install chromium).
"""

from __future__ import annotations

import argparse
import datetime as dt
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

from liftcore.physics import params, rails, sensors, twin  # noqa: E402
from liftcore.physics.commissioning_trips import simulate_commissioning  # noqa: E402
from liftcore.trip.codecs import write_trip, write_trip_bytes  # noqa: E402
from liftcore.trip.triplog import TripLog  # noqa: E402
from tests.web.conftest import ARGS, CHROMIUM  # noqa: E402
from tests.web.server import LiveService  # noqa: E402

FLEET = [  # name, fault spec per trip k of n (None: healthy), trips
    ("tower-a-lift-1", lambda k, n: None, 12),
    ("tower-a-lift-2", lambda k, n: "joint:1.25:1.0", 12),
    ("tower-b-lift-1", lambda k, n: f"joint:0.625:{0.1 + 1.6 * k / (n - 1):.2f}", 24),  # a joint working loose
    ("tower-b-lift-2", lambda k, n: None, 12),
    ("depot-lift", lambda k, n: "joint:1.875:0.6", 12),
    ("annex-lift", lambda k, n: None, 6),
]


def seed(svc: LiveService, key: str, start: dt.datetime) -> dict[str, int]:
    p = params.preset("test-bench")
    lo, hi = p.motion.lowest + 0.05, p.motion.highest - 0.05
    ids = {}
    with httpx.Client(base_url=svc.url, headers={"X-API-Key": key}, timeout=120) as c, \
            tempfile.TemporaryDirectory() as tmp:
        for name, fault, n in FLEET:
            # annex-lift keeps the default alarm mode (against its learned baseline): with 6 trips it is
            # still learning it (the fleet's learning badge, the installation page's notice)
            alarm_mode = {} if name == LEARNING else {"mode": "absolute"}
            # the joint working loose is due in a few days at a 2.5 mm limit (the plan's upcoming visit)
            limit = {"maintenance_limit_mm": 2.5} if name == CALIBRATED else {}
            r = c.post("/api/v1/installations", json={"name": name, "preset": "test-bench", "alarms": {
                **alarm_mode, "threshold_n": 5.0, "k": 2, "n": 3, **limit}})
            r.raise_for_status()
            ids[name] = r.json()["id"]
            if name == CALIBRATED:
                for k, load in enumerate((0.0, p.motion.rated_load)):
                    log = simulate_commissioning(p, rails.RailSet.for_lift(p), load, trip_id=f"{name}-c{k}",
                                                             seed=50 + k, installation=name)
                    log = TripLog(log.meta.model_copy(update={"start_time": start - dt.timedelta(hours=24 - k)}),
                                     log.columns)
                    c.post(f"/api/v1/installations/{ids[name]}/trips", content=write_trip_bytes(log, "parquet"),
                           headers={"Content-Type": "application/vnd.apache.parquet"}).raise_for_status()
            for k in range(n):
                spec = fault(k, n)
                faults = [rails.parse_fault(spec)] if spec else []
                h0, h1 = (lo, hi) if k % 2 == 0 else (hi, lo)
                res = twin.simulate_trip(p, h0, h1, load_kg=10.0 * (k % 4), faults=faults, rate_hz=500.0)
                mode = "commissioning" if (name == "tower-a-lift-2" and k == n - 2) else "service"
                tl = sensors.trip_log(res, trip_id=f"{name}-{k:04d}", mode=mode, faults=faults, seed=k,
                                      start_time=start + dt.timedelta(hours=6 * k), installation=name)
                path = Path(tmp) / "trip.parquet"
                write_trip(tl, path)
                r = c.post(f"/api/v1/installations/{ids[name]}/trips", content=path.read_bytes(),
                           headers={"Content-Type": "application/vnd.apache.parquet"})
                r.raise_for_status()
                print(f"{name}: trip {k + 1}/{n}", end="\r", flush=True)
        print()
    return ids


LEARNING = "annex-lift"
CALIBRATED = "tower-b-lift-1"  # commissioned with two round trips (empty, rated load) a day before service


def calibrate(svc: LiveService, key: str, iid: int) -> None:
    """A calibration job from the installation's commissioning trips, as an admin starts one, and its
    twin version activated if the verdict allows it (the installation page's twin events)."""
    with httpx.Client(base_url=svc.url, headers={"X-API-Key": key}, timeout=120) as c:
        trips = [t["id"] for t in c.get(f"/api/v1/installations/{iid}/trips", params={"limit": 100}).json()["items"]
                 if t["mode"] == "commissioning"]
        r = c.post(f"/api/v1/installations/{iid}/calibrations", json={"trip_ids": trips})
        r.raise_for_status()
        svc.wait_jobs(600)
        cal = c.get(f"/api/v1/installations/{iid}/calibrations/{r.json()['id']}").json()
        tv = cal["twin_version"]
        if tv is None:
            raise RuntimeError(f"the calibration job did not make a twin version: {cal['job']}")
        if tv["activatable"]:
            c.post(f"/api/v1/installations/{iid}/twins/{tv['version']}/activate").raise_for_status()
        print(f"calibrated {CALIBRATED} from trips {trips}: twin version {tv['version']}",
              "activated" if tv["activatable"] else f"refused ({'; '.join(tv['refusal'])})")


SMALL_STUDY = {"name": "test-bench", "preset": "test-bench", "models": ["x1", "x2", "x3", "x5", "x5np", "x12"],
               "sensors": ["y5", "y6", "y13", "y16", "y18"], "trips": 4}


def start_small_study(url: str, key: str) -> int:
    """The study job an admin starts on the study page (POST /api/v1/studies); its job id."""
    r = httpx.post(url + "/api/v1/studies", json=SMALL_STUDY, headers={"X-API-Key": key}, timeout=30)
    r.raise_for_status()
    print("started a small selection study:", SMALL_STUDY)
    return r.json()["job_id"]


def study_progress(url: str, key: str, job_id: int) -> dict:
    r = httpx.get(f"{url}/api/v1/studies/{job_id}", headers={"X-API-Key": key}, timeout=30)
    r.raise_for_status()
    return r.json()


def shrink(path: Path) -> None:
    """Palette PNG (256 colours): a page screenshot drops to a fraction of its size, text stays crisp.
    A palette that moves some pixel's colour far (median cut merged the purple calibration line of
    the KPI history into the axes' grey) is not used: the better of median cut and octree, else RGB."""
    import numpy as np
    from PIL import Image

    img = Image.open(path).convert("RGB")
    rgb = np.asarray(img, dtype=np.int16)
    best, err = None, None
    for method in (Image.Quantize.MEDIANCUT, Image.Quantize.FASTOCTREE):
        q = img.quantize(colors=256, method=method, dither=Image.Dither.NONE)
        e = int(np.abs(np.asarray(q.convert("RGB"), dtype=np.int16) - rgb).max(axis=2).max())
        if err is None or e < err:
            best, err = q, e
    (best if err <= 40 else img).save(path, optimize=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    ap.add_argument("--study", type=Path, help="an existing study directory (with results.json) to show")
    args = ap.parse_args()
    if not Path(CHROMIUM).exists():
        print(f"needs Chromium at {CHROMIUM} (apt-get install -y chromium)", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        svc = LiveService(Path(tmp) / "data").start()
        try:
            admin = svc.key("demo", "admin")
            empty_admin = svc.key("new-customer", "admin")
            start = (dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=7)).replace(minute=0, second=0, microsecond=0)
            ids = seed(svc, admin, start)
            calibrate(svc, admin, ids[CALIBRATED])
            study_job = None
            if args.study:
                dest = svc.settings.data_dir / "studies" / "test-bench"
                dest.mkdir(parents=True)
                shutil.copy(args.study / "results.json", dest / "results.json")
            else:
                study_job = start_small_study(svc.url, admin)
            with httpx.Client(base_url=svc.url, headers={"X-API-Key": admin}) as c:
                comm = [t for t in c.get(f"/api/v1/installations/{ids['tower-a-lift-2']}/trips",
                                         params={"limit": 100}).json()["items"] if t["mode"] == "commissioning"][0]
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
                shots(browser, svc, admin, empty_admin, ids, comm["id"], study_job, args.out)
                browser.close()
        finally:
            svc.stop()
    for png in sorted(args.out.glob("*.png")):
        print(f"{png}: {png.stat().st_size // 1024} kB")
    return 0


def _sign_in(page, url: str, key: str) -> None:
    page.goto(url + "/login")
    page.fill("#key", key)
    page.click("button[type=submit]")
    page.wait_for_load_state("networkidle")


def _shot(page, out: Path, name: str, full: bool = True) -> None:
    page.wait_for_load_state("networkidle")
    page.wait_for_timeout(400)  # plotly's transitions
    path = out / f"{name}.png"
    page.screenshot(path=str(path), full_page=full)
    shrink(path)


def shots(browser, svc: LiveService, admin: str, empty_admin: str, ids: dict[str, int], comm_trip: int,
          study_job: int | None, out: Path) -> None:
    url = svc.url
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, timezone_id="Europe/Berlin")
    page = ctx.new_page()
    _sign_in(page, url, admin)
    if study_job is not None:  # the study job runs after the trips' jobs: photograph it part-way
        t0 = time.monotonic()
        while (study_progress(url, admin, study_job).get("progress") or {}).get("done", 0) < 6:
            if time.monotonic() - t0 > 1800:
                raise TimeoutError("the study job did not progress")
            time.sleep(0.25)
        page.goto(url + "/study/test-bench")
        if page.query_selector("#study-job") is None:  # pairs can be quick when their tunings are cached
            print("warning: the study finished before its progress page was photographed; study-progress.png not updated")
        else:
            page.wait_for_timeout(300)
            path = out / "study-progress.png"
            page.screenshot(path=str(path))
            shrink(path)
    svc.wait_jobs(1800)
    ctx.clear_cookies()
    page.goto(url + "/login")
    _shot(page, out, "login", full=False)
    _sign_in(page, url, admin)
    _shot(page, out, "fleet")
    page.goto(f"{url}/installations/{ids['tower-b-lift-1']}")
    _shot(page, out, "installation")
    page.goto(f"{url}/installations/{ids['tower-a-lift-2']}/trips/{comm_trip}")
    _shot(page, out, "trip")
    page.goto(url + "/alarms")
    _shot(page, out, "alarms")
    page.goto(url + "/plan")
    _shot(page, out, "plan")
    page.goto(f"{url}/upload?installation={ids['annex-lift']}")
    with tempfile.TemporaryDirectory() as tmp:
        good, bad = Path(tmp) / "annex-lift-0100.parquet", Path(tmp) / "gateway-export.csv"
        p = params.preset("test-bench")
        res = twin.simulate_trip(p, 0.45, 2.05, rate_hz=500.0)
        write_trip(sensors.trip_log(res, trip_id="annex-lift-0100", mode="service", seed=100), good)
        tl = sensors.trip_log(res, trip_id="annex-lift-0101", mode="service", seed=101)
        write_trip(TripLog(tl.meta, {k: v for k, v in tl.columns.items() if k != "i_q"}), bad)
        page.set_input_files("#files", [str(good), str(bad)])
        page.wait_for_selector(".upload-item.failed", timeout=60000)
        page.wait_for_selector(".upload-item.ok", timeout=60000)
    _shot(page, out, "upload", full=False)
    page.goto(url + "/study/test-bench")
    _shot(page, out, "study")
    tablet = browser.new_context(viewport={"width": 820, "height": 1180}, timezone_id="Europe/Berlin")
    tp = tablet.new_page()
    _sign_in(tp, url, admin)
    tp.goto(f"{url}/installations/{ids['tower-a-lift-2']}")
    _shot(tp, out, "installation-tablet", full=False)
    empty = browser.new_context(viewport={"width": 1280, "height": 800})
    ep = empty.new_page()
    _sign_in(ep, url, empty_admin)
    _shot(ep, out, "fleet-empty", full=False)
    for c in (ctx, tablet, empty):
        c.close()


if __name__ == "__main__":
    raise SystemExit(main())
