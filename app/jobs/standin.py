"""TEMPORARY STAND-IN for ``liftcore.analysis.analyse_trip`` — delete when that module lands.

It exists only so the service can be built and tested end to end before the twin and the EKF are
wired up. It is selected by :func:`app.jobs.runner.resolve_analysis` *only* when
``liftcore.analysis`` cannot be imported, and it logs a warning each time it is chosen.

What it does instead of the real thing: on a synthetic log it takes the ground truth
``true_f_fric_cabin`` as the "estimated" friction (a perfect EKF) and a running median of it over
~1.6 m of travel as the "twin-predicted" friction (a twin that knows the healthy rail but not the
fault), then builds the same :class:`liftcore.kpi.TripAnalysis` the real analysis returns. A local
fault therefore still shows as a local peak of the deviation at its height. Logs without ground
truth are refused with a clear error: there is no estimate to make without the EKF.
"""

from __future__ import annotations

import numpy as np

from liftcore import kpi

NAME = "app.jobs.standin:analyse_trip (TEMPORARY stand-in: liftcore.analysis is missing)"


class StandInUnavailable(RuntimeError):
    pass


def _running_median(x: np.ndarray, half: int) -> np.ndarray:
    if half <= 0 or x.size == 0:
        return x.copy()
    padded = np.pad(x, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    # Sub-sample the window for speed; the median of a strided window is as robust to a bump.
    step = max(1, (2 * half + 1) // 201)
    return np.median(windows[:, ::step], axis=1)


def analyse_trip(log, installation_config: dict) -> kpi.TripAnalysis:
    if not log.has("true_f_fric_cabin"):
        raise StandInUnavailable(
            "the temporary stand-in analysis needs the ground-truth channel 'true_f_fric_cabin' "
            "(synthetic logs); real trips need liftcore.analysis (the twin + EKF), which is not installed")
    if log.has("z_cabin"):
        z = np.asarray(log["z_cabin"])
    elif log.has("true_z_cabin"):
        z = np.asarray(log["true_z_cabin"])
    else:
        raise StandInUnavailable("the stand-in needs a cabin height: 'z_cabin' or 'true_z_cabin'")
    t = np.asarray(log["t"])
    v = np.asarray(log["true_v_cabin"]) if log.has("true_v_cabin") else np.gradient(z, t)
    f = np.asarray(log["true_f_fric_cabin"])
    speed = float(np.max(np.abs(v))) if v.size else 0.0
    rate = float(log.meta.rate_hz)
    half = int(0.5 * (1.6 / speed) * rate) if speed > 0 else 0
    twin = _running_median(f, min(half, f.size // 2))
    edges = np.asarray(installation_config["bin_edges"], dtype=float)
    return kpi.analyse_profiles(z, v, f, twin, edges, meta={"analysis": NAME, "stand_in": True})
