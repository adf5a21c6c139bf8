"""What the analysis of a trip job is, wherever it runs (the worker, or the child process of
:mod:`app.jobs.analysis_process`): the analysis function, the trip made ready for the
installation's twin version, and the warm-up of the compiled models."""

from __future__ import annotations

import importlib
import logging
import time
from typing import Any, Callable

log = logging.getLogger(__name__)

AnalysisFn = Callable[[Any, dict], Any]


def resolve_analysis(spec: str | None) -> tuple[AnalysisFn, str]:
    """The analysis function: ``spec`` ('module:function', e.g. from ``LIFTMON_ANALYSIS``) if given,
    else ``liftcore.analysis:analyse_trip`` (the twin + the installation's estimator)."""
    spec = spec or "liftcore.analysis:analyse_trip"
    mod, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"LIFTMON_ANALYSIS must be 'module:function', got {spec!r}")
    return getattr(importlib.import_module(mod), fn), spec


def for_this_trip(trip_log, model, version: int):
    """The trip log and the twin's analysis keys for this trip, as ``liftmon estimate --twin`` does
    with a calibrated twin: the magnet's flux linkage (its temperature) from this trip's own back-EMF
    (``calibration.trip_twin``), and a load that is missing or from the weighing device estimated from
    the holding torque (``calibration.estimate_load``). A preset version is used as it is; a trip
    that cannot be tracked (no cruise, no voltages) keeps the calibrated flux. Returns ``(log,
    config keys, what was done)``. ``model`` is the version as a :class:`liftcore.calibration.twin_file.Twin`,
    None for a preset version; runs where the analysis runs (the child process)."""
    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.load_estimate import estimate_load, load_needs_estimate, with_estimated_load
    from liftcore.calibration.service_trip import trip_twin

    info: dict[str, Any] = {"twin_version": version}
    if model is None:
        return trip_log, {}, info
    try:
        model, flux = trip_twin(trip_log, model)
        info["flux_ratio"] = flux["flux_ratio"]
    except CalibrationError as exc:
        info["flux_ratio_not_tracked"] = str(exc)
    if load_needs_estimate(trip_log):
        estimate = estimate_load(model.corrected(trip_log), model)
        trip_log = with_estimated_load(trip_log, estimate)
        info["load_estimate"] = estimate.to_dict()
    return trip_log, model.installation_config(), info


def warmup() -> None:
    """Compile/load the numba code (twin, then estimator) before taking work, so the first job is not
    slow. Each module's ``warmup`` is optional (guarded) and a failing one is logged, not fatal."""
    for name in ("liftcore.physics.twin", "liftcore.estimation.ekf"):
        try:
            mod = importlib.import_module(name)
        except ImportError:
            continue
        if not hasattr(mod, "warmup"):
            continue
        t0 = time.perf_counter()
        try:
            mod.warmup()
        except Exception:  # a broken model must not keep the worker from recording jobs' errors
            log.exception("%s.warmup failed", name)
            continue
        log.info("%s warmed up in %.1f s", name, time.perf_counter() - t0)
