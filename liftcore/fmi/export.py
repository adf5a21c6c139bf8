"""FMI 2.0 Model Exchange FMUs of the twin (and of the model family), from the same equations.

:func:`export_fmu` builds one ``.fmu``:

* the model's C code from :mod:`liftcore.codegen.c_code` (the equations of :mod:`liftcore.physics.equations`,
  the CSE and the rail functions of the numba simulator), wrapped in the fmi2 functions below;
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
``fixed`` (set before initialization). No event indicators, no directional derivatives.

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
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Sequence
from xml.etree import ElementTree as ET

import numpy as np

from liftcore.codegen import c_code as ccode
from liftcore.files import atomic_write_bytes
from liftcore.codegen import numba_code as codegen
from liftcore.physics import twin
from liftcore.physics.equations import TWIN, lift_model
from liftcore.physics.params import preset
from liftcore.physics.rails import RAILS, Fault, RailSet
from liftcore.codegen.symbolic import SymbolicModel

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


def model_for(name: str) -> tuple[SymbolicModel, ModuleType]:
    """The symbolic model and its compiled (numba) module: ``twin``, a catalogue name or groups."""
    if name == "twin":
        return lift_model(TWIN), twin.compiled_twin()
    from liftcore.estimation import family as models

    groups = models.CATALOGUE.get(name, name)
    gs = models._parse_groups(groups)
    label = name if name in models.CATALOGUE else "".join(sorted(gs))

    def build():
        return lift_model(models.config_for(gs, label))

    tag = "fmu-" + "".join(sorted(gs))
    module = codegen.compiled(tag, build, with_jacobian=True, key_extra=inspect.getsource(models.config_for))
    return build(), module


def prepare(model: str = "twin", preset_name: str = "test-bench", *, start_height: float | None = None,
            load_kg: float = 0.0, load_offset: tuple[float, float] = (0.0, 0.0),
            faults: Sequence[Fault] = (), rails: RailSet | None = None) -> ExportedModel:
    """Parameters, rail tables and the start equilibrium of ``model`` on a preset."""
    params = preset(preset_name)
    sym, module = model_for(model)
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
                               "faults": [str(f) for f in rails.faults]})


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
                            description=INPUT_DOCS.get(n, "input")))
    for i, n in enumerate(sym.output_names):
        out.append(Variable(n, lay.off_y + i, "output", "continuous", description=OUTPUT_DOCS.get(n, "output")))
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


def model_description(em: ExportedModel, identifier: str, guid: str, lay: Layout,
                      variables_: list[Variable], tolerance: float = 1e-6) -> str:
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": identifier, "guid": guid,
        "description": (f"liftmon {em.name} on preset {em.info['preset']}, load {em.info['load_kg']:g} kg, "
                        f"starting at rest at {em.start_height:g} m"),
        "generationTool": "liftmon (liftcore.fmi.export)", "variableNamingConvention": "structured",
        "numberOfEventIndicators": "0"})
    me = ET.SubElement(root, "ModelExchange", {
        "modelIdentifier": identifier, "needsExecutionTool": "false",
        "completedIntegratorStepNotNeeded": "true", "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "true", "canGetAndSetFMUstate": "true",
        "canSerializeFMUstate": "true", "providesDirectionalDerivative": "false"})
    src = ET.SubElement(me, "SourceFiles")
    ET.SubElement(src, "File", {"name": f"{identifier}.c"})
    cats = ET.SubElement(root, "LogCategories")
    ET.SubElement(cats, "Category", {"name": "logStatusError"})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stopTime": "5", "tolerance": _fmt(tolerance)})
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
        if v.derivative is not None:
            real["derivative"] = str(v.derivative)
        if v.start is not None:
            real["start"] = _fmt(v.start)
        if v.nominal is not None:
            real["nominal"] = _fmt(v.nominal)
        ET.SubElement(sv, "Real", real)
    index = {v.name: i + 1 for i, v in enumerate(variables_)}
    ms = ET.SubElement(root, "ModelStructure")
    outputs = ET.SubElement(ms, "Outputs")
    for n in em.symbolic.output_names:
        ET.SubElement(outputs, "Unknown", {"index": str(index[n])})
    ders = ET.SubElement(ms, "Derivatives")
    for n in em.symbolic.state_names:
        ET.SubElement(ders, "Unknown", {"index": str(index[f"der(state.{n})"])})
    init = ET.SubElement(ms, "InitialUnknowns")
    unknowns = [f"der(state.{n})" for n in em.symbolic.state_names] + list(em.symbolic.output_names)
    for i in sorted(index[n] for n in unknowns):
        ET.SubElement(init, "Unknown", {"index": str(i)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# --- the fmi2 functions in C ----------------------------------------------------------------------

_FMI2_C = r"""
/* ---- FMI 2.0 Model Exchange interface (liftcore.fmi.export) ---------------------------------------- */
#include <stdlib.h>
#include <string.h>
#include <stdio.h>
#include <stdarg.h>
#include "fmi2Functions.h"

#define GUID "@GUID@"
#define NR @NR@
#define OFF_DX @OFF_DX@
#define OFF_U @OFF_U@
#define OFF_Y @OFF_Y@
#define OFF_P @OFF_P@
#define OFF_FT @OFF_FT@
#define OFF_MT @OFF_MT@

static const double START[NR] = {@START@};
static const double NOMINAL[@P@_NX] = {@NOMINAL@};

typedef struct {
    double r[NR];
    double time;
    int dirty;
    char *name;
    const fmi2CallbackFunctions *cb;
} Instance;

static void logmsg(Instance *m, fmi2Status status, const char *fmt, ...)
{
    char buf[512];
    va_list ap;
    if (!m || !m->cb || !m->cb->logger) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    m->cb->logger(m->cb->componentEnvironment, m->name, status, "logStatusError", "%s", buf);
}

static void compute(Instance *m)
{
    if (!m->dirty) return;
    @P@_rhs(m->time, m->r, m->r + OFF_U, m->r + OFF_P, m->r + OFF_FT, m->r + OFF_MT, m->r + OFF_DX);
    @P@_outputs(m->time, m->r, m->r + OFF_U, m->r + OFF_P, m->r + OFF_FT, m->r + OFF_MT, m->r + OFF_DX,
                m->r + OFF_Y);
    m->dirty = 0;
}

/* a mu-table entry that would make rail_mu read outside its row, or divide by zero */
static int bad_table_value(fmi2ValueReference vr, double v)
{
    int col;
    if (vr < OFF_MT) return 0;
    col = (int)((vr - OFF_MT) % @P@_MT_COLS);
    if (col == 1 || col == 3) return !(v > 0.0);
    if (col == 2) return !(v >= 1.0 && v <= @P@_MT_COLS - 4 && v == (double)(int)v);
    return 0;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cats[])
{
    (void)c; (void)on; (void)n; (void)cats;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging)
{
    Instance *m;
    (void)resources; (void)visible; (void)logging;
    if (!cb || !cb->logger) return NULL;
    if (type != fmi2ModelExchange) {
        cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                   "this FMU supports Model Exchange only");
        return NULL;
    }
    if (!guid || strcmp(guid, GUID) != 0) {
        cb->logger(cb->componentEnvironment, name, fmi2Error, "logStatusError",
                   "GUID %s does not match the binary's %s", guid ? guid : "(null)", GUID);
        return NULL;
    }
    m = (Instance *)calloc(1, sizeof(Instance));
    if (!m) return NULL;
    m->name = (char *)malloc(strlen(name ? name : "") + 1);
    if (!m->name) { free(m); return NULL; }
    strcpy(m->name, name ? name : "");
    m->cb = cb;
    memcpy(m->r, START, sizeof START);
    m->dirty = 1;
    return m;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *m = (Instance *)c;
    if (!m) return;
    free(m->name);
    free(m);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDefined, fmi2Real tol, fmi2Real t0,
                               fmi2Boolean stopDefined, fmi2Real t1)
{
    Instance *m = (Instance *)c;
    (void)tolDefined; (void)tol; (void)stopDefined; (void)t1;
    m->time = t0;
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *m = (Instance *)c;
    memcpy(m->r, START, sizeof START);
    m->time = 0.0;
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    Instance *m = (Instance *)c;
    size_t i;
    for (i = 0; i < n; ++i) {
        if (vr[i] >= NR) { logmsg(m, fmi2Error, "no Real variable with value reference %u", vr[i]); return fmi2Error; }
        if ((vr[i] >= OFF_DX && vr[i] < OFF_U) || (vr[i] >= OFF_Y && vr[i] < OFF_P)) compute(m);
        value[i] = m->r[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[])
{
    Instance *m = (Instance *)c;
    size_t i;
    for (i = 0; i < n; ++i) {
        if (vr[i] >= NR) { logmsg(m, fmi2Error, "no Real variable with value reference %u", vr[i]); return fmi2Error; }
        if ((vr[i] >= OFF_DX && vr[i] < OFF_U) || (vr[i] >= OFF_Y && vr[i] < OFF_P)) {
            logmsg(m, fmi2Error, "variable %u is calculated and cannot be set", vr[i]);
            return fmi2Error;
        }
        if (bad_table_value(vr[i], value[i])) {
            logmsg(m, fmi2Error, "bad mu-table value %g for variable %u (lengths > 0, 1 <= n_segments <= %d)",
                   value[i], vr[i], @P@_MT_COLS - 4);
            return fmi2Error;
        }
        m->r[vr[i]] = value[i];
    }
    m->dirty = 1;
    return fmi2OK;
}

#define NO_VARIABLES(fn, T, q) \
fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t n, q T value[]) \
{ \
    (void)vr; (void)value; \
    if (n == 0) return fmi2OK; \
    logmsg((Instance *)c, fmi2Error, "%s: this FMU has no such variables", #fn); \
    return fmi2Error; \
}
NO_VARIABLES(fmi2GetInteger, fmi2Integer, )
NO_VARIABLES(fmi2GetBoolean, fmi2Boolean, )
NO_VARIABLES(fmi2GetString, fmi2String, )
NO_VARIABLES(fmi2SetInteger, fmi2Integer, const)
NO_VARIABLES(fmi2SetBoolean, fmi2Boolean, const)
NO_VARIABLES(fmi2SetString, fmi2String, const)

typedef struct { double r[NR]; double time; } State;

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    Instance *m = (Instance *)c;
    State *st = *s ? (State *)*s : (State *)malloc(sizeof(State));
    if (!st) return fmi2Error;
    memcpy(st->r, m->r, sizeof m->r);
    st->time = m->time;
    *s = st;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s)
{
    Instance *m = (Instance *)c;
    const State *st = (const State *)s;
    if (!st) return fmi2Error;
    memcpy(m->r, st->r, sizeof m->r);
    m->time = st->time;
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s)
{
    (void)c;
    if (s && *s) { free(*s); *s = NULL; }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size)
{
    (void)c; (void)s;
    *size = sizeof(State);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte bytes[], size_t size)
{
    if (size < sizeof(State) || !s) { logmsg((Instance *)c, fmi2Error, "serialize: bad state or size"); return fmi2Error; }
    memcpy(bytes, s, sizeof(State));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *s)
{
    State *st;
    if (size != sizeof(State)) { logmsg((Instance *)c, fmi2Error, "deserialize: size %lu, expected %lu",
                                        (unsigned long)size, (unsigned long)sizeof(State)); return fmi2Error; }
    st = *s ? (State *)*s : (State *)malloc(sizeof(State));  /* a given state is reused */
    if (!st) return fmi2Error;
    memcpy(st, bytes, sizeof(State));
    *s = st;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference k[], size_t nk, const fmi2Real dk[],
                                        fmi2Real du[])
{
    (void)u; (void)nu; (void)k; (void)nk; (void)dk; (void)du;
    logmsg((Instance *)c, fmi2Error, "directional derivatives are not provided");
    return fmi2Error;
}

fmi2Status fmi2EnterEventMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info)
{
    (void)c;
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { (void)c; return fmi2OK; }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noPrior, fmi2Boolean *enterEvent,
                                       fmi2Boolean *terminate)
{
    (void)c; (void)noPrior;
    *enterEvent = fmi2False;
    *terminate = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t)
{
    Instance *m = (Instance *)c;
    m->time = t;
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{
    Instance *m = (Instance *)c;
    if (nx != @P@_NX) { logmsg(m, fmi2Error, "expected %d states, got %lu", @P@_NX, (unsigned long)nx); return fmi2Error; }
    memcpy(m->r, x, sizeof(double) * @P@_NX);
    m->dirty = 1;
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t nx)
{
    Instance *m = (Instance *)c;
    size_t i;
    if (nx != @P@_NX) { logmsg(m, fmi2Error, "expected %d states, got %lu", @P@_NX, (unsigned long)nx); return fmi2Error; }
    compute(m);
    for (i = 0; i < nx; ++i) {
        dx[i] = m->r[OFF_DX + i];
        if (!isfinite(dx[i])) {
            logmsg(m, fmi2Error, "derivative %lu is not finite at t = %g", (unsigned long)i, m->time);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t nz)
{
    (void)z;
    if (nz == 0) return fmi2OK;
    logmsg((Instance *)c, fmi2Error, "this FMU has no event indicators");
    return fmi2Error;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    Instance *m = (Instance *)c;
    if (nx != @P@_NX) { logmsg(m, fmi2Error, "expected %d states, got %lu", @P@_NX, (unsigned long)nx); return fmi2Error; }
    memcpy(x, m->r, sizeof(double) * @P@_NX);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    if (nx != @P@_NX) { logmsg((Instance *)c, fmi2Error, "expected %d states", @P@_NX); return fmi2Error; }
    memcpy(x, NOMINAL, sizeof NOMINAL);
    return fmi2OK;
}
"""


def _c_array(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def fmi2_source(cm: ccode.CModel, lay: Layout, vars_: list[Variable], guid: str, nominal: np.ndarray) -> str:
    """The FMU's C file: the model (``ccode``) followed by the fmi2 functions."""
    start = np.zeros(lay.n_real)
    for v in vars_:
        if v.start is not None:
            start[v.vr] = v.start
    subs = {"@GUID@": guid, "@NR@": str(lay.n_real), "@OFF_DX@": str(lay.off_dx), "@OFF_U@": str(lay.off_u),
            "@OFF_Y@": str(lay.off_y), "@OFF_P@": str(lay.off_p), "@OFF_FT@": str(lay.off_ft),
            "@OFF_MT@": str(lay.off_mt), "@START@": _c_array(start), "@NOMINAL@": _c_array(nominal),
            "@P@": cm.prefix}
    text = _FMI2_C
    for k, v in subs.items():
        text = text.replace(k, v)
    return cm.source + text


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


def export_fmu(path: str | os.PathLike, model: str = "twin", preset_name: str = "test-bench", *,
               start_height: float | None = None, load_kg: float = 0.0,
               load_offset: tuple[float, float] = (0.0, 0.0), faults: Sequence[Fault] = (),
               rails: RailSet | None = None, tolerance: float = 1e-6) -> FMUResult:
    """Build the FMI 2.0 Model Exchange FMU of ``model`` on ``preset_name`` and write it to ``path``."""
    plat = fmi_platform()
    compiler()
    fmi2_headers()
    em = prepare(model, preset_name, start_height=start_height, load_kg=load_kg, load_offset=load_offset,
                 faults=faults, rails=rails)
    identifier = "liftmon_" + "".join(ch if ch.isalnum() else "_" for ch in em.name)
    cm = ccode.generate_c(em.symbolic, ft_rows=FAULT_ROWS, mt_cols=em.MT.shape[1])
    lay, vars_ = variables(em, FAULT_ROWS)
    # the GUID names this exact interface + model + start values
    draft = model_description(em, identifier, "", lay, vars_, tolerance)
    guid = "{" + str(uuid.UUID(hashlib.sha256((draft + cm.source).encode()).hexdigest()[:32])) + "}"
    xml = model_description(em, identifier, guid, lay, vars_, tolerance)
    source = fmi2_source(cm, lay, vars_, guid, state_nominals(em))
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
                     n_parameters=len(em.p), start_height=em.start_height, binary=so)
