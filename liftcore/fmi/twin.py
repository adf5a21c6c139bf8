"""An FMU as the twin of a trip (:class:`FMUTwin`): opened, its mapping bound, run with the trip's
inputs, its outputs in liftmon's names and SI units; and what a check reports of it."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

import numpy as np

from liftcore.fmi.calls import FMULog, callbacks
from liftcore.fmi.cs_runner import run_cs
from liftcore.fmi.mapping import (
    ANALYSIS_OUTPUTS,
    START_HEIGHT_TOLERANCE,
    TWIN_OUTPUTS,
    FMUImportError,
    VariableMapping,
    bind,
    default_mapping,
    fmi_platform,
    load_mapping,
    open_fmu,
    require_fmpy,
)
from liftcore.fmi.me_runner import run_me
from liftcore.physics import twin as native


class FMUTwin:
    """An FMU as the twin of a trip (module docstring). ``close()`` (or ``with``) frees the unpacked FMU."""

    def __init__(self, path: str | os.PathLike, mapping: VariableMapping | str | os.PathLike | dict | None = None,
                 kind: str | None = None):
        self.pkg = open_fmu(path)
        try:
            if mapping is None:
                self.mapping = default_mapping(self.pkg.md)
            elif isinstance(mapping, VariableMapping):
                self.mapping = mapping
            else:
                self.mapping = load_mapping(mapping)
            want = kind or self.mapping.kind
            if want is not None and want not in ("me", "cs"):
                raise FMUImportError(f"kind must be 'me' or 'cs', got {want!r}")
            if want is not None and want not in self.pkg.kinds:
                offered = {"me": "Model Exchange", "cs": "Co-Simulation"}
                raise FMUImportError(f"{path} offers no {offered[want]} for {fmi_platform()} "
                                     f"(it offers: {', '.join(offered[k] for k in self.pkg.kinds)})")
            self.kind = want or ("cs" if "cs" in self.pkg.kinds else "me")
            self.inputs, self.outputs, self.parameters = bind(self.pkg, self.mapping)
        except BaseException:
            self.pkg.close()
            raise
        self.log = FMULog()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.pkg.close()

    @property
    def md(self):
        return self.pkg.md

    def missing_outputs(self, needed=ANALYSIS_OUTPUTS) -> list[str]:
        have = {b.quantity for b in self.outputs}
        return [n for n in needed if n not in have]

    # -- instance life cycle --------------------------------------------------------------------------

    def instantiate(self, kind: str, scalars: dict[str, float], t0: float):
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        cls = FMU2Model if kind == "me" else FMU2Slave
        fmu = cls(guid=self.md.guid, unzipDirectory=str(self.pkg.unzipdir),
                  modelIdentifier=self.pkg.identifier(kind), instanceName="liftmon-twin")
        self.callbacks = callbacks(self.log)
        fmu.instantiate(callbacks=self.callbacks)
        try:
            fmu.setupExperiment(startTime=t0)
            for var, value in self.parameters:
                fmu.setReal([var.valueReference], [value])
            for b in self.inputs:
                if b.causality == "parameter":
                    if b.quantity not in scalars or scalars[b.quantity] is None:
                        raise FMUImportError(f"FMU parameter {b.name!r} takes the trip's {b.quantity}, which "
                                             f"this trip does not give")
                    fmu.setReal([b.vr], [scalars[b.quantity] / b.factor])
            fmu.enterInitializationMode()
            fmu.exitInitializationMode()
        except BaseException:
            self.free(fmu)
            raise
        return fmu

    @staticmethod
    def free(fmu) -> None:
        try:
            fmu.terminate()
        except Exception:
            pass
        try:
            fmu.freeInstance()
        except Exception:
            pass

    def fail(self, what: str, exc: Exception) -> FMUImportError:
        tail = "; FMU log: " + " | ".join(self.log.messages[-3:]) if self.log.messages else ""
        return FMUImportError(f"the FMU failed {what}: {exc}{tail}")

    # -- running a trip --------------------------------------------------------------------------------

    def run(self, signals: Mapping[str, np.ndarray], rate_hz: float, *, load_kg: float | None = None,
            start_height: float | None = None, params=None, load_offset=(0.0, 0.0)) -> native.TwinResult:
        """Run the FMU over a trip sampled at ``rate_hz``: ``signals`` are the log columns the mapped
        inputs take (``w_ref``, ...), each at every sample. Outputs at the samples, liftmon names, SI units."""
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        series = [b for b in self.inputs if b.causality == "input"]
        n = None
        columns = []
        for b in series:
            if b.quantity not in signals:
                raise FMUImportError(f"FMU input {b.name!r} is driven by trip signal {b.quantity!r}, "
                                     f"which the trip log does not have")
            a = np.asarray(signals[b.quantity], dtype=np.float64)
            if a.ndim != 1 or not np.all(np.isfinite(a)):
                raise ValueError(f"trip signal {b.quantity!r} must be a finite 1-D array")
            if n is not None and a.size != n:
                raise ValueError(f"trip signals differ in length ({n} and {a.size} samples)")
            n = a.size
            columns.append(a / b.factor)
        if n is None:
            n = int(next(iter(signals.values())).size) if signals else 0
        if n < 2:
            raise ValueError("a trip needs at least 2 samples")
        U = np.ascontiguousarray(np.array(columns).T if columns else np.zeros((n, 0)))
        scalars = {"load_kg": load_kg, "start_height_m": start_height}
        t = np.arange(n) / rate_hz
        if self.kind == "me":
            Y, info, X = run_me(self, U, series, rate_hz, scalars)
        else:
            Y, info = run_cs(self, U, series, rate_hz, scalars)
            X = np.empty((n, 0))
        outputs = {b.quantity: Y[:, i] * b.factor for i, b in enumerate(self.outputs)}
        takes_height = any(b.quantity == "start_height_m" for b in self.inputs)
        if start_height is not None and not takes_height and "z_cabin" in outputs:
            z0 = float(outputs["z_cabin"][0])
            if abs(z0 - start_height) > START_HEIGHT_TOLERANCE:
                raise FMUImportError(f"the FMU's cabin starts at {z0:.4f} m but the trip at {start_height:.4f} m: "
                                     f"export it at that height, or map start_height_m to its start parameter")
        w_ref = np.asarray(signals["w_ref"], float) if "w_ref" in signals else np.zeros(n)
        info.update({"fmu": str(self.pkg.path), "kind": self.kind, "mapping": self.mapping.source})
        return native.TwinResult(
            t=t, w_ref=w_ref, states=X, outputs=outputs, state_names=tuple(info.pop("state_names", ())),
            params=params, rails=None, load_kg=float(load_kg or 0.0), load_offset=tuple(load_offset),
            rate_hz=rate_hz, internal_rate_hz=info.get("internal_rate_hz", float("nan")), info=info)


def twin_for_log(log, params, fmu_twin: FMUTwin) -> native.TwinResult:
    """The FMU's run of a trip log (as :func:`liftcore.estimation.ekf.twin_for_log` runs the native twin)."""
    from liftcore.estimation.ekf import start_height

    signals = {c: np.asarray(log[c], float) for c in log.columns} if hasattr(log, "columns") else {}
    if not signals:
        signals = {b.quantity: np.asarray(log[b.quantity], float) for b in fmu_twin.inputs
                   if b.causality == "input" and log.has(b.quantity)}
    try:
        h0 = start_height(log)
    except Exception:
        h0 = None
    return fmu_twin.run(signals, log.meta.rate_hz, load_kg=log.meta.load_kg or 0.0, start_height=h0,
                        params=params)


# --- checking, in a child process ------------------------------------------------------------------------

def describe(fmu_twin: FMUTwin) -> dict:
    """Variables with causality and unit, the mapping as bound, what is missing for use as a twin."""
    md = fmu_twin.md
    variables = [{"name": v.name, "causality": v.causality, "variability": v.variability, "type": v.type,
                  "unit": v.unit or (v.declaredType.unit if v.declaredType is not None else None)}
                 for v in md.modelVariables if v.causality in ("input", "output", "parameter")]
    return {
        "fmu": str(fmu_twin.pkg.path), "model": md.modelName, "generation_tool": md.generationTool,
        "kinds": list(fmu_twin.pkg.kinds), "kind": fmu_twin.kind, "states": md.numberOfContinuousStates,
        "event_indicators": md.numberOfEventIndicators, "variables": variables,
        "inputs": {b.quantity: {"variable": b.name, "causality": b.causality, "factor": b.factor} for b in fmu_twin.inputs},
        "outputs": {b.quantity: {"variable": b.name, "factor": b.factor} for b in fmu_twin.outputs},
        "missing_for_analysis": fmu_twin.missing_outputs(ANALYSIS_OUTPUTS),
        "missing_for_twin": fmu_twin.missing_outputs(TWIN_OUTPUTS),
        "needs_speed_reference": any(b.quantity == "w_ref" for b in fmu_twin.inputs),
    }


def validate(path: str | os.PathLike) -> list[str]:
    """fmpy's validation problems of the FMU's model description."""
    require_fmpy()
    from fmpy.validation import validate_fmu
    return list(validate_fmu(str(path)))
