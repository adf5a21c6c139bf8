"""What a trip's analysis (:func:`liftcore.analysis.analyse_trip`) is configured with: the lift (a
preset, parameter overrides, a calibrated twin's mu_eq tables and channel gains), the estimator, the
rail bins, the defect threshold and, for an installation whose twin is its own FMU, that FMU.

One frozen, typed :class:`AnalysisConfig` replaces the plain dict the service used to assemble in
five places (issue 22). It is built by the service in one place
(``app.services.installations.analysis_config``), completed by a calibrated twin
(``liftcore.calibration.twin_file.Twin.configure``) and handed, pickled, to the analysis child
process. :meth:`AnalysisConfig.from_dict` reads the same thing from JSON (the older dict form
included), naming the key that is wrong.

It imports nothing of liftcore's: the calibration below the analysis builds it, and so do the CLI,
the benchmarks and the service above.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

#: the per-trip defect threshold (N) when none is configured: the service's default alarm threshold
DEFAULT_DEFECT_THRESHOLD_N = 10.0
#: how the trip's load level is handled (:func:`liftcore.analysis.load_uncertain`): ``auto`` takes it
#: out when the trip's load is not exactly known, ``project`` always, ``keep`` never
LOAD_LEVEL_MODES = ("auto", "project", "keep")


class AnalysisConfigError(ValueError):
    """An analysis configuration that cannot be read; the message names the key."""


@dataclass(frozen=True)
class EstimatorChoice:
    """The installation's estimator: a model of the family, a sensor set and the counterweight-friction
    mode (``twin``: the twin's prediction as a known input; ``estimated``/``estimate``; ``zero``)."""

    model: str = "x5np"
    sensors: str = "y6"
    cw_friction: str = "twin"


@dataclass(frozen=True)
class TwinFMUConfig:
    """The installation's own twin as an FMU and the limits its runs are held to (in the FMU sandbox,
    :mod:`liftcore.fmi.sandbox`; ``unsandboxed`` only where the operator allowed it)."""

    path: str
    mapping: str | None = None
    kind: str | None = None
    version: int | None = None
    sha256: str = ""
    timeout_s: float = 300.0
    memory_mb: int = 2048
    unsandboxed: bool = False

    def label(self) -> str:
        """How the analysis' metadata names this twin: ``fmu v3 1a2b3c4d5e6f``."""
        version = f" v{self.version}" if self.version is not None else ""
        return f"fmu{version} {self.sha256[:12] or self.path}".strip()


@dataclass(frozen=True)
class SizingGate:
    """Which of a trip's defects are worth the twin's runs that size them: those that depart from the
    installation's learned normal (:func:`liftcore.monitoring.baseline.departing_bins`).

    Why. The per-trip defects are the rail bins over an absolute threshold, and on a lift in service
    most of them are the lift's own normal: the start and stop transients at the ends of the travel
    (on the exact mid-rise preset, -80 to -140 N at both landings on every full-travel trip) and the
    places where the lift differs from its twin. Each costs three windowed twin runs to size (about
    12 ms at 1 kHz, a third of a trip's analysis), and sizing them says nothing: what the alarms and
    the maintenance plan read are the sizes of changes. A defect is sized when some car bin its shoe
    levels saw departs by more than ``z`` judged spreads and ``min_change_n`` from the learned normal,
    or was passed in a way the baseline has not learned (the first trips of an installation: every
    defect is sized, as before). ``baselines`` holds, per direction, the baseline's cells in their
    stored form (``Baseline.to_dict``'s ``edges``, ``centre``, ``spread``, ``slope``, ``count``)."""

    z: float
    min_change_n: float
    baselines: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not float(self.z) > 0:
            raise AnalysisConfigError(f"sizing_gate.z must be > 0 spreads, not {self.z!r}")
        if not float(self.min_change_n) >= 0:
            raise AnalysisConfigError(f"sizing_gate.min_change_n must be >= 0 N, not {self.min_change_n!r}")
        for direction, b in self.baselines.items():
            missing = [k for k in ("edges", "centre", "spread") if k not in b]
            if missing:
                raise AnalysisConfigError(f"sizing_gate.baselines[{direction!r}] has no {', '.join(missing)}")

    def to_dict(self) -> dict[str, Any]:
        return {"z": self.z, "min_change_n": self.min_change_n,
                "baselines": {d: dict(b) for d, b in self.baselines.items()}}


@dataclass(frozen=True)
class AnalysisConfig:
    """One installation's analysis configuration (see the module docstring).

    ``bin_edges`` are the car-height bin edges (m, increasing); ``overrides`` are parameter overrides
    by group (``{"motor": {"resistance": 0.6}}``); ``mu`` is a calibrated twin's mu_eq per rail
    segment, bottom first; ``channel_gains`` multiply logged channels before anything reads them
    (the calibrated voltage scale); ``sizing_gate`` which trip defects are sized (None: all of them).
    ``installation_id``, ``twin_version`` and ``twin_version_id``
    are the service's bookkeeping: the analysis does not read them.
    """

    preset: str
    bin_edges: tuple[float, ...]
    overrides: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    estimator: EstimatorChoice = EstimatorChoice()
    load_level: str = "auto"
    threshold_n: float = DEFAULT_DEFECT_THRESHOLD_N
    mu: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    channel_gains: Mapping[str, float] = field(default_factory=dict)
    twin_fmu: TwinFMUConfig | None = None
    sizing_gate: SizingGate | None = None
    installation_id: int | None = None
    twin_version: int | None = None
    twin_version_id: int | None = None

    def __post_init__(self) -> None:
        edges = tuple(float(e) for e in self.bin_edges)
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
            raise AnalysisConfigError(f"bin_edges must be at least two increasing heights, got {list(edges)[:6]}")
        object.__setattr__(self, "bin_edges", edges)
        if self.load_level not in LOAD_LEVEL_MODES:
            raise AnalysisConfigError(f"load_level must be one of {', '.join(LOAD_LEVEL_MODES)}, "
                                      f"not {self.load_level!r}")
        if not float(self.threshold_n) > 0:
            raise AnalysisConfigError(f"threshold_n must be > 0 N, not {self.threshold_n!r}")

    def replace(self, **changes: Any) -> AnalysisConfig:
        """A copy with ``changes`` (checked as a new configuration is)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The JSON-able form :meth:`from_dict` reads back."""
        return {"preset": self.preset, "bin_edges": list(self.bin_edges),
                "overrides": {g: dict(v) for g, v in self.overrides.items()},
                "estimator": dataclasses.asdict(self.estimator), "load_level": self.load_level,
                "threshold_n": self.threshold_n, "mu": {k: list(v) for k, v in self.mu.items()},
                "channel_gains": dict(self.channel_gains),
                "twin_fmu": dataclasses.asdict(self.twin_fmu) if self.twin_fmu is not None else None,
                "sizing_gate": self.sizing_gate.to_dict() if self.sizing_gate is not None else None,
                "installation_id": self.installation_id, "twin_version": self.twin_version,
                "twin_version_id": self.twin_version_id}

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> AnalysisConfig:
        """Read a configuration from its JSON form (:meth:`to_dict`); the older form with the threshold
        under ``alarms.threshold_n`` and the load level inside ``estimator`` is read too. Unknown keys
        of the estimator (the installation's stored estimator carries its load level) are ignored."""
        if not isinstance(obj, Mapping):
            raise AnalysisConfigError(f"an analysis configuration is a mapping, not {type(obj).__name__}")
        for key in ("preset", "bin_edges"):
            if key not in obj:
                raise AnalysisConfigError(f"the analysis configuration has no {key!r}")
        est = obj.get("estimator") or {}
        if not isinstance(est, Mapping):
            raise AnalysisConfigError(f"estimator must be a mapping, not {type(est).__name__}")
        names = {f.name for f in dataclasses.fields(EstimatorChoice)}
        threshold = obj.get("threshold_n")
        if threshold is None:
            threshold = (obj.get("alarms") or {}).get("threshold_n")
        fmu = obj.get("twin_fmu")
        gate = obj.get("sizing_gate")
        try:
            return cls(preset=str(obj["preset"]), bin_edges=tuple(obj["bin_edges"]),
                       overrides={str(g): {str(k): float(v) for k, v in vals.items()}
                                  for g, vals in (obj.get("overrides") or {}).items()},
                       estimator=EstimatorChoice(**{k: str(v) for k, v in est.items() if k in names}),
                       load_level=str(obj.get("load_level") or est.get("load_level") or "auto"),
                       threshold_n=float(threshold or DEFAULT_DEFECT_THRESHOLD_N),
                       mu={str(k): tuple(float(m) for m in v) for k, v in (obj.get("mu") or {}).items()},
                       channel_gains={str(k): float(v) for k, v in (obj.get("channel_gains") or {}).items()},
                       twin_fmu=TwinFMUConfig(**fmu) if fmu else None,
                       sizing_gate=SizingGate(z=float(gate["z"]), min_change_n=float(gate["min_change_n"]),
                                              baselines=dict(gate.get("baselines") or {})) if gate else None,
                       installation_id=obj.get("installation_id"),
                       twin_version=None if obj.get("twin_version") is None else int(obj["twin_version"]),
                       twin_version_id=obj.get("twin_version_id"))
        except AnalysisConfigError:
            raise
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise AnalysisConfigError(f"the analysis configuration cannot be read: {exc}") from None


def as_config(config: AnalysisConfig | Mapping[str, Any]) -> AnalysisConfig:
    """``config`` itself, or read from its JSON form (:meth:`AnalysisConfig.from_dict`)."""
    return config if isinstance(config, AnalysisConfig) else AnalysisConfig.from_dict(config)
