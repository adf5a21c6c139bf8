"""A commissioning trip made ready for the fits: the prior twin's run, the per-segment regressors
from its own shoe forces (indicator mu tables), the sliding samples, averaged into blocks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence, cast

import numpy as np

from liftcore.calibration.commissioning import check_commissioning
from liftcore.calibration.twin_file import Twin
from liftcore.physics import twin as _twin
from liftcore.physics.params import G, LiftParams
from liftcore.physics.rails import RailSet
from liftcore.trip.triplog import TripLog

MIN_SLIDING_S = 1.0  # per direction
#: sliding samples: |v| above this fraction of the rated speed (the tanh of the twin's Coulomb
#: friction is saturated there, and the car is sliding, not sticking)
V_MIN_FRACTION = 0.1
FIT_RATE_HZ = 200.0  # samples are averaged into blocks at this rate before fitting


# --- per-trip preparation -----------------------------------------------------------------------------

def _indicator_tables(MT: np.ndarray, rails: Sequence[int]) -> list[tuple[int, int, np.ndarray]]:
    out = []
    for k in rails:
        n = int(MT[k, 2])
        for j in range(n):
            t = MT.copy()
            t[:, 4:] = 0.0
            t[k, 4 + j] = 1.0
            out.append((k, j, t))
    return out


@dataclass
class TripData:
    trip_id: str
    load: float
    # block means over sliding samples
    tension: np.ndarray
    accel: np.ndarray  # cabin acceleration, bias removed
    current: np.ndarray
    alpha: np.ndarray
    omega: np.ndarray
    v: np.ndarray
    z: np.ndarray
    phi_c: np.ndarray  # (n, 2 * n_seg_c): cabin-left segments, then cabin-right
    phi_cw: np.ndarray  # (n, 2 * n_seg_cw)
    fnc_c: np.ndarray
    fnc_cw: np.ndarray
    torque_model_error: np.ndarray  # the twin's own torque balance residual (see prepare_trip)
    cover_c: np.ndarray  # sliding distance of shoes per (rail, segment), m (sum over shoes / 2)
    cover_cw: np.ndarray
    hold_current: float
    hold_samples: int
    travel: float  # sliding distance, m
    directions: str
    # the machine's dq voltage equations: block means over sliding and standstill samples
    volt_rows_q: np.ndarray | None = None  # columns i_q, p*omega, di_q/dt, p*omega*i_d, v_q
    volt_rows_d: np.ndarray | None = None  # columns i_d, p*omega*i_q, di_d/dt, v_d


def _block_mean(x: np.ndarray, block: int) -> np.ndarray:
    n = (x.shape[0] // block) * block
    return x[:n].reshape(n // block, block, *x.shape[1:]).mean(axis=1)


def prepare_trip(log: TripLog, twin: Twin, params: LiftParams, rails: RailSet) -> TripData:
    check_commissioning(log)
    from liftcore.estimation.ekf import start_height

    rate = log.meta.rate_hz
    assert log.meta.load_kg is not None  # check_commissioning has checked it
    load = float(log.meta.load_kg)
    # a pair of numbers by the metadata's convention
    offset = tuple(cast(Sequence[float], log.meta.extra.get("load_offset") or (0.0, 0.0)))
    res = _twin.run(params, np.asarray(log["w_ref"], float), rate, start_height(log), load_kg=load,
                    load_offset=(float(offset[0]), float(offset[1])), rails=rails)
    r = params.rope.car_radius
    t = np.asarray(log["t"], float)
    phi = np.asarray(log["phi"], float)
    omega = np.gradient(phi, t)
    v = r * omega
    a_meas = np.asarray(log["a_cabin"], float)
    w_ref = np.asarray(log["w_ref"], float)
    moving_ref = np.abs(w_ref) > 0
    first_move = int(np.argmax(moving_ref)) if moving_ref.any() else w_ref.size
    # at standstill before the ride the car is held still: the accelerometer reads its bias
    still = np.zeros(w_ref.size, bool)
    still[:first_move] = True
    if still.sum() >= 10:
        bias = float(np.mean(a_meas[still]))
        hold_current = float(np.mean(np.asarray(log["i_q"], float)[still]))
    else:
        bias, hold_current = 0.0, float("nan")
    v_min = V_MIN_FRACTION * params.motion.rated_speed
    sliding = (np.abs(v) > v_min) & (np.abs(res.outputs["v_cabin"]) > v_min)
    block = max(1, int(round(rate / FIT_RATE_HZ)))
    # runs of sliding samples, cut into whole blocks
    idx = np.flatnonzero(sliding)
    if idx.size:
        starts = np.r_[0, np.flatnonzero(np.diff(idx) > 1) + 1]
        ends = np.r_[starts[1:], idx.size]
        keep = np.concatenate([idx[s:s + ((e - s) // block) * block] for s, e in zip(starts, ends)])
    else:
        keep = idx
    module = _twin.compiled_twin()
    values = _twin.parameter_values(params, load, res.load_offset)
    q = module.sim_params(_twin.parameter_vector(module, values))
    FT, MT = rails.tables()
    ind_c = _indicator_tables(MT, (0, 1))
    ind_cw = _indicator_tables(MT, (2, 3))
    names = module.OUTPUT_NAMES
    i_cc, i_ccw = names.index("f_coulomb_cabin"), names.index("f_coulomb_cw")
    # regressors at each block's middle sample (they vary slowly: normal forces, segment heights)
    mids = keep.reshape(-1, block)[:, block // 2] if keep.size else keep
    phi_c = np.empty((mids.size, len(ind_c)))
    phi_cw = np.empty((mids.size, len(ind_cw)))
    dx = np.empty(len(module.STATE_NAMES))
    y = np.empty(len(names))
    u = np.zeros(1)
    X = res.states
    for row, s in enumerate(mids):
        u[0] = w_ref[s]
        xs = X[s]
        for col, (_, _, tab) in enumerate(ind_c):
            module.sim_rhs_outputs(0.0, xs, u, q, FT, tab, dx, y)
            phi_c[row, col] = y[i_cc]
        for col, (_, _, tab) in enumerate(ind_cw):
            module.sim_rhs_outputs(0.0, xs, u, q, FT, tab, dx, y)
            phi_cw[row, col] = y[i_ccw]
    o = res.outputs
    fnc_c = o["f_fric_cabin"] - o["f_coulomb_cabin"]
    fnc_cw = o["f_fric_cw"] - o["f_coulomb_cw"]
    # the sheave balance of fit_drive is exact only for rigid supports and a cw moving as -r*phi;
    # the twin has the rope's stretch and the machine set's rocking. Its own residual of that
    # balance, with its own parameters, is the structure error; subtracted from the measured one it
    # leaves the parameter errors (on the exact mid-rise lift: torque scale -0.07 % -> see tests)
    pm, mw = params.motor, params.counterweight.mass
    om_tw = np.gradient(o["phi"], t)
    torque_model_error = (r * o["f_rope_cabin"]
                          - (1.5 * pm.pole_pairs * pm.flux_linkage * o["i_q"] + r * mw * G
                             - (params.machine.rotor_inertia + mw * r * r) * o["alpha"]
                             - params.machine.bearing_damping * om_tw - r * o["f_fric_cw"]))

    def bm(x):
        return _block_mean(np.asarray(x, float)[keep], block)

    vb = bm(v)
    dt_block = block / rate
    # sliding distance per segment column: |phi| / (normal force) is the share of the shoes on it
    def cover(phi_cols):
        tot = np.abs(phi_cols).sum(axis=1, keepdims=True)
        share = np.divide(np.abs(phi_cols), tot, out=np.zeros_like(phi_cols), where=tot > 0)
        # share sums to 1 over columns: times 2 rails -> distance a rail's shoes slid on the segment
        return 2.0 * (share * (np.abs(vb) * dt_block)[:, None]).sum(axis=0)

    volt_q = volt_d = None
    if all(log.has(c) for c in ("v_q", "v_d", "i_d")):
        pw = params.motor.pole_pairs * omega
        iq, id_ = np.asarray(log["i_q"], float), np.asarray(log["i_d"], float)
        vq, vd = np.asarray(log["v_q"], float), np.asarray(log["v_d"], float)
        diq, did = np.gradient(iq, t), np.gradient(id_, t)
        rows = np.flatnonzero(sliding | still)
        rows = rows[: (rows.size // block) * block]

        def vb_(x):
            return _block_mean(x[rows], block)
        volt_q = np.column_stack([vb_(iq), vb_(pw), vb_(diq), vb_(pw * id_), vb_(vq)])
        volt_d = np.column_stack([vb_(id_), vb_(pw * iq), vb_(did), vb_(vd)])
    z_meas = np.asarray(log["z_cabin"], float)
    directions = "+".join(d for d, sign in (("up", 1), ("down", -1)) if np.any(np.sign(vb) == sign))
    return TripData(
        trip_id=log.meta.trip_id, load=load, tension=bm(log["f_rope_cabin"]), accel=bm(a_meas) - bias,
        current=bm(log["i_q"]), alpha=bm(log["alpha"]), omega=bm(omega), v=vb, z=bm(z_meas),
        phi_c=phi_c, phi_cw=phi_cw, fnc_c=bm(fnc_c), fnc_cw=bm(fnc_cw),
        torque_model_error=bm(torque_model_error),
        cover_c=cover(phi_c), cover_cw=cover(phi_cw),
        hold_current=hold_current, hold_samples=int(still.sum()), volt_rows_q=volt_q, volt_rows_d=volt_d,
        travel=float(np.sum(np.abs(vb)) * dt_block), directions=directions or "none")


def fmt_std(est: Mapping[str, Any]) -> str:
    return "(not identified)" if est.get("std") is None else f"{est['std']:.2g}"


def load_spread(trips: Sequence[TripData]) -> float:
    """The largest load difference among trips sliding in the same direction (kg)."""
    spread = 0.0
    for sign in (+1, -1):
        loads = [t.load for t in trips if np.sum(np.sign(t.v) == sign) * (1.0 / FIT_RATE_HZ) >= MIN_SLIDING_S]
        if len(loads) > 1:
            spread = max(spread, max(loads) - min(loads))
    return spread
