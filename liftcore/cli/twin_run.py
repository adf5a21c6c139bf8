"""A trip against an installation's calibrated twin file (``--twin TWIN.json``), as the service runs it."""

from __future__ import annotations

from liftcore.cli.common import CommandError

# --- calibration, the installation's twin, what-if --------------------------------------------------

def installation_twin_run(path: str, preset_name: str, log):
    """(params, log, twin run, summary) of a trip against the installation's twin in ``path``: a
    missing or weighing-device load is replaced by the holding-torque estimate first."""
    import numpy as np

    from liftcore.calibration.commissioning import CalibrationError
    from liftcore.calibration.load_estimate import estimate_load, load_needs_estimate, with_estimated_load
    from liftcore.calibration.twin_file import Twin
    from liftcore.estimation.ekf import start_height
    from liftcore.physics import twin as _twin

    try:
        twin = Twin.load(path)
    except CalibrationError as exc:
        raise CommandError(str(exc)) from None
    if twin.preset != preset_name:
        raise CommandError(f"--twin {path} is a twin of preset {twin.preset!r}, not --preset {preset_name!r}")
    if not twin.active:
        assert twin.calibration is not None  # a twin without one (the plain preset) is active
        raise CommandError(f"--twin {path}: its calibration was not activated ("
                           + "; ".join(twin.calibration["verdict"]["reasons"]) + ")")
    info: dict = {"file": path, "created": (twin.calibration or {}).get("created"),
                  "channel_gains": dict(twin.channel_gains)}
    log = twin.corrected(log)
    if load_needs_estimate(log):
        try:
            est = estimate_load(log, twin)
        except CalibrationError as exc:
            raise CommandError(str(exc)) from None
        log = with_estimated_load(log, est)
        info["load_estimate"] = est.to_dict()
    params = twin.params()
    offset = tuple(log.meta.extra.get("load_offset") or (0.0, 0.0))
    result = _twin.run(params, np.asarray(log["w_ref"]), log.meta.rate_hz, start_height(log),
                       load_kg=log.meta.load_kg or 0.0, load_offset=(float(offset[0]), float(offset[1])),
                       rails=twin.rails())
    return params, log, result, info
