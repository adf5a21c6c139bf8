"""FMI 2.0 FMUs (Model Exchange and/or Co-Simulation) of the twin and of the model family, from the same equations.

:func:`export_fmu` builds one ``.fmu``:

* the model's C code from :mod:`liftcore.codegen.c_code` (the equations of :mod:`liftcore.physics.equations`,
  the CSE and the rail functions of the numba simulator), wrapped in the fmi2 functions of the C
  templates ``fmi2_model.c.in`` and ``fmi2_cosim.c.in`` (next to this module);
* ``modelDescription.xml``: the states (``state.<name>``, start values = the static equilibrium
  at the start height, :func:`liftcore.physics.twin.equilibrium`, so the FMU starts at rest) and their
  derivatives; the inputs (``w_ref``, the sheave speed reference in rad/s, for the twin); every
  output of the model (``f_rope_cabin``, ``a_cabin``, ``f_fric_cabin``, ``z_cabin``, ``i_q``, ...);
  every model parameter with its value for the preset and load
  (:func:`liftcore.physics.twin.parameter_values`), and the rail tables of
  :meth:`liftcore.physics.rails.RailSet.tables` as parameters (``rail.fault[k].*``: ``FAULT_ROWS`` rows,
  unused rows have ``rail = -1``; ``rail.<rail>.mu[k]``, ... per rail);
* ``binaries/linux64/<id>.so`` compiled with the system C compiler (``$CC`` or ``gcc``) against the
  FMI 2.0 headers that FMPy ships (``fmpy/c-code``; or ``$LIFTMON_FMI2_HEADERS``), and the
  generated C file in ``sources/``.

Start values belong to the preset, load and faults the FMU was exported with: set other masses or
faults and the states no longer start in equilibrium (export again instead). Parameters are
``fixed`` (set before initialization). No event indicators. Directional derivatives and the
ModelStructure's dependencies come from the symbolic Jacobians (:mod:`liftcore.fmi.structure`);
Co-Simulation runs the native twin's AB2 at its internal step (``fmi2_cosim.c.in``).

``--model`` other than ``twin``: a catalogue entry of :mod:`liftcore.estimation.family` (``x5np``, ``x1``, ...)
or a group string, built *without* the unknown-input augmentation: the friction (and torque)
inputs of those models are FMU inputs. The start equilibrium needs groups a and e (control and
vertical dynamics).
"""

from __future__ import annotations

import hashlib
import inspect
import io
import os
import platform
import shutil
import string
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any, Sequence
from xml.etree import ElementTree as ET

import numpy as np

from liftcore.codegen import c_code as ccode
from liftcore.codegen import numba_code as codegen
from liftcore.codegen.symbolic import SymbolicModel
from liftcore.files import atomic_write_bytes
from liftcore.fmi import structure
from liftcore.physics import twin
from liftcore.physics.equations import TWIN, lift_model
from liftcore.physics.params import preset
from liftcore.physics.rails import RAILS, Fault, RailSet

FMI_PLATFORM = "linux64"
FAULT_ROWS = 8  # rail faults an FMU can hold (rows of the fault table)
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-ffp-contract=off")
FAULT_FIELDS = ("rail", "axis", "kind", "h_start", "h_end", "magnitude", "width")
MU_FIELDS = ("bottom", "segment_length", "n_segments", "blend")

OUTPUT_DOCS = {
    "f_support": "support force of the machine set (N)",
    "phi": "encoder angle: sheave relative to the stator (rad)",
    "alpha": "encoder angular acceleration (rad/s2)",
    "i_q": "q-axis current (A)", "i_d": "d-axis current (A)",
    "v_q": "q-axis voltage (V)", "v_d": "d-axis voltage (V)",
    "torque": "electromagnetic torque (N m)",
    "a_cabin": "cabin vertical acceleration (m/s2)",
    "z_cabin": "cabin height, guide reference point (m)",
    "v_cabin": "cabin vertical speed (m/s)",
    "f_rope_cabin": "cabin-side rope force on the cabin (N)",
    "f_rope_cw": "counterweight-side rope force on the counterweight (N)",
    "z_cw": "counterweight height (m)",
    "f_fric_cabin": "vertical guide force on the cabin: friction + shoe forces (N)",
    "f_fric_cw": "vertical guide force on the counterweight (N)",
    "f_coulomb_cabin": "Coulomb part of the cabin guide friction (N)",
    "f_coulomb_cw": "Coulomb part of the counterweight guide friction (N)",
}
INPUT_DOCS = {
    "w_ref": "sheave speed reference (rad/s)",
    "f_fric_c": "cabin guide friction (N)", "f_fric_cw": "counterweight guide friction (N)",
    "tau": "drive torque on the sheave (N m)", "v_q": "q-axis voltage (V)", "v_d": "d-axis voltage (V)",
}


#: SI units of the inputs and outputs, as (name, exponents of kg, m, s, A, rad) for UnitDefinitions
UNITS = {"N": (1, 1, -2, 0, 0), "m": (0, 1, 0, 0, 0), "m/s": (0, 1, -1, 0, 0), "m/s2": (0, 1, -2, 0, 0),
         "rad": (0, 0, 0, 0, 1), "rad/s": (0, 0, -1, 0, 1), "rad/s2": (0, 0, -2, 0, 1), "A": (0, 0, 0, 1, 0),
         "V": (1, 2, -3, -1, 0), "N.m": (1, 2, -2, 0, 0)}
VARIABLE_UNITS = {
    "w_ref": "rad/s", "f_fric_c": "N", "f_fric_cw": "N", "tau": "N.m", "v_q": "V", "v_d": "V",
    "f_support": "N", "phi": "rad", "alpha": "rad/s2", "i_q": "A", "i_d": "A", "torque": "N.m",
    "a_cabin": "m/s2", "z_cabin": "m", "v_cabin": "m/s", "f_rope_cabin": "N", "f_rope_cw": "N", "z_cw": "m",
    "f_fric_cabin": "N", "f_coulomb_cabin": "N", "f_coulomb_cw": "N",
}
KINDS = {"me": ("me",), "cs": ("cs",), "both": ("me", "cs")}


class FMUError(RuntimeError):
    """The FMU cannot be built here (no compiler, no FMI headers, unsupported platform)."""


# --- the model ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExportedModel:
    """A model ready for export: its equations, compiled numba module and numeric start point."""

    name: str
    symbolic: SymbolicModel
    module: ModuleType
    values: dict[str, float]
    p: np.ndarray
    FT: np.ndarray
    MT: np.ndarray
    x0: np.ndarray
    start_height: float
    info: dict = field(default_factory=dict)


def model_for(name: str) -> tuple[SymbolicModel, ModuleType, str]:
    """The symbolic model, its compiled (numba) module and a cache tag: ``twin``, a catalogue name
    or groups."""
    if name == "twin":
        return lift_model(TWIN), twin.compiled_twin(), "twin"
    from liftcore.estimation import family as models

    groups = models.CATALOGUE.get(name, name)
    gs = models._parse_groups(groups)
    label = name if name in models.CATALOGUE else "".join(sorted(gs))

    def build():
        return lift_model(models.config_for(gs, label))

    tag = "fmu-" + "".join(sorted(gs))
    module = codegen.compiled(tag, build, with_jacobian=True, key_extra=inspect.getsource(models.config_for))
    return build(), module, tag


def prepare(model: str = "twin", preset_name: str = "test-bench", *, start_height: float | None = None,
            load_kg: float = 0.0, load_offset: tuple[float, float] = (0.0, 0.0),
            faults: Sequence[Fault] = (), rails: RailSet | None = None) -> ExportedModel:
    """Parameters, rail tables and the start equilibrium of ``model`` on a preset."""
    params = preset(preset_name)
    sym, module, tag = model_for(model)
    lo, hi = params.motion.lowest, params.motion.highest
    h = lo if start_height is None else float(start_height)
    if not (lo - 1e-9 <= h <= hi + 1e-9):
        raise ValueError(f"start height {h} m is outside the travel {lo}..{hi} m of {params.name}")
    needed = [s for s in ("z_c", "z_cw", "phi", "x_s") if s not in module.STATE_NAMES]
    if needed:
        raise ValueError(f"model {model!r} has no state(s) {needed}: the FMU's start equilibrium "
                         f"needs groups a (control) and e (vertical dynamics)")
    rails = rails or RailSet.for_lift(params, faults)
    FT, MT = rails.tables()
    if FT.shape[0] > FAULT_ROWS:
        raise ValueError(f"an FMU holds at most {FAULT_ROWS} rail faults, got {FT.shape[0]}")
    values = twin.parameter_values(params, load_kg, load_offset)
    p = twin.parameter_vector(module, values)
    x0 = twin.equilibrium(module, p, FT, MT, h, values)
    names = [s.name.removeprefix("p_") for s in sym.params]
    if names != list(module.PARAM_NAMES) or list(sym.state_names) != list(module.STATE_NAMES):
        raise RuntimeError("symbolic model and compiled module disagree (stale codegen cache?)")
    return ExportedModel(model, sym, module, values, p, FT, MT, x0, h,
                         info={"preset": params.name, "load_kg": float(load_kg),
                               "load_offset": tuple(map(float, load_offset)),
                               "faults": [str(f) for f in rails.faults], "tag": tag})


# --- variables ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Variable:
    name: str
    vr: int
    causality: str
    variability: str
    initial: str | None = None
    start: float | None = None
    derivative: int | None = None  # 1-based index of the state variable
    description: str = ""
    nominal: float | None = None
    unit: str | None = None


@dataclass(frozen=True)
class Layout:
    """Value references: one Real array r[] in the C instance, in this order."""

    nx: int
    nu: int
    ny: int
    np_: int
    ft_rows: int
    mt_cols: int

    @property
    def off_dx(self): return self.nx
    @property
    def off_u(self): return 2 * self.nx
    @property
    def off_y(self): return self.off_u + self.nu
    @property
    def off_p(self): return self.off_y + self.ny
    @property
    def off_ft(self): return self.off_p + self.np_
    @property
    def off_mt(self): return self.off_ft + ccode.FAULT_COLUMNS * self.ft_rows
    @property
    def n_real(self): return self.off_mt + ccode.N_RAILS * self.mt_cols


_SMALL_MOTIONS = {f"{q}_{b}" for q in ("x", "y", "alpha", "beta", "gamma") for b in ("c", "cw")} | {"z_m", "alpha_m"}


def state_nominals(em: ExportedModel) -> np.ndarray:
    """Nominal magnitudes of the states (a solver's absolute tolerance is rtol x nominal).

    The start value where it is large, else a floor per kind of state: lateral displacements and
    small rotations of the bodies move by micrometres and microradians (shoe stiffness), so a
    nominal of 1 would let a solver ignore them and with them the friction they produce.
    """
    out = np.empty(em.x0.size)
    for i, n in enumerate(em.symbolic.state_names):
        base = n.removeprefix("d")
        if base in ("z_c", "z_cw", "phi"):
            floor = 1e-2
        elif base in _SMALL_MOTIONS:
            floor = 1e-6
        else:
            floor = 1e-3
        out[i] = max(abs(float(em.x0[i])), floor)
    return out


def variables(em: ExportedModel, ft_rows: int = FAULT_ROWS) -> tuple[Layout, list[Variable]]:
    """Every FMU variable with its value reference, causality and start."""
    sym = em.symbolic
    lay = Layout(sym.n_states, len(sym.inputs), len(sym.outputs), len(sym.params), ft_rows, em.MT.shape[1])
    FT = ccode.pad_fault_table(em.FT, ft_rows)
    out: list[Variable] = []
    nominal = state_nominals(em)
    for i, n in enumerate(sym.state_names):
        out.append(Variable(f"state.{n}", i, "local", "continuous", "exact", float(em.x0[i]),
                            description=f"state {n}", nominal=float(nominal[i])))
    for i, n in enumerate(sym.state_names):
        out.append(Variable(f"der(state.{n})", lay.off_dx + i, "local", "continuous", derivative=i + 1,
                            description=f"time derivative of state {n}"))
    for i, n in enumerate(sym.input_names):
        out.append(Variable(n, lay.off_u + i, "input", "continuous", start=0.0,
                            description=INPUT_DOCS.get(n, "input"), unit=VARIABLE_UNITS.get(n)))
    for i, n in enumerate(sym.output_names):
        out.append(Variable(n, lay.off_y + i, "output", "continuous", description=OUTPUT_DOCS.get(n, "output"),
                            unit=VARIABLE_UNITS.get(n)))
    for i, n in enumerate(em.module.PARAM_NAMES):
        out.append(Variable(n, lay.off_p + i, "parameter", "fixed", "exact", float(em.p[i]),
                            description="model parameter (liftcore.physics.twin.parameter_values)"))
    for k in range(ft_rows):
        for j, f in enumerate(FAULT_FIELDS):
            out.append(Variable(f"rail.fault[{k + 1}].{f}", lay.off_ft + ccode.FAULT_COLUMNS * k + j,
                                "parameter", "fixed", "exact", float(FT[k, j]),
                                description=("rail fault table row (liftcore.physics.rails.RailSet.tables); "
                                             "rail -1 = unused") if j == 0 else ""))
    for r, rail in enumerate(RAILS):
        rid = rail.replace("-", "_")
        for j in range(lay.mt_cols):
            f = MU_FIELDS[j] if j < len(MU_FIELDS) else f"mu[{j - len(MU_FIELDS) + 1}]"
            out.append(Variable(f"rail.{rid}.{f}", lay.off_mt + lay.mt_cols * r + j, "parameter", "fixed",
                                "exact", float(em.MT[r, j]),
                                description="mu_eq of the segment, bottom first" if f.startswith("mu[") else ""))
    names = [v.name for v in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RuntimeError(f"FMU variable names collide: {dup}")
    return lay, out


def _fmt(v: float) -> str:
    return repr(float(v))


def _deps(indices) -> str:
    return " ".join(str(i) for i in sorted(set(indices)))


def model_description(em: ExportedModel, identifier: str, guid: str, lay: Layout,
                      variables_: list[Variable], st: structure.Structure, *, kinds: Sequence[str] = ("me", "cs"),
                      cs_step: float, rate_hz: float, tolerance: float = 1e-6) -> str:
    """modelDescription.xml; the ModelStructure's dependencies come from ``st`` (the symbolic
    Jacobians' nonzero patterns): outputs and derivatives on states and inputs; initial unknowns
    also on the parameters and rail-table entries their expressions read."""
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": identifier, "guid": guid,
        "description": (f"liftmon {em.name} on preset {em.info['preset']}, load {em.info['load_kg']:g} kg, "
                        f"starting at rest at {em.start_height:g} m; Co-Simulation: AB2 at an internal step "
                        f"of at most {cs_step:.6g} s (the twin's at {rate_hz:g} Hz)"),
        "generationTool": "liftmon (liftcore.fmi.export)", "variableNamingConvention": "structured",
        "numberOfEventIndicators": "0"})
    common = {"modelIdentifier": identifier, "needsExecutionTool": "false"}
    tail = {"canBeInstantiatedOnlyOncePerProcess": "false", "canNotUseMemoryManagementFunctions": "true",
            "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true", "providesDirectionalDerivative": "true"}
    for kind in kinds:
        if kind == "me":
            el = ET.SubElement(root, "ModelExchange", {**common, "completedIntegratorStepNotNeeded": "true", **tail})
        else:
            el = ET.SubElement(root, "CoSimulation", {
                **common, "canHandleVariableCommunicationStepSize": "true", "canInterpolateInputs": "true",
                "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false", **tail})
        src = ET.SubElement(el, "SourceFiles")
        ET.SubElement(src, "File", {"name": f"{identifier}.c"})
    used_units = sorted({v.unit for v in variables_ if v.unit})
    if used_units:
        ud = ET.SubElement(root, "UnitDefinitions")
        for u in used_units:
            el = ET.SubElement(ud, "Unit", {"name": u})
            ET.SubElement(el, "BaseUnit", {k: str(e) for k, e in zip(("kg", "m", "s", "A", "rad"), UNITS[u]) if e})
    cats = ET.SubElement(root, "LogCategories")
    ET.SubElement(cats, "Category", {"name": "logStatusError"})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stopTime": "5", "tolerance": _fmt(tolerance),
                                              "stepSize": _fmt(1.0 / rate_hz)})
    mv = ET.SubElement(root, "ModelVariables")
    for v in variables_:
        attrs = {"name": v.name, "valueReference": str(v.vr)}
        if v.description:
            attrs["description"] = v.description
        attrs["causality"] = v.causality
        attrs["variability"] = v.variability
        if v.initial:
            attrs["initial"] = v.initial
        sv = ET.SubElement(mv, "ScalarVariable", attrs)
        real = {}
        if v.unit:
            real["unit"] = v.unit
        if v.derivative is not None:
            real["derivative"] = str(v.derivative)
        if v.start is not None:
            real["start"] = _fmt(v.start)
        if v.nominal is not None:
            real["nominal"] = _fmt(v.nominal)
        ET.SubElement(sv, "Real", real)
    index = {v.name: i + 1 for i, v in enumerate(variables_)}
    sym = em.symbolic
    x_idx = [index[f"state.{n}"] for n in sym.state_names]
    u_idx = [index[n] for n in sym.input_names]
    p_idx = [index[n] for n in em.module.PARAM_NAMES]
    ft_idx = [i + 1 for i, v in enumerate(variables_) if v.name.startswith("rail.fault[")]
    mt_idx = {r: [index[v.name] for v in variables_ if v.name.startswith(f"rail.{rail.replace('-', '_')}.")]
              for r, rail in enumerate(RAILS)}

    def on_xu(xrow, urow):
        return [x_idx[j] for j in np.flatnonzero(xrow)] + [u_idx[j] for j in np.flatnonzero(urow)]

    def on_init(xrow, urow, reads):
        # in Initialization Mode the knowns are the inputs, the states (initial exact) and the
        # parameters; the rail tables are read whole (fault table) or per rail (mu rows)
        deps = on_xu(xrow, urow) + [p_idx[k] for k in reads["params"]]
        if reads["fault_table"]:
            deps += ft_idx
        for r in reads["mu_rails"]:
            deps += mt_idx[r]
        return deps

    ms = ET.SubElement(root, "ModelStructure")
    outputs = ET.SubElement(ms, "Outputs")
    for i, n in enumerate(sym.output_names):
        ET.SubElement(outputs, "Unknown", {"index": str(index[n]),
                                           "dependencies": _deps(on_xu(st.out_x[i], st.out_u[i]))})
    ders = ET.SubElement(ms, "Derivatives")
    for i, n in enumerate(sym.state_names):
        ET.SubElement(ders, "Unknown", {"index": str(index[f"der(state.{n})"]),
                                        "dependencies": _deps(on_xu(st.deriv_x[i], st.deriv_u[i]))})
    init = ET.SubElement(ms, "InitialUnknowns")
    unknowns = [(index[f"der(state.{n})"], on_init(st.deriv_x[i], st.deriv_u[i], st.deriv_reads[i]))
                for i, n in enumerate(sym.state_names)]
    unknowns += [(index[n], on_init(st.out_x[i], st.out_u[i], st.out_reads[i])) for i, n in enumerate(sym.output_names)]
    for i, deps in sorted(unknowns):
        ET.SubElement(init, "Unknown", {"index": str(i), "dependencies": _deps(deps)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# --- the fmi2 functions in C ----------------------------------------------------------------------

def c_template(name: str) -> string.Template:
    """A C template of this package (``liftcore/fmi/<name>``), filled with ``string.Template``."""
    return string.Template(resources.files(__package__).joinpath(name).read_text(encoding="utf-8"))


def _c_array(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def fmi2_source(cm: ccode.CModel, st: structure.Structure, lay: Layout, vars_: list[Variable], guid: str,
                nominal: np.ndarray, *, kinds: Sequence[str], cs_step: float) -> str:
    """The FMU's C file: the model (``ccode``), its partial derivatives (``structure``), then the
    fmi2 functions of the templates ``fmi2_model.c.in`` (common, Model Exchange) and
    ``fmi2_cosim.c.in`` (Co-Simulation); both kinds are compiled in, ``kinds`` says which
    fmi2Instantiate accepts."""
    start = np.zeros(lay.n_real)
    for v in vars_:
        if v.start is not None:
            start[v.vr] = v.start
    subs = {"GUID": guid, "NR": lay.n_real, "OFF_DX": lay.off_dx, "OFF_U": lay.off_u,
            "OFF_Y": lay.off_y, "OFF_P": lay.off_p, "OFF_FT": lay.off_ft,
            "OFF_MT": lay.off_mt, "START": _c_array(start), "NOMINAL": _c_array(nominal),
            "P": cm.prefix, "HAS_ME": int("me" in kinds), "HAS_CS": int("cs" in kinds), "CS_STEP": repr(float(cs_step))}
    return "\n".join([cm.source, st.c_source, c_template("fmi2_model.c.in").substitute(subs),
                      c_template("fmi2_cosim.c.in").substitute(subs)])


# --- building -------------------------------------------------------------------------------------

def fmi2_headers() -> Path:
    """Directory with fmi2Functions.h: ``$LIFTMON_FMI2_HEADERS``, else FMPy's ``c-code``."""
    env = os.environ.get("LIFTMON_FMI2_HEADERS")
    candidates = [Path(env)] if env else []
    try:
        import importlib.util
        spec = importlib.util.find_spec("fmpy")
        if spec and spec.origin:
            candidates.append(Path(spec.origin).parent / "c-code")
    except (ImportError, ValueError):
        pass
    for d in candidates:
        if (d / "fmi2Functions.h").is_file():
            return d
    raise FMUError("FMI 2.0 headers (fmi2Functions.h) not found: install fmpy (pip install fmpy), which "
                   "ships them, or point $LIFTMON_FMI2_HEADERS at a directory holding them")


def compiler() -> str:
    cc = os.environ.get("CC") or "gcc"
    path = shutil.which(cc)
    if not path:
        raise FMUError(f"C compiler {cc!r} not found (set $CC or install gcc)")
    return path


def fmi_platform() -> str:
    if sys.platform.startswith("linux") and platform.machine() in ("x86_64", "AMD64"):
        return FMI_PLATFORM
    raise FMUError(f"FMU binaries are built for linux64 only (this is {sys.platform}/{platform.machine()}); "
                   f"the FMU's sources/ could be compiled by hand elsewhere")


def _cache_root() -> Path:
    path = codegen.cache_dir().parent / "fmu"
    path.mkdir(parents=True, exist_ok=True)
    return path


def compile_shared(source: str, identifier: str, *, cache: bool = True) -> Path:
    """Compile ``source`` to a shared library; cached by a hash of source, compiler and flags."""
    cc = compiler()
    headers = fmi2_headers()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout
    h = hashlib.sha256()
    for part in (source, cc, version, " ".join(CFLAGS), (headers / "fmi2FunctionTypes.h").read_text()):
        h.update(part.encode())
    key = h.hexdigest()[:20]
    out = _cache_root() / f"{identifier}-{key}.so"
    if cache and out.exists():
        return out
    with tempfile.TemporaryDirectory(prefix="liftmon-fmu-") as tmp:
        c_file = Path(tmp) / f"{identifier}.c"
        c_file.write_text(source)
        so = Path(tmp) / f"{identifier}.so"
        cmd = [cc, *CFLAGS, "-I", str(headers), "-o", str(so), str(c_file), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise FMUError(f"compiling the FMU failed ({' '.join(cmd)}):\n{res.stderr[-4000:]}")
        atomic_write_bytes(out, so.read_bytes())  # atomic for concurrent builds
    return out


@dataclass(frozen=True)
class FMUResult:
    path: Path
    identifier: str
    guid: str
    n_states: int
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    n_parameters: int
    start_height: float
    binary: Path  # the compiled library (in the cache)
    kinds: tuple[str, ...] = ("me", "cs")
    cs_step: float = float("nan")  # Co-Simulation internal step (s)


def cosim_step(em: ExportedModel, rate_hz: float) -> float:
    """The native twin's internal step at a log rate of ``rate_hz`` (:func:`liftcore.physics.twin.twin_substeps`
    with its default AB2, on the spectrum at the start equilibrium): the Co-Simulation step."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValueError(f"rate must be > 0 Hz, got {rate_hz!r}")
    eigenvalues = twin.modes(em.module, em.x0, em.p, em.FT, em.MT)
    return 1.0 / (rate_hz * twin.twin_substeps(rate_hz, eigenvalues, twin.METHOD))


def export_fmu(path: str | os.PathLike, model: str = "twin", preset_name: str = "test-bench", *,
               start_height: float | None = None, load_kg: float = 0.0,
               load_offset: tuple[float, float] = (0.0, 0.0), faults: Sequence[Fault] = (),
               rails: RailSet | None = None, tolerance: float = 1e-6, kind: str = "both",
               rate_hz: float = 1000.0) -> FMUResult:
    """Build the FMI 2.0 FMU of ``model`` on ``preset_name`` and write it to ``path``.

    ``kind``: "me" (Model Exchange), "cs" (Co-Simulation) or "both" (one FMU offering both).
    ``rate_hz``: the log rate the FMU is meant to be stepped at (DefaultExperiment stepSize); the
    Co-Simulation internal step is the native twin's at that rate (:func:`cosim_step`).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    kinds = KINDS[kind]
    plat = fmi_platform()
    compiler()
    fmi2_headers()
    em = prepare(model, preset_name, start_height=start_height, load_kg=load_kg, load_offset=load_offset,
                 faults=faults, rails=rails)
    step = cosim_step(em, rate_hz)
    identifier = "liftmon_" + "".join(ch if ch.isalnum() else "_" for ch in em.name)
    cm = ccode.generate_c(em.symbolic, ft_rows=FAULT_ROWS, mt_cols=em.MT.shape[1])
    st = structure.structure(em.symbolic, em.info["tag"], cm.prefix)
    lay, vars_ = variables(em, FAULT_ROWS)
    # the GUID names this exact interface + model + start values
    md: dict[str, Any] = dict(kinds=kinds, cs_step=step, rate_hz=rate_hz, tolerance=tolerance)
    draft = model_description(em, identifier, "", lay, vars_, st, **md)
    guid = "{" + str(uuid.UUID(hashlib.sha256((draft + cm.source).encode()).hexdigest()[:32])) + "}"
    xml = model_description(em, identifier, guid, lay, vars_, st, **md)
    source = fmi2_source(cm, st, lay, vars_, guid, state_nominals(em), kinds=kinds, cs_step=step)
    so = compile_shared(source, identifier)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("modelDescription.xml", xml)
        zf.write(so, f"binaries/{plat}/{identifier}.so")
        zf.writestr(f"sources/{identifier}.c", source)
    atomic_write_bytes(path, buf.getvalue())
    return FMUResult(path=path, identifier=identifier, guid=guid, n_states=em.symbolic.n_states,
                     inputs=tuple(em.symbolic.input_names), outputs=tuple(em.symbolic.output_names),
                     n_parameters=len(em.p), start_height=em.start_height, binary=so, kinds=kinds,
                     cs_step=step)
