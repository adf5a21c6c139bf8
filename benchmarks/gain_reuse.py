"""Issue 26's lead, measured: would a lift's trips share the estimator's gains? The EKF's Riccati
recursion (the covariance and the gains it gives, half the filter's cost and all of the smoother's
records) depends on the trip's load, motion and state, not on its measurements; if two trips of one
route had the same gains, the second could skip it. This runs trip B's filter and smoother with trip
A's gains (the filter's K_k, the RTS smoother's C_k: a fixed-gain pass, ``fixed_gain``), A the trip
before B on the same route (full travel, up), and compares B's car-height deviation profile (the KPI,
after the load level) with B's own full estimate. A sanity line first: B's own gains reproduce B.

    python benchmarks/gain_reuse.py [--seed 43] [--trips 12] [--load-position centred|passengers] [--hold N]

With ``--hold N`` each trip runs with its own gains instead, each held for N samples (what a Riccati
step every N samples would give, at best).

Measured (stop 33, drawn mid-rise seed 43, 11 pairs): the KPIs move by a median 1.2-24 N per bin (max
6.5-104 N), 1.2 N even between loads 11 kg apart, against the issue's tolerance of a tenth of the
learned spread (0.05-0.6 N); the fixed-gain pass costs 6.3 ms against 31 for the EKF and smoother.
With ``--hold 2`` (12 trips): a median 0.008-0.017 N, max 0.034-0.054 N; ``--hold 4``: max 0.09-0.14 N.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import single_core  # noqa: E402,F401,I001  one thread per pool before numpy is imported
import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from liftcore import analysis  # noqa: E402
from liftcore.estimation import ekf  # noqa: E402
from liftcore.estimation.family import build_model  # noqa: E402
from liftcore.estimation.tuning import lift_tuning  # noqa: E402
from liftcore.monitoring import binning  # noqa: E402
from liftcore.physics import trip_patterns  # noqa: E402
from liftcore.physics.mismatch import DrawnLift  # noqa: E402
from liftcore.physics.params import preset  # noqa: E402

P = preset("mid-rise")
M = P.motion
MODEL = build_model("x5np")
MOD = MODEL.module
TUNED = lift_tuning(P, "x5np", "y6", "twin", 1000.0)
EDGES = binning.height_bins(M.lowest, M.highest, binning.bin_width(P))
NX = MOD.NX
N_OUT = len(MOD.OUTPUT_NAMES)
NO_RAILS = (np.zeros((0, 7)), np.zeros((4, 5)))
predict_state, hx_q, ekf_params = MOD.predict_state, MOD.hx_q, MOD.ekf_params


def setup(log, tw) -> dict:
    """What ``ekf.run_ekf`` hands the kernel for this trip (the service's estimator: twin prior, y6)."""
    k = ekf.kernel_arguments(MODEL, "y6", log, P, twin_result=tw, tuning=TUNED.tuning, prior="twin")
    return dict(U=k.U, Z=k.Z, p=k.p, Q=k.Q, R=k.R, P0=k.P0, x0=k.x0, DI=k.DI, DR=k.DR, n=log.n_rows, n_sub=k.n_sub,
                sel=k.rows.rows)


def full(s: dict):
    """The EKF and RTS smoother: (smoothed states, the filter's K_k' per sample, the smoother's C_k)."""
    n, m = s["n"], len(s["sel"])
    X, Pd, NU, NIS = np.empty((n, NX)), np.empty((n, NX)), np.empty((n, m)), np.empty(n)
    XP, G, DL = np.empty((n, NX)), np.empty((n, NX, NX)), np.empty((0, NX * (NX + 1) // 2))
    rec = ekf.bf_records(MOD, n, s["sel"])
    P_end = np.empty((NX, NX))
    MOD.ekf_filter(s["x0"], s["P0"], s["U"], s["Z"], s["sel"], s["Q"], s["R"], 1e-3, s["n_sub"], s["p"], *NO_RAILS,
                   s["DI"], s["DR"], X, Pd, NU, NIS, XP, G, DL, P_end, *rec)
    XS = np.empty((n, NX))
    MOD.rts_smooth(X, XP, G, DL, P_end, XS, np.empty((0, NX)))
    return XS, rec[2], G


@njit(cache=False)
def fixed_gain(x0, U, Z, sel, DI, DR, dt, n_sub, p, FT, MT, KT, G, XS):
    """The filter's mean with the given gains (x = x_p + K nu; no covariance), then the RTS smoother's
    mean with the given C_k, into XS."""
    n, m = U.shape[0], sel.shape[0]
    q = ekf_params(p)
    x, xp, xt = x0.copy(), np.empty(NX), np.empty(NX)
    k1, k2, k3, k4 = np.empty(NX), np.empty(NX), np.empty(NX), np.empty(NX)
    ua, y = np.empty(U.shape[1]), np.empty(N_OUT)
    X, XP = np.empty((n, NX)), np.empty((n, NX))
    X[0] = x
    XP[0] = x
    for k in range(1, n):
        predict_state(x, U, k - 1, dt, n_sub, q, FT, MT, xp, k1, k2, k3, k4, xt, ua)
        for j in range(DI.shape[0]):
            xp[DI[j]] += DR[k, j]
        hx_q(k * dt, xp, U[k], q, FT, MT, y)
        x[:] = xp
        for b in range(m):
            innovation = Z[k, b] - y[sel[b]]
            for i in range(NX):
                x[i] += KT[k, b, i] * innovation
        X[k] = x
        XP[k] = xp
    XS[n - 1] = X[n - 1]
    d = np.empty(NX)
    for k in range(n - 2, -1, -1):
        for i in range(NX):
            d[i] = XS[k + 1, i] - XP[k + 1, i]
        for i in range(NX):
            acc = X[k, i]
            for j in range(NX):
                acc += G[k, i, j] * d[j]
            XS[k, i] = acc
    return XS


def kpi(tw, XS) -> np.ndarray:
    """The trip's car-height deviation profile from smoothed states, as the service's analysis bins it."""
    z, v = XS[:, MODEL.index("z_c")], XS[:, MODEL.index("dz_c")]
    f = XS[:, MODEL.index("f_fric_c")].copy()
    f[1:] = 0.5 * (f[1:] + f[:-1])  # EKFResult.smoothed: an unknown input's mean over the interval
    a = analysis.analyse_friction(z, v, f, tw, EDGES, fit=False, load_sensitivity=analysis.load_sensitivity(tw))
    (prof,) = a.directions.values()
    return np.asarray(prof.deviation, float)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=43)
    ap.add_argument("--trips", type=int, default=12)
    ap.add_argument("--load-position", choices=("centred", "passengers"), default="centred")
    ap.add_argument("--hold", type=int, default=0,
                    help="instead: each trip's own gains, each held for this many samples (a Riccati step "
                         "every N samples)")
    args = ap.parse_args(argv)
    lift = DrawnLift.draw("mid-rise", args.seed)
    rng = np.random.default_rng(args.seed)
    stops = trip_patterns.landings(lift.params)
    logs = []
    for k in range(args.trips):
        plan = trip_patterns.plan_trip(rng, lift.params, stops, {"full": 1.0})
        plan = trip_patterns.TripPlan("full", M.lowest, M.highest, plan.load_fraction, plan.device_error,
                                      plan.noise_seed, floors=len(stops) - 1)
        if args.load_position == "passengers":
            plan = trip_patterns.with_passenger_positions(plan, lift.params, k)
        logs.append(trip_patterns.trip_log(lift, plan, k, rate_hz=1000.0))
    runs = {}

    def run(k):
        if k not in runs:
            tw = ekf.twin_for_log(logs[k], P)
            s = setup(logs[k], tw)
            runs[k] = (tw, s, *full(s))
        return runs[k]

    tw, s, XS, KT, G = run(0)
    own = fixed_gain(s["x0"], s["U"], s["Z"], s["sel"], s["DI"], s["DR"], 1e-3, s["n_sub"], s["p"], *NO_RAILS,
                     KT, G, np.empty_like(XS))
    f = MODEL.index("f_fric_c")
    print(f"sanity: trip 0 with its own gains, max |friction - the EKF's| {np.max(np.abs(own[:, f] - XS[:, f])):.1e} N")
    if args.hold > 1:
        for k in range(len(logs)):
            tw, s, XS, KT, G = run(k)
            # the filter's gains start at sample 1 (sample 0 is the prior: its record is unused), the
            # smoother's at 0; each held from the first sample of its block of N
            steps = np.arange(len(KT))
            k_held = np.maximum((steps - 1) // args.hold * args.hold + 1, 1)
            c_held = steps // args.hold * args.hold
            XR = fixed_gain(s["x0"], s["U"], s["Z"], s["sel"], s["DI"], s["DR"], 1e-3, s["n_sub"], s["p"], *NO_RAILS,
                            KT[k_held].copy(), G[c_held].copy(), np.empty_like(XS))
            if not np.all(np.isfinite(XR)):
                print(f"trip {k}: load {logs[k].meta.load_kg:.0f} kg; gains held {args.hold} samples: diverged")
                continue
            ref, got = kpi(tw, XS), kpi(tw, XR)
            dd = np.abs(got - ref)[np.isfinite(ref)]
            print(f"trip {k}: load {logs[k].meta.load_kg:.0f} kg; gains held {args.hold} samples: KPI moved by a "
                  f"median {np.median(dd):.4f} N, max {dd.max():.4f} N")
        return 0
    for k in range(1, len(logs)):
        _, sa, _, KT_A, G_A = run(k - 1)
        twB, sB, XS_B, _, _ = run(k)
        if sa["n"] != sB["n"]:
            print(f"trip {k}: {sB['n']} samples, trip {k - 1} {sa['n']}: no gains to share")
            continue
        t0 = time.perf_counter()
        XS_R = fixed_gain(sB["x0"], sB["U"], sB["Z"], sB["sel"], sB["DI"], sB["DR"], 1e-3, sB["n_sub"], sB["p"],
                          *NO_RAILS, KT_A, G_A, np.empty_like(XS_B))
        el = time.perf_counter() - t0
        kb, kr = kpi(twB, XS_B), kpi(twB, XS_R)
        dd = np.abs(kb - kr)[np.isfinite(kb)]
        print(f"trip {k}: loads {logs[k - 1].meta.load_kg:.0f} -> {logs[k].meta.load_kg:.0f} kg; KPI moved by a "
              f"median {np.median(dd):.3f} N, p90 {np.quantile(dd, 0.9):.3f}, max {dd.max():.3f} N; "
              f"fixed-gain pass {1e3 * el:.1f} ms", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
