"""Any FMI 2.0 FMU (Model Exchange or Co-Simulation) as the twin of a trip.

A lift maker's own model of its lift, exported as an FMU from its own tool, replaces liftmon's
native twin: :class:`FMUTwin` runs it with the trip's inputs (the speed reference, the load, any
other log column the FMU takes) and returns a :class:`~liftcore.physics.twin.TwinResult` whose
outputs carry liftmon's names and SI units (``f_fric_cabin``, ``f_fric_cw``, ``z_cabin``,
``f_rope_cabin``, ``a_cabin``, ...), which is what the analysis reads.

* **Mapping.** A small JSON file (schema: ``mapping.schema.json`` next to this module) names the
  FMU variables against liftmon's quantities, with units; :func:`load_mapping`. Without one, every
  FMU input and output whose name *is* a liftmon quantity maps to itself (liftmon's own FMUs).
  Units are checked (the FMU's declared unit, the mapping's, liftmon's must agree in dimension)
  and converted (kN, mm, rpm, t, ...).
* **Model Exchange** is integrated by liftmon's own fixed-step integrator with the inputs set at
  every stage, linear between the log's samples, exactly as the native twin is (not fmpy's
  ``simulate_fmu``, which holds inputs constant between communication points): AB2 (first step a
  midpoint step), midpoint or RK4, at the step the native twin would choose
  (:func:`liftcore.physics.twin.twin_substeps`) on the FMU's Jacobian at its start (from
  ``fmi2GetDirectionalDerivative`` if provided, else finite differences of its derivatives).
  State events are handled at the end of the step in which an event indicator changes sign.
* **Co-Simulation**: ``fmi2DoStep`` over each log interval, the inputs' slopes passed by
  ``fmi2SetRealInputDerivatives`` when the FMU can interpolate inputs.
* **Bad input** raises :class:`FMUImportError` naming the problem: not a zip, a damaged archive,
  FMI version other than 2.0, no binary for this platform, a mapping naming a missing variable
  or the wrong causality, a unit mismatch. An FMU is native code: :func:`smoke_run` runs a short
  simulation in a child process with a wall-time and memory limit, so a crash or a hang is
  reported, not suffered.

Needs fmpy (the ``fmu`` extra).
"""

from __future__ import annotations

import ctypes
import io
import json
import math
import os
import signal
import sys
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from liftcore.fmi import sandbox
from liftcore.physics import twin as native

#: liftmon quantities with their SI unit. Outputs the analysis reads, the inputs it can drive,
#: and trip metadata an FMU may take as a parameter.
QUANTITY_UNITS = {
    "w_ref": "rad/s", "f_fric_c": "N", "tau": "N.m", "v_q": "V", "v_d": "V",
    "f_support": "N", "phi": "rad", "alpha": "rad/s2", "i_q": "A", "i_d": "A", "torque": "N.m",
    "a_cabin": "m/s2", "z_cabin": "m", "v_cabin": "m/s", "f_rope_cabin": "N", "f_rope_cw": "N", "z_cw": "m",
    "f_fric_cabin": "N", "f_fric_cw": "N", "f_coulomb_cabin": "N", "f_coulomb_cw": "N",
    "load_kg": "kg", "start_height_m": "m",
}
#: trip metadata (scalars) an FMU parameter can be set from; everything else is a log column
TRIP_SCALARS = ("load_kg", "start_height_m")
#: what the analysis needs from a twin: the counterweight friction (the EKF's virtual input) and
#: the cabin friction (the prediction the KPIs compare with), on the cabin height
ANALYSIS_OUTPUTS = ("f_fric_cabin", "f_fric_cw", "z_cabin")
#: further outputs a full twin provides (trip summaries, synthetic logs)
TWIN_OUTPUTS = ANALYSIS_OUTPUTS + ("f_rope_cabin", "a_cabin", "v_cabin")

#: unit -> (SI unit, factor to it). Dimensions are compared through the SI unit.
UNITS = {
    "N": ("N", 1.0), "kN": ("N", 1e3), "m": ("m", 1.0), "mm": ("m", 1e-3), "cm": ("m", 1e-2),
    "m/s": ("m/s", 1.0), "mm/s": ("m/s", 1e-3), "m/s2": ("m/s2", 1.0), "m/s^2": ("m/s2", 1.0),
    "rad": ("rad", 1.0), "deg": ("rad", math.pi / 180.0), "rad/s": ("rad/s", 1.0),
    "rpm": ("rad/s", 2.0 * math.pi / 60.0), "1/min": ("rad/s", 2.0 * math.pi / 60.0),
    "rad/s2": ("rad/s2", 1.0), "rad/s^2": ("rad/s2", 1.0), "A": ("A", 1.0), "V": ("V", 1.0),
    "N.m": ("N.m", 1.0), "N*m": ("N.m", 1.0), "Nm": ("N.m", 1.0), "kN.m": ("N.m", 1e3),
    "kg": ("kg", 1.0), "t": ("kg", 1e3),
}

METHOD_STAGES = {"ab2": 1, "midpoint": 2, "rk4": 4}
#: how far an FMU's start height may be from the trip's (m): an FMU that starts elsewhere
#: predicts friction at the wrong heights
START_HEIGHT_TOLERANCE = 0.01


class FMUImportError(ValueError):
    """The FMU or its mapping cannot be used (the message names what is wrong)."""


def _fmpy():
    try:
        import fmpy  # noqa: F401
    except ImportError:
        raise FMUImportError("importing FMUs needs fmpy: pip install 'liftmon[fmu]' (or pip install fmpy)") from None
    import fmpy
    return fmpy


def fmi_platform() -> str:
    """This machine's FMI 2.0 platform folder name (binaries/<platform>/)."""
    bits = "64" if sys.maxsize > 2 ** 32 else "32"
    if sys.platform.startswith("linux"):
        return "linux" + bits
    if sys.platform == "darwin":
        return "darwin" + bits
    if sys.platform.startswith("win"):
        return "win" + bits
    return sys.platform + bits


def _shared_suffix() -> str:
    return {"linux": ".so", "darwin": ".dylib", "win": ".dll"}.get(fmi_platform()[:-2].rstrip("0123456789"), ".so")


# --- mapping ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Entry:
    variable: str
    unit: str | None = None


@dataclass(frozen=True)
class VariableMapping:
    """FMU variables against liftmon quantities (see ``mapping.schema.json``)."""

    inputs: dict[str, Entry] = field(default_factory=dict)
    outputs: dict[str, Entry] = field(default_factory=dict)
    parameters: dict[str, float] = field(default_factory=dict)
    kind: str | None = None
    method: str | None = None
    step: float | None = None
    source: str = "(default: FMU names that are liftmon quantities)"


def mapping_schema() -> dict:
    return json.loads(resources.files(__package__).joinpath("mapping.schema.json").read_text(encoding="utf-8"))


def load_mapping(spec: str | os.PathLike | Mapping[str, Any], source: str | None = None) -> VariableMapping:
    """A mapping from a JSON file or an already parsed dict, validated against the schema."""
    import jsonschema

    if isinstance(spec, (str, os.PathLike)):
        source = str(spec)
        try:
            data = json.loads(Path(spec).read_text(encoding="utf-8"))
        except OSError as exc:
            raise FMUImportError(f"cannot read mapping {source}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise FMUImportError(f"mapping {source} is not JSON: {exc}") from None
    else:
        data = dict(spec)
    source = source or "(mapping)"
    errors = sorted(jsonschema.Draft202012Validator(mapping_schema()).iter_errors(data), key=lambda e: list(e.path))
    if errors:
        e = errors[0]
        where = "/".join(str(p) for p in e.absolute_path) or "(top level)"
        raise FMUImportError(f"mapping {source} does not follow the schema at {where}: {e.message}")

    def entries(section):
        out = {}
        for k, v in (data.get(section) or {}).items():
            out[k] = Entry(v) if isinstance(v, str) else Entry(v["variable"], v.get("unit"))
        return out

    solver = data.get("solver") or {}
    return VariableMapping(inputs=entries("inputs"), outputs=entries("outputs"),
                   parameters={k: float(v) for k, v in (data.get("parameters") or {}).items()},
                   kind=data.get("kind"), method=solver.get("method"), step=solver.get("step"), source=source)


# --- the FMU package ---------------------------------------------------------------------------------

@dataclass
class FMUPackage:
    """An opened FMU: its model description, where it is unpacked, the kinds it offers here."""

    path: Path
    md: Any  # fmpy.model_description.ModelDescription
    unzipdir: Path
    kinds: tuple[str, ...]
    _tmp: tempfile.TemporaryDirectory | None = None

    def identifier(self, kind: str) -> str:
        return (self.md.modelExchange if kind == "me" else self.md.coSimulation).modelIdentifier

    def variable(self, name: str):
        for v in self.md.modelVariables:
            if v.name == name:
                return v
        return None

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def open_fmu(path: str | os.PathLike) -> FMUPackage:
    """Check and unpack an FMU: a sound zip, an FMI 2.0 modelDescription, a binary for this platform."""
    fmpy = _fmpy()
    from fmpy import read_model_description

    path = Path(path)
    if not path.is_file():
        raise FMUImportError(f"FMU {path} does not exist")
    if not zipfile.is_zipfile(path):
        raise FMUImportError(f"{path} is not an FMU: not a zip archive (corrupt or truncated?)")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise FMUImportError(f"{path} is a damaged zip archive: {exc}") from None
    if bad is not None:
        raise FMUImportError(f"{path} is a damaged zip archive: member {bad} fails its CRC check")
    if "modelDescription.xml" not in names:
        raise FMUImportError(f"{path} is not an FMU: no modelDescription.xml in the archive")
    try:  # the version first: fmpy parses other versions' descriptions differently, or not at all
        from xml.etree import ElementTree as ET
        with zipfile.ZipFile(path) as zf:
            version = ET.fromstring(zf.read("modelDescription.xml")).get("fmiVersion")
    except ET.ParseError as exc:
        raise FMUImportError(f"{path}: modelDescription.xml is not well-formed XML: {exc}") from None
    if version != "2.0":
        raise FMUImportError(f"{path} is an FMI {version} FMU; liftmon imports FMI 2.0 only")
    try:
        md = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises plain Exceptions for unparseable descriptions
        raise FMUImportError(f"{path}: modelDescription.xml cannot be read: {exc}") from None
    if md.fmiVersion != "2.0":
        raise FMUImportError(f"{path} is an FMI {md.fmiVersion} FMU; liftmon imports FMI 2.0 only")
    plat = fmi_platform()
    kinds = []
    missing = []
    for kind, part in (("me", md.modelExchange), ("cs", md.coSimulation)):
        if part is None:
            continue
        binary = f"binaries/{plat}/{part.modelIdentifier}{_shared_suffix()}"
        (kinds if binary in names else missing).append(kind if binary in names else binary)
    if not kinds:
        have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        raise FMUImportError(f"{path} has no binary for this platform ({plat}): expected "
                             f"{', '.join(missing) or 'a ModelExchange or CoSimulation element'}; "
                             f"it has binaries for {', '.join(have) or 'no platform'}")
    tmp = tempfile.TemporaryDirectory(prefix="liftmon-fmu-")
    try:
        unzipdir = Path(fmpy.extract(str(path), unzipdir=tmp.name))
    except Exception as exc:
        tmp.cleanup()
        raise FMUImportError(f"{path} cannot be unpacked: {exc}") from None
    return FMUPackage(path, md, unzipdir, tuple(kinds), tmp)


# --- binding the mapping to the FMU ---------------------------------------------------------------------

@dataclass(frozen=True)
class Bound:
    quantity: str
    name: str  # FMU variable
    vr: int
    causality: str
    factor: float  # FMU unit -> liftmon (SI) unit


def _factor(quantity: str, var, entry: Entry, where: str) -> float:
    declared = var.unit or (var.declaredType.unit if getattr(var, "declaredType", None) is not None else None)
    unit = entry.unit or declared
    if entry.unit and declared and entry.unit != declared:
        raise FMUImportError(f"unit mismatch for {where}: the mapping says {entry.unit!r} for FMU variable "
                             f"{var.name!r}, the FMU declares {declared!r}")
    want = QUANTITY_UNITS.get(quantity)
    if unit is None:
        return 1.0  # nothing declared anywhere: taken to be liftmon's unit
    if unit not in UNITS:
        raise FMUImportError(f"unit {unit!r} of FMU variable {var.name!r} ({where}) is not one liftmon knows "
                             f"({', '.join(sorted(UNITS))})")
    si, factor = UNITS[unit]
    if want is not None and si != want:
        raise FMUImportError(f"unit mismatch for {where}: liftmon's {quantity} is in {want}, FMU variable "
                             f"{var.name!r} is in {unit!r}")
    return factor


def default_mapping(md) -> VariableMapping:
    """FMU inputs and outputs whose names are liftmon quantities, each to itself."""
    ins = {v.name: Entry(v.name) for v in md.modelVariables if v.causality == "input" and v.name in QUANTITY_UNITS}
    outs = {v.name: Entry(v.name) for v in md.modelVariables if v.causality == "output" and v.name in QUANTITY_UNITS}
    return VariableMapping(inputs=ins, outputs=outs)


def bind(pkg: FMUPackage, mapping: VariableMapping) -> tuple[list[Bound], list[Bound], list[tuple[Any, float]]]:
    """Inputs, outputs and parameters of the mapping resolved against the FMU (or a clear error)."""
    def lookup(name, section, key):
        var = pkg.variable(name)
        if var is None:
            pool = [v.name for v in pkg.md.modelVariables
                    if v.causality == {"inputs": "input", "outputs": "output"}.get(section, "parameter")][:12]
            raise FMUImportError(f"mapping {mapping.source} names FMU variable {name!r} for {section[:-1]} {key!r}, "
                                 f"but the FMU has no such variable (its {section}: {', '.join(pool) or 'none'})")
        if var.type != "Real":
            raise FMUImportError(f"FMU variable {name!r} ({section[:-1]} {key!r}) is of type {var.type}; "
                                 f"liftmon exchanges Real variables only")
        return var

    inputs: list[Bound] = []
    for q, e in mapping.inputs.items():
        var = lookup(e.variable, "inputs", q)
        if var.causality not in ("input", "parameter"):
            raise FMUImportError(f"FMU variable {var.name!r} mapped to input {q!r} has causality "
                                 f"{var.causality!r}: it must be an input (driven every stage) or a parameter (set once)")
        if var.causality == "parameter" and q not in TRIP_SCALARS:
            raise FMUImportError(f"FMU variable {var.name!r} is a parameter but {q!r} is a trip-log signal; "
                                 f"a parameter can only take trip metadata ({', '.join(TRIP_SCALARS)})")
        inputs.append(Bound(q, var.name, var.valueReference, var.causality, _factor(q, var, e, f"input {q!r}")))
    outputs: list[Bound] = []
    for q, e in mapping.outputs.items():
        var = lookup(e.variable, "outputs", q)
        if var.causality not in ("output", "local"):
            raise FMUImportError(f"FMU variable {var.name!r} mapped to output {q!r} has causality {var.causality!r}")
        outputs.append(Bound(q, var.name, var.valueReference, var.causality, _factor(q, var, e, f"output {q!r}")))
    params = []
    for name, value in mapping.parameters.items():
        var = lookup(name, "parameters", name)
        if var.causality != "parameter" or var.variability not in ("fixed", "tunable"):
            raise FMUImportError(f"mapping sets {name!r}, which is not a parameter of the FMU "
                                 f"(causality {var.causality!r}, variability {var.variability!r})")
        params.append((var, value))
    declared = {b.name for b in inputs}
    undriven = [v.name for v in pkg.md.modelVariables if v.causality == "input" and v.name not in declared]
    if undriven:
        raise FMUImportError(f"the FMU's input(s) {', '.join(undriven)} are not in mapping {mapping.source}: "
                             f"say which trip signal drives each")
    return inputs, outputs, params


# --- running ---------------------------------------------------------------------------------------------

class _Log:
    """Collects the FMU's log messages (they go into error messages)."""

    def __init__(self):
        self.messages: list[str] = []

    def __call__(self, env, instance, status, category, message):
        text = message.decode("utf-8", "replace") if isinstance(message, bytes) else str(message)
        self.messages.append(text)
        del self.messages[:-20]


def _callbacks(log: _Log):
    from fmpy.fmi2 import (
        calloc,
        fmi2CallbackAllocateMemoryTYPE,
        fmi2CallbackFreeMemoryTYPE,
        fmi2CallbackFunctions,
        fmi2CallbackLoggerTYPE,
        free,
    )
    cb = fmi2CallbackFunctions()
    cb.logger = fmi2CallbackLoggerTYPE(log)
    cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    try:
        from fmpy.logging import addLoggerProxy
        addLoggerProxy(ctypes.byref(cb))
    except Exception:
        pass
    return cb


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _vrs(vrs) -> ctypes.Array:
    return (ctypes.c_uint32 * max(1, len(vrs)))(*vrs)


class _Raw:
    """The FMU's fmi2 functions as ctypes calls with the status checked here: fmpy's wrappers
    (logging hooks, per-call checks) cost more than the work in a small model's call."""

    def __init__(self, fmu):
        self._fmu = fmu

    def __getattr__(self, name):
        f = self._fmu._functions[name]

        def call(*args):
            status = f(*args)
            if status > 1:  # worse than fmi2Warning
                from fmpy.fmi1 import FMICallException
                raise FMICallException(function=name, status=status)
            return status
        setattr(self, name, call)
        return call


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
        self.log = _Log()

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

    def _instantiate(self, kind: str, scalars: dict[str, float], t0: float):
        from fmpy.fmi2 import FMU2Model, FMU2Slave

        cls = FMU2Model if kind == "me" else FMU2Slave
        fmu = cls(guid=self.md.guid, unzipDirectory=str(self.pkg.unzipdir),
                  modelIdentifier=self.pkg.identifier(kind), instanceName="liftmon-twin")
        self._callbacks = _callbacks(self.log)
        fmu.instantiate(callbacks=self._callbacks)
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
            self._free(fmu)
            raise
        return fmu

    @staticmethod
    def _free(fmu) -> None:
        try:
            fmu.terminate()
        except Exception:
            pass
        try:
            fmu.freeInstance()
        except Exception:
            pass

    def _fail(self, what: str, exc: Exception) -> FMUImportError:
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
        U = []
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
            U.append(a / b.factor)
        if n is None:
            n = int(next(iter(signals.values())).size) if signals else 0
        if n < 2:
            raise ValueError("a trip needs at least 2 samples")
        U = np.ascontiguousarray(np.array(U).T if U else np.zeros((n, 0)))
        scalars = {"load_kg": load_kg, "start_height_m": start_height}
        t = np.arange(n) / rate_hz
        if self.kind == "me":
            Y, info, X = self._run_me(U, series, rate_hz, scalars)
        else:
            Y, info = self._run_cs(U, series, rate_hz, scalars)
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

    def _run_cs(self, U, series, rate_hz, scalars):
        fmu = self._instantiate("cs", scalars, 0.0)
        n, nu = U.shape
        dt = 1.0 / rate_hz
        out_vr = _vrs([b.vr for b in self.outputs])
        in_vr = _vrs([b.vr for b in series])
        ny = len(self.outputs)
        Y = np.empty((n, ny))
        y = np.empty(max(ny, 1))
        u = np.empty(max(nu, 1))
        du = np.empty(max(nu, 1))
        order = (ctypes.c_int32 * max(nu, 1))(*([1] * max(nu, 1)))
        interpolate = bool(self.md.coSimulation.canInterpolateInputs) and nu > 0
        c = fmu.component
        fmu = _Raw(fmu)
        k = 0
        pu, pdu, py = _ptr(u), _ptr(du), _ptr(y)
        set_real, set_der, do_step, get_real = (fmu.fmi2SetReal, fmu.fmi2SetRealInputDerivatives, fmu.fmi2DoStep,
                                                fmu.fmi2GetReal)
        slopes = np.diff(U, axis=0) * rate_hz if nu else U
        try:
            if nu:
                u[:nu] = U[0]
                set_real(c, in_vr, nu, pu)
            if ny:
                get_real(c, out_vr, ny, py)
            Y[0] = y[:ny]
            for k in range(n - 1):
                if nu:
                    u[:nu] = U[k]
                    set_real(c, in_vr, nu, pu)
                    if interpolate:
                        du[:nu] = slopes[k]
                        set_der(c, in_vr, nu, order, pdu)
                do_step(c, k * dt, dt, 1)
                if ny:
                    get_real(c, out_vr, ny, py)
                Y[k + 1] = y[:ny]
        except FMUImportError:
            raise
        except Exception as exc:
            raise self._fail(f"at t = {k * dt if n > 1 else 0.0:.4g} s (Co-Simulation)", exc) from None
        finally:
            self._free(fmu._fmu)
        # the FMU steps internally as it likes: what liftmon knows is its communication rate
        return Y, {"interpolated_inputs": interpolate, "internal_rate_hz": rate_hz}

    def _jacobian(self, fmu, x, nx) -> np.ndarray:
        """df/dx at the FMU's current point: directional derivatives if provided, else differences."""
        md = self.md
        c = fmu.component
        J = np.empty((nx, nx))
        ders = md.derivatives
        if md.modelExchange.providesDirectionalDerivative:
            unknown = _vrs([d.variable.valueReference for d in ders])
            seed = np.zeros(1)
            seed[0] = 1.0
            col = np.empty(nx)
            for j, d in enumerate(ders):
                known = _vrs([d.variable.derivative.valueReference])
                fmu.fmi2GetDirectionalDerivative(c, unknown, nx, known, 1, _ptr(seed), _ptr(col))
                J[:, j] = col
            return J
        f0 = np.empty(nx)
        f1 = np.empty(nx)
        nominal = np.ones(nx)
        try:
            fmu.fmi2GetNominalsOfContinuousStates(c, _ptr(nominal), nx)
        except Exception:
            pass
        fmu.fmi2SetContinuousStates(c, _ptr(x), nx)
        fmu.fmi2GetDerivatives(c, _ptr(f0), nx)
        xp = x.copy()
        for j in range(nx):
            h = 1e-7 * max(abs(x[j]), abs(nominal[j]), 1e-6)
            xp[j] = x[j] + h
            fmu.fmi2SetContinuousStates(c, _ptr(xp), nx)
            fmu.fmi2GetDerivatives(c, _ptr(f1), nx)
            J[:, j] = (f1 - f0) / h
            xp[j] = x[j]
        fmu.fmi2SetContinuousStates(c, _ptr(x), nx)
        return J

    def _me_steps(self, fmu, x, nx, rate_hz) -> tuple[str, int, np.ndarray | None]:
        """Integration method and internal steps per sample (module docstring)."""
        method = self.mapping.method
        eig = None
        if self.mapping.step is not None:
            n_sub = max(1, int(math.ceil((1.0 / rate_hz) / self.mapping.step - 1e-9)))
            return method or native.METHOD, n_sub, None
        if nx == 0:
            return method or native.METHOD, 1, None
        eig = np.linalg.eigvals(self._jacobian(fmu, x, nx))
        if not np.all(np.isfinite(eig)):
            raise FMUImportError("the FMU's Jacobian at its start is not finite: cannot choose a step "
                                 "(give solver.step in the mapping)")
        scale = max(1.0, float(np.max(np.abs(eig))))
        eig = np.where(np.abs(eig) < 1e-9 * scale, 0.0, eig)  # integrators (positions): exactly 0
        if not np.any(eig):  # nothing but integrators: the twin's floor on the internal rate
            return method or native.METHOD, native.substeps(rate_hz, 1e-300), eig
        if method is not None:
            candidates = [method]
        else:  # the native twin's AB2 if some step makes it stable; undamped modes need RK4
            candidates = [native.METHOD, "rk4"]
        for m in candidates:
            try:
                return m, native.twin_substeps(rate_hz, eig, m), eig
            except RuntimeError:
                continue
        # a growing mode: no step is stable; resolve the others and let the model grow
        m = candidates[-1]
        return m, native.twin_substeps(rate_hz, eig[eig.real <= 0] if np.any(eig.real <= 0) else np.zeros(1), m), eig

    def _run_me(self, U, series, rate_hz, scalars):
        fmu = self._instantiate("me", scalars, 0.0)
        md = self.md
        c = fmu.component
        n, nu = U.shape
        nx = md.numberOfContinuousStates
        nz = md.numberOfEventIndicators
        dt = 1.0 / rate_hz
        in_vr = _vrs([b.vr for b in series])
        out_vr = _vrs([b.vr for b in self.outputs])
        ny = len(self.outputs)
        from fmpy.fmi2 import fmi2EventInfo, fmi2True

        info_ev = fmi2EventInfo()
        enter_event = ctypes.c_int(0)
        terminate = ctypes.c_int(0)
        x = np.empty(max(nx, 1))  # (one element if there are no states: C arrays are never empty)
        xt = np.empty_like(x)
        k1, k2, k3, k4, f_prev = (np.empty_like(x) for _ in range(5))
        u = np.empty(max(nu, 1))
        y = np.empty(max(ny, 1))
        z = np.empty(max(nz, 1))
        z_prev = np.empty_like(z)
        Y = np.empty((n, ny))
        X = np.empty((n, nx))
        events = 0

        def event_iteration(enter=True):
            if enter:  # (after initialization an FMU is in event mode already)
                fmu.fmi2EnterEventMode(c)
            info_ev.newDiscreteStatesNeeded = fmi2True
            while info_ev.newDiscreteStatesNeeded:
                fmu.fmi2NewDiscreteStates(c, ctypes.byref(info_ev))
                if info_ev.terminateSimulation:
                    raise FMUImportError("the FMU asked to terminate the simulation")
            fmu.fmi2EnterContinuousTimeMode(c)
            if nx:
                fmu.fmi2GetContinuousStates(c, _ptr(x), nx)

        def set_u(kk, a):
            if nu:
                u[:nu] = U[kk] + (U[kk + 1] - U[kk]) * a if a else U[kk]
                fmu.fmi2SetReal(c, in_vr, nu, _ptr(u))

        k = 0
        try:
            set_u(0, 0.0)
            event_iteration(enter=False)
            next_time = info_ev.nextEventTime if info_ev.nextEventTimeDefined else math.inf
            if nx:
                fmu.fmi2GetContinuousStates(c, _ptr(x), nx)
            method, n_sub, eig = self._me_steps(fmu, x[:nx].copy(), nx, rate_hz)
            fmu = _Raw(fmu)
            stages = METHOD_STAGES[method]
            h = dt / n_sub
            if nz:
                fmu.fmi2GetEventIndicators(c, _ptr(z_prev), nz)
            if ny:
                fmu.fmi2GetReal(c, out_vr, ny, _ptr(y))
            Y[0] = y[:ny]
            X[0] = x[:nx]
            first = True
            # without event indicators, time events or a need for completedIntegratorStep, the
            # end of a step is the start of the next (same time, input and states): the FMU is
            # told so only when something reads it there (the outputs at a sample)
            quiet = bool(md.modelExchange.completedIntegratorStepNotNeeded) and nz == 0
            px, pxt, pk1, pk2, pk3, pk4 = (_ptr(a) for a in (x, xt, k1, k2, k3, k4))
            set_time, set_x, get_dx = fmu.fmi2SetTime, fmu.fmi2SetContinuousStates, fmu.fmi2GetDerivatives

            def f(tt, pin, pout):  # f(t, x) into pout, through prepared pointers
                set_time(c, tt)
                set_x(c, pin, nx)
                get_dx(c, pout, nx)

            for k in range(n - 1):
                for s in range(n_sub):
                    t0 = k * dt + s * h
                    if nx:
                        set_u(k, s / n_sub)
                        f(t0, px, pk1)
                        if stages == 1 and not first:
                            x += h * (1.5 * k1 - 0.5 * f_prev)
                            f_prev[:] = k1
                        else:
                            np.multiply(k1, 0.5 * h, out=xt)
                            xt += x
                            set_u(k, (s + 0.5) / n_sub)
                            f(t0 + 0.5 * h, pxt, pk2)
                            if stages <= 2:
                                f_prev[:] = k1
                                x += h * k2
                            else:
                                np.multiply(k2, 0.5 * h, out=xt)
                                xt += x
                                f(t0 + 0.5 * h, pxt, pk3)
                                np.multiply(k3, h, out=xt)
                                xt += x
                                set_u(k, (s + 1.0) / n_sub)
                                f(t0 + h, pxt, pk4)
                                x += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                        first = False
                    t1 = t0 + h
                    if quiet and t1 < next_time - 1e-12 and s + 1 < n_sub:
                        continue
                    fmu.fmi2SetTime(c, t1)
                    set_u(k, (s + 1.0) / n_sub) if s + 1 < n_sub else set_u(k + 1, 0.0)
                    if nx:
                        set_x(c, px, nx)
                    if quiet and t1 < next_time - 1e-12:
                        continue
                    fmu.fmi2CompletedIntegratorStep(c, fmi2True, ctypes.byref(enter_event), ctypes.byref(terminate))
                    if terminate.value:
                        raise FMUImportError(f"the FMU asked to terminate the simulation at t = {t1:.4g} s")
                    crossed = False
                    if nz:
                        fmu.fmi2GetEventIndicators(c, _ptr(z), nz)
                        crossed = bool(np.any(np.signbit(z[:nz]) != np.signbit(z_prev[:nz])))
                    if crossed or enter_event.value or t1 >= next_time - 1e-12:
                        event_iteration()  # state and time events, located to the step's end
                        events += 1
                        first = True  # AB2's history is void across an event
                        next_time = info_ev.nextEventTime if info_ev.nextEventTimeDefined else math.inf
                        if nz:
                            fmu.fmi2GetEventIndicators(c, _ptr(z), nz)
                    if nz:
                        z_prev[:nz] = z[:nz]
                if ny:
                    fmu.fmi2GetReal(c, out_vr, ny, _ptr(y))
                Y[k + 1] = y[:ny]
                X[k + 1] = x[:nx]
                if nx and not np.all(np.isfinite(x[:nx])):
                    raise FMUImportError(f"the FMU's states stopped being finite at t = {(k + 1) * dt:.4g} s "
                                         f"(step {h:.3g} s by {method}; give a smaller solver.step)")
        except FMUImportError:
            raise
        except Exception as exc:
            raise self._fail(f"at t = {k * dt:.4g} s (Model Exchange)", exc) from None
        finally:
            self._free(fmu._fmu if isinstance(fmu, _Raw) else fmu)
        names = tuple(d.variable.derivative.name for d in md.derivatives)
        return Y, {"method": method, "n_sub": n_sub, "internal_rate_hz": rate_hz * n_sub, "events": events,
                   "eigenvalues": eig, "state_names": names}, X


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
    _fmpy()
    from fmpy.validation import validate_fmu
    return list(validate_fmu(str(path)))


def _reply_channel():
    """In the sandboxed child: the caller's reply channel (the original stdout), with fd 1 sent to
    stderr, so that whatever the FMU's code prints cannot corrupt the reply."""
    sys.stdout.flush()
    reply = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    return reply


def _smoke_signals(ft: FMUTwin, seconds: float, rate: float) -> tuple[dict[str, np.ndarray], dict[str, float | None]]:
    """The smoke run's inputs: a gentle speed reference ramp (0 -> 1 rad/s -> 0, the start of any
    ride) for ``w_ref``, zeros for other inputs, and the parameters' own start values for trip
    metadata. The ramp is there even when no input takes it: it gives the run its length."""
    n = int(round(seconds * rate)) + 1
    tt = np.arange(n) / rate
    w = np.interp(tt, [0.0, seconds / 3, 2 * seconds / 3, seconds], [0.0, 1.0, 1.0, 0.0])
    signals = {"w_ref": w, **{b.quantity: np.zeros(n) for b in ft.inputs if b.quantity != "w_ref"}}
    scalars: dict[str, float | None] = {q: None for q in TRIP_SCALARS}
    for b in ft.inputs:
        var = ft.pkg.variable(b.name)
        if b.causality == "parameter" and var.start is not None:
            scalars[b.quantity] = float(var.start) * b.factor
    return signals, scalars


def _smoke(ft: FMUTwin, seconds: float, rate: float) -> dict:
    signals, scalars = _smoke_signals(ft, seconds, rate)
    res = ft.run(signals, rate, load_kg=scalars["load_kg"], start_height=scalars["start_height_m"])
    out = {q: {"first": float(v[0]), "last": float(v[-1]), "finite": bool(np.all(np.isfinite(v)))}
           for q, v in res.outputs.items()}
    return {"ok": True, "outputs": out, "kind": ft.kind,
            "info": {k: v for k, v in res.info.items() if isinstance(v, (int, float, str))}}


def _smoke_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`smoke_run`: run the FMU over a short ride, print a JSON summary."""
    path, mapping, kind, seconds, rate = argv[0], argv[1] or None, argv[2] or None, float(argv[3]), float(argv[4])
    reply = _reply_channel()
    with FMUTwin(path, mapping, kind) as ft:
        data = _smoke(ft, seconds, rate)
    reply.write((json.dumps(data) + "\n").encode())
    reply.close()
    return 0


def _check_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`check`: open and bind (a line ``{"describe": ...}``), fmpy's
    validation (``{"validation": [...]}``), then the smoke run (``{"smoke": ...}``), each line
    flushed as soon as it is known, so that a crash in the smoke run still reports the rest."""
    path, mapping, kind, seconds, rate = argv[0], argv[1] or None, argv[2] or None, float(argv[3]), float(argv[4])
    reply = _reply_channel()

    def say(**line):
        reply.write((json.dumps(line) + "\n").encode())
        reply.flush()

    try:
        ft = FMUTwin(path, mapping, kind)
    except FMUImportError as exc:
        say(error=str(exc))
        return 0
    with ft:
        d = describe(ft)
        d["fmu"] = None  # the path inside the sandbox means nothing to the caller
        d["mapping_source"] = ft.mapping.source
        say(describe=d)
        say(validation=validate(path))
        say(smoke=_smoke(ft, seconds, rate))
    reply.close()
    return 0


@dataclass(frozen=True)
class SmokeResult:
    ok: bool
    message: str
    outputs: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


_SIGNALS = {"SIGSEGV": "crashed (segmentation fault)", "SIGABRT": "aborted", "SIGBUS": "crashed (bus error)",
            "SIGFPE": "crashed (floating-point exception)", "SIGKILL": "was killed (memory limit?)",
            "SIGXCPU": "used up its CPU time limit", "SIGXFSZ": "tried to write a file beyond the size limit",
            "SIGSYS": "made a system call of another architecture"}


def _files(path, mapping) -> tuple[dict[str, str], str, str]:
    """The FMU (and its mapping) as sandbox inputs: the files and the paths the child sees."""
    files = {"twin.fmu": str(path)}
    inside_mapping = ""
    if mapping:
        files["mapping.json"] = str(mapping)
        inside_mapping = sandbox.inside("mapping.json")
    return files, sandbox.inside("twin.fmu"), inside_mapping


def _child(args: list[str], what: str, timeout_s: float, memory_mb: int, *, files: dict[str, str],
           stdin: bytes | None = None, unsandboxed: bool = False) -> tuple[bytes | None, str, str]:
    """Run ``python -m liftcore.fmi.importer ARGS`` in the sandbox (:mod:`liftcore.fmi.sandbox`) with
    an address-space and a wall-time limit. Returns (stdout, "") on success, else (stdout or None, a
    message naming the failure: crash and signal, hang, a limit, or the child's last error line, and
    the child's stderr: what the FMU itself wrote, its last 64 kB).
    :class:`~liftcore.fmi.sandbox.SandboxUnavailable` when the sandbox cannot start here."""
    limits = sandbox.Limits(timeout_s=timeout_s, memory_mb=memory_mb)
    try:
        done = sandbox.run_python("liftcore.fmi.importer", args, files=files, stdin=stdin, limits=limits,
                                  unsandboxed=unsandboxed)
    except FileNotFoundError as exc:
        raise FMUImportError(f"no such file: {exc}") from None
    out, err = done.stdout, done.stderr.decode(errors="replace")
    if done.stopped == "timeout":
        return out or None, (f"the FMU did not finish {what} within {timeout_s:g} s of wall time (hung?); "
                             f"the run was killed"), err
    if done.stopped == "output":
        return None, f"the FMU wrote more than {limits.output_mb} MB of output in {what}; the run was killed", err
    if done.signal is not None:
        sig = signal.Signals(done.signal).name
        return out or None, f"the FMU {_SIGNALS.get(sig, 'died of ' + sig)} in {what} ({sig})", err
    if done.returncode != 0:
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        msg = lines[-1] if lines else f"exit status {done.returncode}"
        if "MemoryError" in err or "Cannot allocate memory" in err or "std::bad_alloc" in err:
            msg = f"the FMU exceeded the {memory_mb} MB memory limit in {what} ({msg})"
        if done.returncode == 1 and lines and lines[0].startswith("bwrap:"):
            msg = f"the FMU sandbox could not start: {msg}"
        return out or None, msg.removeprefix("liftcore.fmi.importer.FMUImportError: "), err
    return out, "", err


def _smoke_result(data: dict, seconds: float) -> SmokeResult:
    bad = [q for q, v in data["outputs"].items() if not v["finite"]]
    if bad:
        return SmokeResult(False, f"the smoke run gave non-finite outputs: {', '.join(bad)}", data["outputs"],
                           data["info"])
    return SmokeResult(True, f"{seconds:g} s smoke run ({data['kind']}) completed", data["outputs"], data["info"])


def smoke_run(path: str | os.PathLike, mapping: str | os.PathLike | None = None, kind: str | None = None, *,
              seconds: float = 0.5, rate_hz: float = 1000.0, timeout_s: float = 60.0,
              memory_mb: int = 2048, unsandboxed: bool = False) -> SmokeResult:
    """Run the FMU for ``seconds`` in the sandbox, limited to ``timeout_s`` wall time and
    ``memory_mb`` of address space: a segfault, an abort, a hang or a leak ends the child, not the caller."""
    files, fmu, mp = _files(path, mapping)
    out, problem, _ = _child(["smoke", fmu, mp, str(kind or ""), repr(float(seconds)), repr(float(rate_hz))],
                          f"a {seconds:g} s smoke run", timeout_s, memory_mb, files=files, unsandboxed=unsandboxed)
    if problem:
        return SmokeResult(False, problem)
    last = out.strip().splitlines()[-1] if out.strip() else b""
    try:
        data = json.loads(last)
    except json.JSONDecodeError:
        return SmokeResult(False, f"the smoke run printed no result (last line {last[:200]!r})")
    return _smoke_result(data, seconds)


@dataclass(frozen=True)
class CheckResult:
    """What :func:`check` found: ``error`` when the FMU or its mapping cannot be opened at all; else
    its description (:func:`describe`), fmpy's validation problems and the smoke run's verdict."""

    error: str | None
    description: dict = field(default_factory=dict)
    problems: tuple[str, ...] = ()
    smoke: SmokeResult | None = None
    log: str = ""  # what the FMU wrote on stdout and stderr (its last 64 kB)

    def reasons(self) -> list[str]:
        """Why the FMU is not usable as the twin of a trip (empty: it is)."""
        if self.error:
            return [self.error]
        d = self.description
        out = []
        if self.problems:
            out.append(f"its modelDescription has {len(self.problems)} problem(s) (fmpy validation): "
                       + "; ".join(self.problems[:5]))
        if d.get("missing_for_analysis"):
            out.append(f"it gives no {', '.join(d['missing_for_analysis'])}, which the trip analysis needs "
                       f"(map them in the mapping)")
        if self.smoke is not None and not self.smoke.ok:
            out.append(f"its smoke run failed: {self.smoke.message}")
        return out

    @property
    def usable(self) -> bool:
        return not self.reasons()


def check(path: str | os.PathLike, mapping: str | os.PathLike | None = None, kind: str | None = None, *,
          seconds: float = 0.5, rate_hz: float = 1000.0, timeout_s: float = 60.0, memory_mb: int = 2048,
          unsandboxed: bool = False) -> CheckResult:
    """Every check of an FMU as a twin, in one sandboxed run: it opens as FMI 2.0 with a binary for
    this platform, the mapping binds, fmpy's validation, the analysis' outputs, a smoke run. The
    caller never unpacks or loads the FMU itself."""
    files, fmu, mp = _files(path, mapping)
    out, problem, log = _child(["check", fmu, mp, str(kind or ""), repr(float(seconds)), repr(float(rate_hz))],
                          f"its {seconds:g} s check run", timeout_s, memory_mb, files=files,
                          unsandboxed=unsandboxed)
    lines = {}
    for raw in (out or b"").splitlines():
        try:
            lines.update(json.loads(raw))
        except (json.JSONDecodeError, TypeError, ValueError):
            continue
    if "error" in lines:
        return CheckResult(lines["error"], log=log)
    if "describe" not in lines:
        return CheckResult(problem or "the check printed no result", log=log)
    if "validation" not in lines:
        return CheckResult(f"the FMU failed its validation: {problem or 'no result'}", lines["describe"], log=log)
    smoke = SmokeResult(False, problem or "the smoke run printed no result")
    if "smoke" in lines and not problem:
        smoke = _smoke_result(lines["smoke"], seconds)
    return CheckResult(None, lines["describe"], tuple(lines["validation"]), smoke, log)


def run_isolated(path: str | os.PathLike, mapping: str | os.PathLike | None, signals: Mapping[str, np.ndarray],
                 rate_hz: float, *, load_kg: float | None = None, start_height: float | None = None,
                 kind: str | None = None, params=None, timeout_s: float = 300.0,
                 memory_mb: int = 2048, unsandboxed: bool = False, load_offset=(0.0, 0.0)) -> native.TwinResult:
    """:meth:`FMUTwin.run` in the sandbox with a wall-time and memory limit (the service's way to
    run a tenant's FMU: a crash, hang or leak fails this trip with a message, nothing else). The
    trip goes in on the child's stdin, the outputs come back on its stdout."""
    args = {"kind": kind, "rate_hz": rate_hz, "load_kg": load_kg,
            "start_height": start_height}
    buf = io.BytesIO()
    np.savez(buf, __args__=np.array(json.dumps(args)), **{f"in:{k}": np.asarray(v, float) for k, v in signals.items()})
    files, fmu, mp = _files(path, mapping)
    out, problem, _ = _child(["run", fmu, mp], f"a {len(next(iter(signals.values())))}-sample trip", timeout_s, memory_mb,
                          files=files, stdin=buf.getvalue(), unsandboxed=unsandboxed)
    if problem:
        raise FMUImportError(problem)
    try:
        with np.load(io.BytesIO(out), allow_pickle=False) as z:
            outputs = {k.removeprefix("out:"): z[k].copy() for k in z.files if k.startswith("out:")}
            info = json.loads(str(z["__info__"]))
            states = z["__states__"].copy()
    except (ValueError, OSError, KeyError, zipfile.BadZipFile) as exc:
        raise FMUImportError(f"the FMU's run gave no readable result ({exc})") from None
    n = next(iter(outputs.values())).size if outputs else len(next(iter(signals.values())))
    return native.TwinResult(
        t=np.arange(n) / rate_hz, w_ref=np.asarray(signals.get("w_ref", np.zeros(n)), float), states=states,
        outputs=outputs, state_names=tuple(info.pop("state_names", ())), params=params, rails=None,
        load_kg=float(load_kg or 0.0), load_offset=tuple(load_offset), rate_hz=rate_hz,
        internal_rate_hz=float(info.get("internal_rate_hz", rate_hz)), info=info)


def _run_main(argv: list[str]) -> int:
    """Sandboxed child of :func:`run_isolated`: the request on stdin, the reply (npz) on stdout."""
    reply = _reply_channel()
    request = sys.stdin.buffer.read()
    with np.load(io.BytesIO(request), allow_pickle=False) as z:
        args = json.loads(str(z["__args__"]))
        signals = {k.removeprefix("in:"): z[k].copy() for k in z.files if k.startswith("in:")}
    with FMUTwin(argv[0], argv[1] or None, args["kind"]) as ft:
        res = ft.run(signals, args["rate_hz"], load_kg=args["load_kg"], start_height=args["start_height"])
    info = {k: v for k, v in res.info.items() if isinstance(v, (int, float, str, bool))}
    info["state_names"] = list(res.state_names)
    buf = io.BytesIO()
    np.savez(buf, __info__=np.array(json.dumps(info)), __states__=res.states,
             **{f"out:{k}": v for k, v in res.outputs.items()})
    reply.write(buf.getvalue())
    reply.close()
    return 0


def twin_for_log_isolated(log, params, path, mapping=None, **limits) -> native.TwinResult:
    """:func:`twin_for_log` through :func:`run_isolated`."""
    from liftcore.estimation.ekf import start_height

    try:
        h0 = start_height(log)
    except Exception:
        h0 = None
    signals = {c: np.asarray(log[c], float) for c in log.columns}
    return run_isolated(path, mapping, signals, log.meta.rate_hz, load_kg=log.meta.load_kg or 0.0,
                        start_height=h0, params=params, **limits)


if __name__ == "__main__":
    commands = {"smoke": _smoke_main, "check": _check_main, "run": _run_main}
    if len(sys.argv) >= 2 and sys.argv[1] in commands:
        try:
            sys.exit(commands[sys.argv[1]](sys.argv[2:]))
        except FMUImportError as exc:
            print(f"liftcore.fmi.importer.FMUImportError: {exc}", file=sys.stderr)
            sys.exit(3)
    print("usage: python -m liftcore.fmi.importer smoke|check FMU MAPPING KIND SECONDS RATE | run < IN.npz > OUT.npz",
          file=sys.stderr)
    sys.exit(2)
