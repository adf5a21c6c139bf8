"""What a trip's analysis gives, per direction: the friction-vs-height profiles on car height, their
scalar KPIs, the deviation on rail height with the trip's defects, and (commissioning) the
estimator's signals against the measured ones; with their JSON forms (what a trip job stores)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from liftcore.monitoring.binning import (
    DIRECTIONS,
    ScalarKpis,
    as_1d,
    binned_mean,
    direction_masks,
    nan_to_none,
    none_to_nan,
    scalar_kpis,
)
from liftcore.monitoring.rail_defects import Defect
from liftcore.monitoring.rail_mapping import RailProfile


@dataclass(frozen=True)
class DirectionProfiles:
    """The friction-vs-height profiles of one travel direction of one trip."""

    direction: str
    count: np.ndarray
    estimated: np.ndarray
    twin: np.ndarray
    measured: np.ndarray | None
    kpis: ScalarKpis
    rail: RailProfile | None = None  # the deviation against rail height (None: not mapped)
    defects: tuple[Defect, ...] = ()  # this trip's defects in this direction (on rail height)
    #: the twin's counterweight guide friction (N) binned on the same car-height bins (None: not computed)
    cw_twin: np.ndarray | None = None
    #: how the car moved through each bin: its mean speed (m/s, >= 0) and its mean acceleration along
    #: the travel (m/s^2: > 0 speeding up, < 0 slowing down); None: not recorded (older analyses).
    #: A bin's normal deviation depends on them (a bin the car starts or stops in is not one it passes
    #: at speed): what the alarm rules compare a trip's bin with (:mod:`liftcore.monitoring.coverage`)
    speed: np.ndarray | None = None
    acceleration: np.ndarray | None = None

    @property
    def deviation(self) -> np.ndarray:
        return self.estimated - self.twin

    def to_dict(self) -> dict[str, Any]:
        return {
            "height_basis": "car",
            "count": [int(c) for c in self.count],
            "estimated": nan_to_none(self.estimated),
            "twin": nan_to_none(self.twin),
            "deviation": nan_to_none(self.deviation),
            "measured": None if self.measured is None else nan_to_none(self.measured),
            "cw_twin": None if self.cw_twin is None else nan_to_none(self.cw_twin),
            "speed": None if self.speed is None else nan_to_none(self.speed),
            "acceleration": None if self.acceleration is None else nan_to_none(self.acceleration),
            "kpis": self.kpis.to_dict(),
            "rail": None if self.rail is None else self.rail.to_dict(),
            "defects": [d.to_dict() for d in self.defects],
        }


@dataclass(frozen=True)
class TripAnalysis:
    """What a trip job stores: profiles per direction on ``bin_edges`` (car height) plus scalar KPIs,
    and per direction the deviation on rail height with the trip's defects.

    ``to_dict()`` is the JSON-able structure ``liftcore.analysis.analyse_trip`` returns (either this
    object or that dict is accepted by the service)::

        {"bin_edges": [...],                     # car height (the cabin's guide reference point)
         "directions": {"up": {"height_basis": "car", "count": [...], "estimated": [...], "twin": [...],
                               "deviation": [...], "measured": [...] | None, "kpis": {ScalarKpis fields},
                               "cw_twin": [...] | None,               # optional: twin counterweight friction
                               "rail": {RailProfile.to_dict()} | None,   # optional
                               "defects": [{Defect.to_dict()}, ...]},    # optional
                        "down": {...}},          # a direction without samples is absent
         "signals": {"f_rope_cabin": {SignalComparison.to_dict()}, ...},  # optional (commissioning)
         "meta": {...}}                          # free-form: model, sensors, runtimes, versions
    """

    bin_edges: np.ndarray
    directions: dict[str, DirectionProfiles]
    meta: dict[str, Any] = field(default_factory=dict)
    #: commissioning channels: the estimator's prediction against the measurement (the paper's Figure 8)
    signals: dict[str, SignalComparison] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"bin_edges": [float(e) for e in self.bin_edges],
                "directions": {d: p.to_dict() for d, p in self.directions.items()},
                "signals": {c: sc.to_dict() for c, sc in self.signals.items()},
                "meta": dict(self.meta)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TripAnalysis:
        """Parse and check the structure (raises ValueError naming the offending key)."""
        try:
            edges = np.asarray(d["bin_edges"], dtype=float)
            dirs = d["directions"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"trip analysis: missing {exc}") from None
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
            raise ValueError("trip analysis: bin_edges must be increasing, at least 2")
        nb = edges.size - 1
        out = {}
        for name, p in dirs.items():
            if name not in DIRECTIONS:
                raise ValueError(f"trip analysis: unknown direction {name!r}")
            arrays = {}
            for key in ("count", "estimated", "twin"):
                if key not in p:
                    raise ValueError(f"trip analysis: directions.{name}.{key} missing")
                arrays[key] = none_to_nan(p[key])
                if arrays[key].shape != (nb,):
                    raise ValueError(f"trip analysis: directions.{name}.{key} has {arrays[key].size} "
                                     f"values for {nb} bins")
            meas = p.get("measured")
            meas_a = None if meas is None else none_to_nan(meas)
            if meas_a is not None and meas_a.shape != (nb,):
                raise ValueError(f"trip analysis: directions.{name}.measured has {meas_a.size} values for {nb} bins")
            if p.get("height_basis", "car") != "car":
                raise ValueError(f"trip analysis: directions.{name} must be binned on car height")
            optional = {}
            for key in ("cw_twin", "speed", "acceleration"):
                value = None if p.get(key) is None else none_to_nan(p[key])
                if value is not None and value.shape != (nb,):
                    raise ValueError(f"trip analysis: directions.{name}.{key} has {value.size} values for {nb} bins")
                optional[key] = value
            count = arrays["count"].astype(np.int64)
            k = scalar_kpis(edges, count, arrays["estimated"], arrays["twin"], meas_a)
            rail = None if p.get("rail") is None else RailProfile.from_dict(p["rail"])
            defects = tuple(Defect.from_dict(x) for x in p.get("defects") or ())
            out[name] = DirectionProfiles(name, count, arrays["estimated"], arrays["twin"], meas_a, k, rail, defects,
                                          **optional)
        signals = {c: SignalComparison.from_dict(c, x) for c, x in (d.get("signals") or {}).items()}
        return cls(edges, out, dict(d.get("meta") or {}), signals)


#: the commissioning channels the trip page compares with the estimator's prediction, and their units
SIGNAL_UNITS = {"f_rope_cabin": "N", "a_cabin": "m/s²"}


@dataclass(frozen=True)
class SignalComparison:
    """One commissioning channel against the estimator's prediction of it over the trip.

    ``rms_error`` is the RMS of (estimated - measured) over every sample and ``error_pct`` that as a
    percentage of the measured signal's RMS (the paper's Figure 8 error); ``t``/``measured``/
    ``estimated`` are a downsampled copy for plotting (:func:`compare_signal`).
    """

    channel: str
    unit: str
    t: np.ndarray
    measured: np.ndarray
    estimated: np.ndarray
    rms_error: float
    error_pct: float | None
    n_samples: int

    def to_dict(self) -> dict[str, Any]:
        return {"unit": self.unit, "t": [round(float(x), 4) for x in self.t],
                "measured": nan_to_none(self.measured), "estimated": nan_to_none(self.estimated),
                "rms_error": float(self.rms_error), "error_pct": self.error_pct, "n_samples": int(self.n_samples)}

    @classmethod
    def from_dict(cls, channel: str, d: dict[str, Any]) -> SignalComparison:
        try:
            t, meas, est = (none_to_nan(d[k]) for k in ("t", "measured", "estimated"))
            if not (t.shape == meas.shape == est.shape) or t.ndim != 1:
                raise ValueError(f"trip analysis: signals.{channel}: t, measured and estimated differ in length")
            pct = d.get("error_pct")
            return cls(channel, str(d.get("unit") or SIGNAL_UNITS.get(channel, "")), t, meas, est,
                       float(d["rms_error"]), None if pct is None else float(pct), int(d.get("n_samples", t.size)))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"trip analysis: signals.{channel}: missing or malformed {exc}") from None


def compare_signal(channel: str, t, measured, estimated, max_points: int = 400) -> SignalComparison:
    """Error of ``estimated`` against ``measured`` over all samples, and both decimated to at most
    ``max_points`` samples for plotting (every k-th sample: the plot shows the measurement's noise
    as it is, not a smoothed version of it)."""
    t = as_1d("t", t)
    m = as_1d(channel, measured, t.shape[0])
    e = as_1d(f"estimated {channel}", estimated, t.shape[0])
    ok = np.isfinite(m) & np.isfinite(e)
    if not ok.any():
        raise ValueError(f"compare_signal: {channel} has no finite sample")
    rms_err = float(np.sqrt(np.mean((e[ok] - m[ok]) ** 2)))
    rms_meas = float(np.sqrt(np.mean(m[ok] ** 2)))
    pct = 100.0 * rms_err / rms_meas if rms_meas > 0 else None
    step = max(1, math.ceil(t.size / max_points))
    return SignalComparison(channel, SIGNAL_UNITS.get(channel, ""), t[::step], m[::step], e[::step], rms_err, pct,
                            int(ok.sum()))


def analyse_profiles(z, v, f_estimated, f_twin, edges, f_measured=None, *, v_min: float = 0.02,
                     meta: dict[str, Any] | None = None, f_cw_twin=None, a=None) -> TripAnalysis:
    """Profiles and KPIs of one trip from per-sample cabin height ``z``, velocity ``v`` and frictions.

    ``f_estimated`` is the EKF's cabin friction, ``f_twin`` the twin's prediction and ``f_measured``
    (commissioning trips) the one measured from rope tension, all in the same sign convention;
    ``f_cw_twin``, the twin's counterweight friction, is binned on the same (car-height) bins; with
    ``a`` (per-sample acceleration along +z) each bin also records how the car moved through it
    (``DirectionProfiles.speed``, ``acceleration``).
    """
    z = as_1d("z", z)
    n = z.shape[0]
    v = as_1d("v", v, n)
    fe = as_1d("f_estimated", f_estimated, n)
    ft = as_1d("f_twin", f_twin, n)
    fm = None if f_measured is None else as_1d("f_measured", f_measured, n)
    fcw = None if f_cw_twin is None else as_1d("f_cw_twin", f_cw_twin, n)
    acc = None if a is None else as_1d("a", a, n)
    edges = as_1d("edges", edges)
    if edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError("edges must be increasing, at least 2")
    out = {}
    for name, mask in direction_masks(v, v_min).items():
        est, count = binned_mean(z, fe, edges, mask)
        if count.sum() == 0:
            continue
        tw, _ = binned_mean(z, ft, edges, mask)
        meas = None if fm is None else binned_mean(z, fm, edges, mask)[0]
        cw = None if fcw is None else binned_mean(z, fcw, edges, mask)[0]
        speed = along = None
        if acc is not None:
            sign = 1.0 if name == "up" else -1.0
            speed = binned_mean(z, np.abs(v), edges, mask)[0]
            along = binned_mean(z, sign * acc, edges, mask)[0]
        out[name] = DirectionProfiles(name, count, est, tw, meas, scalar_kpis(edges, count, est, tw, meas),
                                      cw_twin=cw, speed=speed, acceleration=along)
    return TripAnalysis(edges, out, dict(meta or {}))
