"""Issue 26's cheaper trip: the end-to-end CPU cost of one mid-rise service trip logged at 1 kHz through
``liftmon serve`` (embedded SQLite, in-process workers), this checkout against a reference revision,
side by side in one run, and how far this checkout's KPIs lie from the reference's on the same trips.

The trips: full-travel service trips (20 m, about 23 s, 23,000 rows at 1 kHz) of a drawn mid-rise lift
(``DrawnLift``: no lift matches its model), up and down alternating, loads as passengers bring them
(the weighing device's error included), each upload a distinct trip. Per subject (the reference
revision, checked out in a git worktree and run with this venv; then this checkout), in rounds that
alternate between the two:

* a fresh data directory; ``liftmon serve --workers 1``; a mid-rise installation;
* ``--warmup`` trips uploaded and analysed first (the workers' compile, the lift's first tuning, and
  enough trips, 24 by default, for the baseline to learn the full travel's cells in both directions:
  a lift in service is past its learning, and its analysis sizes only the defects that depart from it);
* then ``--trips`` trips; the cost per trip is the CPU (user + system, from /proc) of the service's
  whole process tree (the API, the worker, the analysis child) from the first upload until the last
  trip is analysed, divided by the trips; and its workers' alone (the worker and its analysis child,
  not the API: the issue's and ``capacity.py``'s unit, what the target is judged on). The service's own idle polling counts; the
  benchmark's requests asking whether it is done are kept to two one-row reads every 0.5 s.

KPIs: each trip's car-height deviation profile (both directions' bins, N) from this checkout against the
reference's on the same trip, as a share of this checkout's learned per-bin spread (the baseline's
``spread`` after the run): the target is below 0.1 on every bin.

    python benchmarks/trip_cost.py --reference HEAD~3 [--trips 30] [--rounds 2]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import bench_service as svc  # noqa: E402
import single_core  # noqa: F401  first: one thread per pool before numpy is imported; the checkout on sys.path

ROOT = Path(__file__).resolve().parents[1]
TARGET_TRIPS_PER_CPU_S = 25.0
KPI_TARGET = 0.1  # of the learned per-bin spread


def trips(n: int, seed: int, rate_hz: float, lift_kind: str = "drawn") -> list[bytes]:
    """``n`` full-travel trips of a mid-rise lift, alternating up and down, as parquet bodies: a drawn
    lift (``drawn``: its twin is the preset's, so some trips carry defects to size) or the preset
    itself (``preset``: the twin is exact, as a well-calibrated lift's nearly is; no trip defects)."""
    import numpy as np

    from liftcore.physics import trip_patterns
    from liftcore.physics.mismatch import DrawnLift
    from liftcore.trip.codecs import write_trip_bytes

    if lift_kind == "preset":
        from liftcore.physics.mismatch import Mismatch
        from liftcore.physics.params import preset

        lift = DrawnLift("mid-rise", seed, preset("mid-rise"), Mismatch(scale=0.0, seed=seed), {}, (),
                         np.random.default_rng(seed))
    else:
        lift = DrawnLift.draw("mid-rise", seed)
    rng = np.random.default_rng(seed)
    stops = trip_patterns.landings(lift.params)
    m = lift.params.motion
    out = []
    for k in range(n):
        plan = trip_patterns.plan_trip(rng, lift.params, stops, {"full": 1.0})
        h0, h1 = (m.lowest, m.highest) if k % 2 == 0 else (m.highest, m.lowest)
        plan = trip_patterns.TripPlan("full", h0, h1, plan.load_fraction, plan.device_error, plan.noise_seed,
                                      floors=len(stops) - 1)
        log = trip_patterns.trip_log(lift, plan, k, rate_hz=rate_hz)
        meta = log.meta.model_copy(update={"trip_id": f"cost-{seed}-{k:04d}",
                                           "start_time": dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
                                           + dt.timedelta(minutes=10 * k)})
        out.append(write_trip_bytes(type(log)(meta, log.columns), "parquet"))
    return out


class Subject:
    """One checkout's ``liftmon serve`` in its own data directory."""

    def __init__(self, name: str, checkout: Path, tmp: Path):
        self.name, self.checkout = name, checkout
        self.data = tmp / name
        self.data.mkdir(parents=True)
        self.env = svc._service_env(self.data, None, None, None, checkout)
        self.key = svc._prepare_subject(checkout, self.env)
        self.port = svc._free_port()
        log = (self.data / "serve.log").open("ab")
        self.proc = subprocess.Popen([svc._python_of(checkout), "-m", "app.cli", "serve", "--port", str(self.port),
                                      "--workers", "1"], cwd=checkout, env=self.env, stdout=log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        from app.client import wait_until_ready

        if not wait_until_ready(self.url, timeout_s=120, alive=lambda: self.proc.poll() is None):
            raise RuntimeError(f"{name}: serve did not start:\n{(self.data / 'serve.log').read_text()[-2000:]}")
        import httpx

        self.http = httpx.Client(base_url=self.url, headers={"X-API-Key": self.key}, timeout=120)
        r = self.http.post("/api/v1/installations", json={"name": "cost", "preset": "mid-rise"})
        r.raise_for_status()
        self.iid = r.json()["id"]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def upload(self, bodies: list[bytes]) -> None:
        for b in bodies:
            r = self.http.post(f"/api/v1/installations/{self.iid}/trips", content=b,
                               headers={"Content-Type": svc.PARQUET})
            if r.status_code != 202:
                raise RuntimeError(f"{self.name}: upload answered {r.status_code}: {r.text[:300]}")

    def wait_done(self, n: int, timeout_s: float = 1800.0) -> None:
        """Until ``n`` jobs are done (any failed one is an error). Polled cheaply (is any job still
        queued or running? one row each), so that the benchmark's own requests cost the service little
        of the CPU it measures; the done count is read once, at the end."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(self.http.get("/api/v1/jobs", params={"status": state, "limit": 1}).json()["items"]
                   for state in ("queued", "running")):
                time.sleep(0.5)
                continue
            failed = self.http.get("/api/v1/jobs", params={"status": "failed", "limit": 1}).json()["items"]
            if failed:
                raise RuntimeError(f"{self.name}: a job failed: {failed[0]}")
            done = self.http.get("/api/v1/jobs", params={"status": "done", "limit": 1000}).json()["items"]
            if len(done) >= n:
                return
            time.sleep(0.5)
        raise RuntimeError(f"{self.name}: {n} jobs not done within {timeout_s:.0f} s")

    def cpu(self) -> tuple[float, float]:
        """CPU seconds of the whole service (the API process and its descendants) and of its workers
        alone (the worker processes and their analysis children: what a worker core is sized by)."""
        total = svc._proc_cpu(self.proc.pid)
        return total, total - svc._own_cpu(self.proc.pid)

    def deviations(self) -> dict[tuple[str, str], list[float | None]]:
        """(trip uid, direction) -> the car-height deviation profile."""
        out: dict[tuple[str, str], list[float | None]] = {}
        cursor = None
        while True:
            page = self.http.get(f"/api/v1/installations/{self.iid}/trips",
                                 params={"limit": 200, **({"cursor": cursor} if cursor else {})}).json()
            for t in page["items"]:
                full = self.http.get(f"/api/v1/installations/{self.iid}/trips/{t['id']}").json()
                for p in full["profiles"]:
                    if p["height_basis"] == "car":
                        out[(full["trip_uid"], p["direction"])] = p["deviation"]
            cursor = page.get("next_cursor")
            if not cursor:
                return out

    def spreads(self) -> dict[str, list[float | None]]:
        base = self.http.get(f"/api/v1/installations/{self.iid}/baseline").json()
        return {d["direction"]: d["spread"] for d in base["directions"]}

    def stop(self) -> None:
        import os
        import signal

        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.http.close()


def measure(name: str, checkout: Path, tmp: Path, warm: list[bytes],
            bodies: list[bytes]) -> tuple[tuple[float, float], Subject]:
    """CPU seconds per trip of ``bodies`` through a fresh ``serve`` of ``checkout`` (left running): the
    whole service's and its workers' (:meth:`Subject.cpu`)."""
    s = Subject(name, checkout, tmp)
    s.upload(warm)
    s.wait_done(len(warm))
    time.sleep(1.0)  # the last job's bookkeeping
    c0 = s.cpu()
    s.upload(bodies)
    s.wait_done(len(warm) + len(bodies))
    c1 = s.cpu()
    return ((c1[0] - c0[0]) / len(bodies), (c1[1] - c0[1]) / len(bodies)), s


def kpi_distance(this: Subject, ref: Subject) -> dict[str, float]:
    """|this - reference| per bin over this checkout's learned spread, over every trip and bin both have."""
    import numpy as np

    mine, theirs, spread = this.deviations(), ref.deviations(), this.spreads()
    ratios = []
    for (uid, d), dev in mine.items():
        other, sp = theirs.get((uid, d)), spread.get(d)
        if other is None or sp is None:
            continue
        a, b, s = (np.array([np.nan if v is None else v for v in x], float) for x in (dev, other, sp))
        ok = np.isfinite(a) & np.isfinite(b) & np.isfinite(s) & (s > 0)
        ratios.extend(np.abs(a[ok] - b[ok]) / s[ok])
    r = np.asarray(ratios)
    if not r.size:
        return {"bins": 0}
    return {"bins": int(r.size), "median": float(np.median(r)), "p99": float(np.quantile(r, 0.99)),
            "max": float(r.max()), "share_below_target": float(np.mean(r < KPI_TARGET))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", help="git revision to measure side by side (default: this checkout only)")
    ap.add_argument("--trips", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--lift", choices=("drawn", "preset"), default="drawn",
                    help="drawn: a lift drawn around the preset (default); preset: the preset itself")
    args = ap.parse_args(argv)
    print(f"simulating {args.warmup + args.trips} full-travel trips of a {args.lift} mid-rise at {args.rate_hz:g} Hz",
          flush=True)
    bodies = trips(args.warmup + args.trips, args.seed, args.rate_hz, args.lift)
    warm, measured = bodies[:args.warmup], bodies[args.warmup:]
    costs: dict[str, list[float]] = {}
    worker_costs: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(prefix="liftmon-cost-") as td, contextlib.ExitStack() as stack:
        tmp = Path(td)
        subjects = [("this", ROOT)]
        if args.reference:
            ref = tmp / "reference"
            subprocess.run(["git", "worktree", "add", "--detach", str(ref), args.reference], cwd=ROOT, check=True,
                           capture_output=True)
            stack.callback(subprocess.run, ["git", "worktree", "remove", "--force", str(ref)], cwd=ROOT,
                           capture_output=True)
            subjects.insert(0, ("reference", ref))
        last: dict[str, Subject] = {}
        for k in range(args.rounds):
            for name, checkout in subjects:
                (cost, worker), s = measure(f"{name}-{k}", checkout, tmp, warm, measured)
                costs.setdefault(name, []).append(cost)
                worker_costs.setdefault(name, []).append(worker)
                print(f"  round {k + 1} {name}: {1e3 * cost:.1f} ms CPU per trip ({1 / cost:.1f} trips per CPU-s), "
                      f"workers {1e3 * worker:.1f} ms ({1 / worker:.1f} trips per worker CPU-s)", flush=True)
                if name in last:
                    last[name].stop()
                last[name] = s
        print(f"\nend-to-end cost per mid-rise 1 kHz full-travel trip through liftmon serve "
              f"(median of {args.rounds} rounds, {args.trips} trips each):")
        for name, c in costs.items():
            med, wmed = statistics.median(c), statistics.median(worker_costs[name])
            print(f"  {name:9s} {1e3 * med:6.1f} ms CPU   {1 / med:5.1f} trips per CPU-second (the whole service); "
                  f"workers {1e3 * wmed:6.1f} ms, {1 / wmed:5.1f} trips per worker CPU-second")
        if "reference" in costs:
            ratio = statistics.median(costs["reference"]) / statistics.median(costs["this"])
            wratio = statistics.median(worker_costs["reference"]) / statistics.median(worker_costs["this"])
            print(f"  this is {ratio:.2f}x cheaper than the reference ({args.reference}), its workers {wratio:.2f}x")
            d = kpi_distance(last["this"], last["reference"])
            print(f"  KPIs, |this - reference| / learned spread over {d['bins']} bins: "
                  + (f"median {d['median']:.3f}, p99 {d['p99']:.3f}, max {d['max']:.3f}, "
                     f"{100 * d['share_below_target']:.1f} % below {KPI_TARGET}" if d["bins"] else "no bins"))
        this_rate = 1 / statistics.median(worker_costs["this"])
        print(f"  target: at least {TARGET_TRIPS_PER_CPU_S:g} trips per worker CPU-second: "
              f"{'met' if this_rate >= TARGET_TRIPS_PER_CPU_S else 'not met'} ({this_rate:.1f})")
        for s in last.values():
            s.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
