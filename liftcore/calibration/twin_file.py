"""An installation's own twin as a file: the calibrated mu_eq tables, drive and sensor scales, with
their uncertainties and where they came from (:class:`Twin`, versioned JSON)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from liftcore.analysis_config import AnalysisConfig
from liftcore.calibration.commissioning import CalibrationError
from liftcore.physics.params import LiftParams, preset
from liftcore.physics.rails import Fault, RailSet
from liftcore.trip.triplog import TripLog

TWIN_FORMAT = "liftmon-twin"
TWIN_FORMAT_VERSION = 1


# --- the installation's twin ------------------------------------------------------------------------

@dataclass(frozen=True)
class Twin:
    """An installation's twin: a preset, parameter overrides and mu_eq per rail segment.

    ``calibration`` is the record of the fit that produced it (``None`` for the plain preset).
    """

    preset: str
    overrides: dict[str, dict[str, float]] = field(default_factory=dict)
    mu: dict[str, tuple[float, ...]] = field(default_factory=dict)
    calibration: dict[str, Any] | None = None
    #: known rail faults of the installation (``liftcore.physics.rails.parse_fault`` specs), e.g. a
    #: diagnosed misalignment a what-if may realign
    faults: tuple[str, ...] = ()
    #: logged channel -> gain to apply before the twin and the estimator use it (the voltage scale
    #: of :func:`fit_voltage`)
    channel_gains: dict[str, float] = field(default_factory=dict)

    def corrected(self, log: TripLog) -> TripLog:
        """The log with the twin's channel gains applied (unchanged without any)."""
        return apply_channel_gains(log, self.channel_gains)

    def params(self) -> LiftParams:
        return preset(self.preset).with_overrides(self.overrides)

    def fault_list(self) -> list[Fault]:
        from liftcore.physics.rails import parse_fault
        return [parse_fault(f) for f in self.faults]

    def rails(self, faults: Iterable[Fault] = ()) -> RailSet:
        """The twin's rails: its mu_eq tables, its known faults and ``faults``."""
        return RailSet.for_lift(self.params(), [*self.fault_list(), *faults],
                                {k: tuple(v) for k, v in self.mu.items()})

    def configure(self, config: AnalysisConfig) -> AnalysisConfig:
        """``config`` analysing against this twin: its preset, overrides, mu_eq tables and channel gains."""
        return config.replace(preset=self.preset, overrides=self.overrides, mu=dict(self.mu),
                              channel_gains=dict(self.channel_gains))

    def analysis_config(self, bin_edges: Iterable[float], **fields: Any) -> AnalysisConfig:
        """A new analysis configuration against this twin over the car-height bins ``bin_edges``, with
        ``fields`` (the estimator, the load level, ...) as :class:`AnalysisConfig` takes them."""
        return self.configure(AnalysisConfig(preset=self.preset, bin_edges=tuple(bin_edges), **fields))

    @property
    def active(self) -> bool:
        return self.calibration is None or bool(self.calibration.get("verdict", {}).get("activate"))

    def to_dict(self) -> dict[str, Any]:
        return {"format": TWIN_FORMAT, "version": TWIN_FORMAT_VERSION, "preset": self.preset,
                "overrides": self.overrides, "mu": {k: list(v) for k, v in self.mu.items()},
                "faults": list(self.faults), "channel_gains": dict(self.channel_gains),
                "calibration": self.calibration}

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], where: str = "twin") -> "Twin":
        if not isinstance(obj, Mapping) or obj.get("format") != TWIN_FORMAT:
            raise CalibrationError(f"{where}: not a liftmon twin file (expected \"format\": \"{TWIN_FORMAT}\")")
        if obj.get("version") != TWIN_FORMAT_VERSION:
            raise CalibrationError(f"{where}: twin file version {obj.get('version')!r} is not "
                                   f"{TWIN_FORMAT_VERSION}")
        try:
            twin = cls(preset=str(obj["preset"]), overrides=dict(obj.get("overrides") or {}),
                       mu={str(k): tuple(float(m) for m in v) for k, v in (obj.get("mu") or {}).items()},
                       calibration=obj.get("calibration"),
                       faults=tuple(str(f) for f in (obj.get("faults") or ())),
                       channel_gains={str(k): float(v) for k, v in (obj.get("channel_gains") or {}).items()})
            twin.rails()  # validates preset, overrides and the mu tables
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: {exc}") from None
        return twin

    def save(self, path: str) -> None:
        import os
        import tempfile
        directory = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=directory, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str) -> "Twin":
        try:
            with open(path) as fh:
                obj = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"cannot read twin file {path!r}: {exc}") from None
        return cls.from_dict(obj, where=path)


def apply_channel_gains(log: TripLog, gains: Mapping[str, float]) -> TripLog:
    """``log`` with each named channel multiplied by its gain (channels it lacks are skipped)."""
    cols = {ch: float(g) * np.asarray(log[ch], float) for ch, g in gains.items() if log.has(ch)}
    return log.with_columns(cols) if cols else log


def nominal_twin(preset_name: str) -> Twin:
    preset(preset_name)  # unknown names raise here
    return Twin(preset_name)
