"""What the analysis of a trip job is, wherever it runs (the worker, or the child process of
:mod:`app.jobs.analysis_process`): the analysis function, the trip made ready for the
installation's twin version, and the warm-up of the compiled models."""

from __future__ import annotations

import importlib
import logging
import time
from typing import Any, Callable

from liftcore.analysis_config import AnalysisConfig

log = logging.getLogger(__name__)

AnalysisFn = Callable[[Any, AnalysisConfig], Any]


def resolve_analysis(spec: str | None) -> tuple[AnalysisFn, str]:
    """The analysis function: ``spec`` ('module:function', e.g. from ``LIFTMON_ANALYSIS``) if given,
    else ``liftcore.analysis:analyse_trip`` (the twin + the installation's estimator)."""
    spec = spec or "liftcore.analysis:analyse_trip"
    mod, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"LIFTMON_ANALYSIS must be 'module:function', got {spec!r}")
    return getattr(importlib.import_module(mod), fn), spec


def for_this_trip(trip_log, model, version: int):
    """The trip log and the twin for this trip (``liftcore.calibration.service_trip.for_this_trip``: the
    flux linkage from the trip's back-EMF, a missing or weighing-device load estimated), against the
    twin version ``model`` as a :class:`liftcore.calibration.twin_file.Twin`, None for a preset version
    (used as it is). Returns ``(log, the trip's twin or None, what was done)``: the analysis runs
    against ``twin.configure(config)``; runs where the analysis runs (the child process)."""
    from liftcore.calibration import service_trip

    info: dict[str, Any] = {"twin_version": version}
    if model is None:
        return trip_log, None, info
    trip_log, model, done = service_trip.for_this_trip(trip_log, model)
    info.update(done)
    return trip_log, model, info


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
