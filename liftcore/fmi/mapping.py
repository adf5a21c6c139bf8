"""Any FMI 2.0 FMU as the twin of a trip: liftmon's quantities and units, the mapping of an FMU's
variables onto them, the FMU package (unzipped, checked) and the mapping bound to it.

The whole import, module by module: ``mapping`` (this) < ``calls`` (the FMU's C calls through
ctypes) < ``cs_runner``, ``me_runner`` (a trip run as Co-Simulation or Model Exchange) < ``twin``
(:class:`FMUTwin`) < ``isolation`` (every run of an FMU's code in the sandbox).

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

import json
import math
import os
import sys
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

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


def require_fmpy():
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
    fmpy = require_fmpy()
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
    kinds: list[str] = []
    missing: list[str] = []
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
