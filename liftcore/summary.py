"""What the domain commands report: the summary of a simulated trip and of an EKF run over a trip log
(RMSE against the log's ``true_*`` columns, the KPI of the estimated-minus-twin friction), and the
``est_*`` columns an estimate writes. The CLI prints these; tests and notebooks call them directly."""

from __future__ import annotations

import numpy as np


def _cruise(result, fraction: float = 0.9) -> np.ndarray:
    v = np.abs(result.outputs["v_cabin"])
    return v > fraction * v.max() if v.max() > 0 else np.zeros(v.size, bool)


def trip_summary(result, healthy=None) -> dict:
    """Duration, peak speed, friction ranges and where the cabin friction changes most.

    With ``healthy`` (the same trip on fault-free rails) the change is measured against it; else
    against the median friction at cruise speed.
    """
    o = result.outputs
    fric = o["f_fric_cabin"]
    moving = np.abs(o["v_cabin"]) > 0.2 * np.abs(o["v_cabin"]).max()
    if healthy is not None:
        change = fric - healthy.outputs["f_fric_cabin"]
        reference = "fault-free twin"
    else:
        cruise = _cruise(result)
        change = fric - (np.median(fric[cruise]) if cruise.any() else 0.0)
        reference = "median at cruise speed"
    k = int(np.argmax(np.abs(change) * moving))
    return {
        "preset": result.params.name,
        "duration_s": float(result.t[-1]),
        "samples": int(result.t.size),
        "rate_hz": result.rate_hz,
        "internal_rate_hz": result.internal_rate_hz,
        "from_height_m": float(o["z_cabin"][0]),
        "to_height_m": float(o["z_cabin"][-1]),
        "peak_speed_m_s": float(np.abs(o["v_cabin"]).max()),
        "cabin_friction_range_n": [float(fric[moving].min()), float(fric[moving].max())],
        "cw_friction_range_n": [float(o["f_fric_cw"][moving].min()), float(o["f_fric_cw"][moving].max())],
        "rope_tension_cabin_range_n": [float(o["f_rope_cabin"].min()), float(o["f_rope_cabin"].max())],
        "largest_friction_change_n": float(change[k]),
        "largest_friction_change_height_m": float(o["z_cabin"][k]),
        "friction_change_reference": reference,
    }


def format_trip_summary(s: dict, out_path: str) -> str:
    """The one-screen text of :func:`trip_summary`."""
    lines = [
        f"trip on {s['preset']}: {s['from_height_m']:.3f} m -> {s['to_height_m']:.3f} m, written to {out_path}",
        f"  duration            {s['duration_s']:.3f} s ({s['samples']} samples at {s['rate_hz']:g} Hz, "
        f"internal {s['internal_rate_hz']:g} Hz)",
        f"  peak speed          {s['peak_speed_m_s']:.3f} m/s",
        f"  cabin friction      {s['cabin_friction_range_n'][0]:.2f} .. {s['cabin_friction_range_n'][1]:.2f} N (while moving)",
        f"  cw friction         {s['cw_friction_range_n'][0]:.2f} .. {s['cw_friction_range_n'][1]:.2f} N (while moving)",
        f"  cabin rope tension  {s['rope_tension_cabin_range_n'][0]:.1f} .. {s['rope_tension_cabin_range_n'][1]:.1f} N",
        f"  largest friction change {s['largest_friction_change_n']:+.2f} N at height "
        f"{s['largest_friction_change_height_m']:.3f} m (vs {s['friction_change_reference']})",
    ]
    return "\n".join(lines)


#: est_* columns written by ``liftmon estimate``: column -> (source, name); source "state" or "output".
ESTIMATE_COLUMNS = {
    "est_f_fric_cabin": ("state", "f_fric_c"),
    "est_f_fric_cw": ("state", "f_fric_cw"),
    "est_torque": ("state", "tau"),
    "est_z_cabin": ("state", "z_c"),
    "est_v_cabin": ("state", "dz_c"),
    "est_z_cw": ("state", "z_cw"),
}
#: est_* column -> the true_* column it is compared with
TRUTH_OF = {
    "est_f_fric_cabin": "true_f_fric_cabin", "est_f_fric_cw": "true_f_fric_cw",
    "est_z_cabin": "true_z_cabin", "est_v_cabin": "true_v_cabin", "est_z_cw": "true_z_cw",
}


def estimate_columns(res, twin_result) -> dict[str, np.ndarray]:
    """The est_* columns of an EKF run (and the twin's prediction of the cabin friction): the
    smoothed estimates when the run has a smoother (what the trip analysis uses), the filter's as
    est_filtered_*."""
    cols: dict[str, np.ndarray] = {}
    smoothed = res.smoothed_states is not None
    for col, (_, state) in ESTIMATE_COLUMNS.items():
        if state in res.model.state_names:
            cols[col] = res.smoothed(state) if smoothed else res.estimate(state)
            var = res.smoothed_variance(state) if res.smoothed_variances is not None else res.variance(state)
            cols[col.replace("est_", "est_std_", 1)] = np.sqrt(np.maximum(var, 0.0))
            if smoothed:
                cols[col.replace("est_", "est_filtered_", 1)] = res.estimate(state)
    if "est_f_fric_cw" not in cols and "f_fric_cw" in res.inputs:
        cols["est_f_fric_cw"] = res.inputs["f_fric_cw"]  # the virtual input the filter used
    if twin_result is not None:
        cols["est_twin_f_fric_cabin"] = twin_result.outputs["f_fric_cabin"]
        cols["est_twin_f_fric_cw"] = twin_result.outputs["f_fric_cw"]
    return cols


def estimate_summary(log, res, cols: dict[str, np.ndarray], runtime_s: float) -> dict:
    v = cols.get("est_v_cabin")
    moving = np.abs(v) > 0.05 * np.abs(v).max() if v is not None else np.ones(log.n_rows, bool)
    summary: dict = {
        "trip_id": log.meta.trip_id,
        "model": res.model.name,
        "groups": "".join(sorted(res.model.groups)),
        "states": list(res.model.state_names),
        "sensors": res.sensor_set,
        "channels": list(res.channels),
        "samples": log.n_rows,
        "rate_hz": log.meta.rate_hz,
        "ekf_seconds": runtime_s,
        "us_per_step": 1e6 * runtime_s / max(1, log.n_rows - 1),
        "nis_mean": float(np.mean(res.nis[1:])) if log.n_rows > 1 else None,
        "rmse": {},
    }
    for est, true in TRUTH_OF.items():
        if est in cols and log.has(true):
            err = cols[est][moving] - np.asarray(log[true])[moving]
            truth = np.asarray(log[true])[moving]
            summary["rmse"][est.removeprefix("est_")] = {
                "rmse": float(np.sqrt(np.mean(err ** 2))),
                "relative_to_peak_to_peak": float(np.sqrt(np.mean(err ** 2)) / max(np.ptp(truth), 1e-12)),
            }
    filtered = cols.get("est_filtered_f_fric_cabin")
    if filtered is not None and log.has("true_f_fric_cabin"):
        from liftcore.estimation.ekf import best_shift
        truth = np.asarray(log["true_f_fric_cabin"])
        ptp = max(np.ptp(truth[moving]), 1e-12)
        summary["rmse"]["filtered_f_fric_cabin"] = {
            "rmse": float(np.sqrt(np.mean((filtered - truth)[moving] ** 2))),
            "relative_to_peak_to_peak": float(np.sqrt(np.mean((filtered - truth)[moving] ** 2)) / ptp)}
        rate = log.meta.rate_hz
        summary["lag_samples"] = {"smoothed": best_shift(cols["est_f_fric_cabin"], truth, moving),
                                  "filtered": best_shift(filtered, truth, moving, int(2 * rate))}
    if "est_twin_f_fric_cabin" in cols and "est_f_fric_cabin" in cols and "est_z_cabin" in cols:
        dev = (cols["est_f_fric_cabin"] - cols["est_twin_f_fric_cabin"]) * moving
        k = int(np.argmax(np.abs(dev)))
        summary["kpi"] = {
            "rms_deviation_n": float(np.sqrt(np.mean(dev[moving] ** 2))),
            "max_deviation_n": float(dev[k]),
            "max_deviation_height_m": float(cols["est_z_cabin"][k]),
        }
    return summary
