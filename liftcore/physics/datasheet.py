"""A lift type from its datasheet: the numbers a maintainer has, and the full parameter set derived from them.

A maintainer knows an installation by its datasheet: travel and landings, rated speed, load and car
mass, the counterweight's balance, the roping, the sheave and ropes, the machine's catalogue data,
the rails and the guide shoes, the car's size. The twin needs about 60 parameters more (inertias,
rope and shoe stiffness, preloads, controller gains, the machine set's supports), which no datasheet
gives. :func:`derive` turns one into the other: each derived value says where it came from
(:class:`Source`: the datasheet field, the formula, or the typical value and why), and any value can
still be set in the datasheet's ``[overrides]`` (the API's ``overrides``: ``{"motor": {"resistance":
0.35}}``).

File format: TOML, one file per lift type, versioned (``format = "liftmon-lift-type"``, ``version =
1``). Every quantity's key ends in its unit (``rated_speed_m_s``, ``rope_diameter_m``), and each has a
range a lift's value lies in, so a unit slip (a speed in m/min, a diameter in mm) is refused with
the likely unit named, as is a missing field, an unknown one, and a datasheet whose numbers do not
make a lift (:func:`check_consistency`: the machine cannot hold the rated load, the rails end before the
travel, the counterweight has no room to travel). ``liftmon lift check FILE`` prints the derived
parameters with their sources. The two presets are two such files (``lift_types/``); derived from
its datasheet, the mid-rise reproduces the preset's twin within 1 % (tests/liftcore/test_datasheet.py).

Roping 1:1 or 2:1 (a pulley on the car, underslung or on its crosshead, and one on the counterweight:
``liftcore.physics.params.RopeParams``). What is not modelled is refused with the reason: roller guides
(the shoe model is a sliding pad).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from liftcore.physics.params import (
    BodyParams,
    ControllerParams,
    G,
    LiftParams,
    MachineSetParams,
    MotionParams,
    MotorParams,
    RailGeometry,
    RopeParams,
    ShoeParams,
    field_info,
)

FORMAT = "liftmon-lift-type"
VERSION = 1
LIFT_TYPES_DIR = Path(__file__).resolve().parent / "lift_types"


class DatasheetError(ValueError):
    """A datasheet that does not describe a lift liftmon can model; ``field`` names the culprit."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


@dataclass(frozen=True)
class Field:
    """One datasheet quantity: its unit, the range a lift's value lies in, and what it is."""

    unit: str
    lo: float
    hi: float
    doc: str
    required: bool = True
    #: a unit a value out of range is likely in: (name, factor to this unit)
    slips: tuple[tuple[str, float], ...] = ()


_MM = (("mm", 1e-3),)
_SPEED_SLIPS = (("m/min", 1 / 60),)
#: section -> key -> Field. The key's suffix is its unit.
SPEC: dict[str, dict[str, Field]] = {
    "travel": {
        "landings_m": Field("m", -5.0, 600.0, "heights of the landings (the car's guide reference point), lowest first"),
    },
    "ride": {
        "rated_speed_m_s": Field("m/s", 0.1, 10.0, "rated speed", slips=_SPEED_SLIPS),
        "acceleration_m_s2": Field("m/s^2", 0.1, 2.0, "acceleration of the speed profile"),
        "jerk_m_s3": Field("m/s^3", 0.1, 5.0, "jerk of the speed profile"),
    },
    "car": {
        "rated_load_kg": Field("kg", 5.0, 10000.0, "rated load"),
        "mass_kg": Field("kg", 10.0, 20000.0, "empty car with its sling"),
        "width_m": Field("m", 0.3, 6.0, "car size along the line between its rails (x)", slips=_MM),
        "depth_m": Field("m", 0.3, 6.0, "car size across it (y)", slips=_MM),
        "height_m": Field("m", 0.3, 6.0, "car height with its sling (z)", slips=_MM),
        "rail_gauge_m": Field("m", 0.3, 6.0, "distance between the car rails' guide faces (DBG)", slips=_MM),
        "shoe_spacing_m": Field("m", 0.1, 8.0, "vertical distance between the top and bottom guide shoes",
                                required=False, slips=_MM),
    },
    "counterweight": {
        "balance_percent": Field("%", 30.0, 60.0, "counterweight = car + this share of the rated load"),
        "rail_gauge_m": Field("m", 0.1, 3.0, "distance between the counterweight rails' guide faces",
                              required=False, slips=_MM),
    },
    "suspension": {
        "sheave_diameter_m": Field("m", 0.05, 1.5, "traction sheave diameter at the rope centres", slips=_MM),
        "ropes": Field("1", 1.0, 16.0, "number of suspension ropes"),
        "rope_diameter_m": Field("m", 0.003, 0.03, "nominal rope diameter", slips=_MM),
        "pulley_diameter_m": Field("m", 0.08, 1.5, "the car's and the counterweight's pulleys (2:1; default "
                                   "40 rope diameters, EN 81-20's least D/d)", required=False, slips=_MM),
        "car_pulleys": Field("1", 1.0, 4.0, "pulleys on the car (2:1; default 2: underslung)", required=False),
    },
    "machine": {
        "pole_pairs": Field("1", 1.0, 40.0, "the motor's pole pairs"),
        "rated_torque_n_m": Field("N m", 0.5, 20000.0, "rated torque"),
        "rated_current_a": Field("A", 0.5, 1000.0, "rated current (amplitude, per phase)"),
        "resistance_ohm": Field("Ohm", 1e-3, 50.0, "phase resistance", required=False),
        "inductance_h": Field("H", 1e-5, 1.0, "phase inductance (d = q)", required=False),
        "rotor_inertia_kg_m2": Field("kg m^2", 1e-4, 500.0, "rotor and sheave", required=False),
    },
    "rails": {
        "segment_length_m": Field("m", 0.3, 6.0, "length of one rail section (joints every this)"),
        "segments": Field("1", 2.0, 200.0, "rail sections per rail (default: enough for the travel)", required=False),
    },
}
#: text choices: section -> key -> allowed values
CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    "suspension": {"roping": ("1:1", "2:1"), "machine_position": ("above", "shaft")},
    "machine": {"type": ("gearless-pmsm",)},
    "rails": {"profile": ("T45/A", "T50/A", "T70/B", "T75/B", "T82/B", "T89/B", "T90/B", "T114/B", "T127-1/B",
                          "T127-2/B", "T140-1/B", "bench")},
    "guides": {"shoe": ("sliding", "roller")},
}
#: mass per metre of the rail profiles (ISO 7465), kg/m: reported, and the rails' weight on the pit
RAIL_MASS_PER_M = {"T45/A": 3.3, "T50/A": 5.0, "T70/B": 8.6, "T75/B": 8.2, "T82/B": 8.6, "T89/B": 12.3,
                   "T90/B": 13.7, "T114/B": 17.9, "T127-1/B": 22.0, "T127-2/B": 26.0, "T140-1/B": 31.6,
                   "bench": 1.0}


@dataclass(frozen=True)
class Source:
    """Where one parameter's value came from: ``kind`` is "datasheet", "derived", "typical" or
    "override"; ``how`` says from what (the field, the formula, or the typical value's reason)."""

    value: float
    unit: str
    kind: str
    how: str


@dataclass(frozen=True)
class Derived:
    """A lift type: its parameters and, per ``group.field``, where each value came from."""

    name: str
    params: LiftParams
    sources: dict[str, Source]
    landings: tuple[float, ...]

    def table(self) -> list[dict[str, Any]]:
        """One row per parameter, in the parameter set's order (what ``liftmon lift check`` prints)."""
        return [{"parameter": k, "value": s.value, "unit": s.unit, "source": s.kind, "how": s.how}
                for k, s in self.sources.items()]


# --- reading and checking -----------------------------------------------------------------------------

def load(path: str | Path) -> Derived:
    """The lift type of a datasheet file (:func:`derive`); a file that is no TOML is refused naming the line."""
    p = Path(path)
    try:
        sheet = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise DatasheetError(p.name, f"not a TOML datasheet: {exc}") from None
    return derive(sheet, default_name=p.stem)


def builtin(name: str) -> Derived:
    """One of the lift types shipped with liftmon (``lift_types/NAME.toml``)."""
    path = LIFT_TYPES_DIR / f"{name}.toml"
    if not path.exists():
        raise KeyError(f"unknown lift type {name!r}; choose one of {builtin_names()}")
    return load(path)


def builtin_names() -> list[str]:
    """The lift types shipped with liftmon (the package's files: read once per process)."""
    return list(_builtin_names())


@functools.lru_cache(maxsize=1)
def _builtin_names() -> tuple[str, ...]:
    return tuple(sorted(q.stem for q in LIFT_TYPES_DIR.glob("*.toml")))


@functools.lru_cache(maxsize=None)
def _builtin_cached(name: str) -> Derived:
    return builtin(name)


def builtin_params(name: str) -> LiftParams:
    """The parameters of a shipped lift type, derived once per process (they are immutable)."""
    return _builtin_cached(name).params


def builtin_landings(name: str) -> tuple[float, ...] | None:
    """The landings of a shipped lift type, None for a name that is none."""
    return _builtin_cached(name).landings if name in builtin_names() else None


def _number(section: str, key: str, value: Any, spec: Field) -> float:
    where = f"{section}.{key}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DatasheetError(where, f"must be a number in {spec.unit} ({spec.doc}), got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise DatasheetError(where, f"must be finite, got {value!r}")
    if not spec.lo <= x <= spec.hi:
        hint = ""
        for unit, factor in spec.slips:
            if spec.lo <= x * factor <= spec.hi:
                hint = f"; a value in {unit}? ({value:g} {unit} = {x * factor:g} {spec.unit})"
                break
        raise DatasheetError(where, f"{value:g} {spec.unit} is outside what a lift has "
                                    f"({spec.lo:g}..{spec.hi:g} {spec.unit}: {spec.doc}){hint}")
    return x


def read(sheet: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The datasheet's values by section, checked against :data:`SPEC` and :data:`CHOICES` (missing,
    unknown, out-of-range and mistyped fields refused, each naming the field)."""
    if sheet.get("format") != FORMAT:
        raise DatasheetError("format", f"must be {FORMAT!r}, got {sheet.get('format')!r}")
    if sheet.get("version") != VERSION:
        raise DatasheetError("version", f"version {sheet.get('version')!r} is not one this liftmon reads ({VERSION})")
    known_top = {"format", "version", "name", "description", "overrides"} | set(SPEC) | set(CHOICES)
    for key in sheet:
        if key not in known_top:
            raise DatasheetError(str(key), f"unknown section; the sections are {sorted(known_top)}")
    out: dict[str, dict[str, Any]] = {}
    for section in sorted(set(SPEC) | set(CHOICES)):
        given = sheet.get(section, {})
        if not isinstance(given, Mapping):
            raise DatasheetError(section, "must be a table of fields")
        fields, choices = SPEC.get(section, {}), CHOICES.get(section, {})
        for key in given:
            if key not in fields and key not in choices:
                raise DatasheetError(f"{section}.{key}", f"unknown field; {section} has {sorted(set(fields) | set(choices))}")
        values: dict[str, Any] = {}
        for key, spec in fields.items():
            if key not in given:
                if spec.required:
                    raise DatasheetError(f"{section}.{key}", f"missing ({spec.doc}, in {spec.unit})")
                continue
            if key == "landings_m":
                raw = given[key]
                if not isinstance(raw, list) or len(raw) < 2:
                    raise DatasheetError(f"{section}.{key}", "must list at least two landing heights (m)")
                values[key] = tuple(_number(section, key, v, spec) for v in raw)
                if any(b <= a for a, b in zip(values[key], values[key][1:])):
                    raise DatasheetError(f"{section}.{key}", f"landings must rise, lowest first: {list(raw)}")
            else:
                values[key] = _number(section, key, given[key], spec)
        for key, allowed in choices.items():
            if key not in given:
                raise DatasheetError(f"{section}.{key}", f"missing; one of {list(allowed)}")
            if given[key] not in allowed:
                raise DatasheetError(f"{section}.{key}", f"{given[key]!r} is not one of {list(allowed)}")
            values[key] = given[key]
        for whole in ("ropes", "pole_pairs", "segments", "car_pulleys"):
            if whole in values and values[whole] != int(values[whole]):
                raise DatasheetError(f"{section}.{whole}", f"must be a whole number, got {values[whole]:g}")
        out[section] = values
    return out


# --- deriving ----------------------------------------------------------------------------------------

#: the typical values a datasheet does not give, with their reasons (``Source.how``)
SPEED_LOOP_HZ = 4.0  # a gearless drive's commissioned speed loop: well above the rope's ~1 Hz ride, below its first mode
CURRENT_LOOP_HZ = 200.0  # the current loop's bandwidth, an order of magnitude above the speed loop's
SHOE_EXTRA_M = 0.5  # the sling's shoes sit this far beyond the car's height, top and bottom together
HITCH_ABOVE_SHOE_M = 0.2  # the rope hitch on the crosshead, just above the top shoes
SHEAVE_CLEARANCE_M = 0.9  # the sheave centre above the top hitch at the top landing (overtravel + sheave)
ROPE_FILL = 0.42  # metallic area of an 8x19 lift rope: about 0.42 d^2
ROPE_MODULUS = 1.0e11  # Pa: a stranded steel rope's modulus (a solid wire's 2.1e11, less the strands' lay)
HITCH_PER_ROPE = 4.0e6 / 6  # N/m per rope: the termination's compression spring
BRACKET_SPACING_M = 2.5  # rail brackets at most every 2.5 m (EN 81-20 practice)
LOAD_COM_ABOVE_FLOOR_M = 0.55  # a load's centre of mass above the car floor
#: the reference gearless machine the machine set is scaled from (mid-rise: 540 N m, 450 kg)
REFERENCE_MACHINE = {"torque": 540.0, "mass": 450.0, "rocking_inertia": 60.0, "support_stiffness": 4.0e7,
                     "support_damping": 4.0e4, "rocking_stiffness": 4.0e6, "rocking_damping": 4.0e3,
                     "sheave_offset": 0.25, "rotor_inertia": 6.0, "bearing_damping": 2.0, "sheave_radius": 0.16}
SLIDING_SHOES = ShoeParams(stiffness_head=5.0e5, stiffness_blade=5.0e5, preload_head=60.0, preload_blade=60.0,
                           damping_head=2.0e3, damping_blade=2.0e3, contact_smoothing=5.0,
                           sliding_velocity_scale=2.0e-3)
SLIDING_CW_PRELOAD_N = 40.0
SLIDING_MU = 0.15  # a lubricated polymer pad on a machined rail


def derive(sheet: Mapping[str, Any], default_name: str = "lift type") -> Derived:
    """The lift type's parameters from its datasheet (a parsed TOML mapping), every value with its
    :class:`Source`; refused (:class:`DatasheetError`) where the datasheet is incomplete, out of range,
    inconsistent or describes what liftmon does not model."""
    v = read(sheet)
    name = str(sheet.get("name", default_name))
    sus, car, cw, mach, rails_in = v["suspension"], v["car"], v["counterweight"], v["machine"], v["rails"]
    roping = 2 if sus["roping"] == "2:1" else 1
    if roping == 1:
        for key in ("pulley_diameter_m", "car_pulleys"):
            if key in sus:
                raise DatasheetError(f"suspension.{key}", "a 1:1 lift has no pulleys on its car or counterweight; "
                                                          "this field is for suspension.roping = \"2:1\"")
    if v["guides"]["shoe"] != "sliding":
        raise DatasheetError("guides.shoe", "roller guides are not modelled (the shoe model is a preloaded "
                                            "sliding pad with Coulomb friction, a roller has rolling resistance)")
    src: dict[str, Source] = {}

    def put(group: str, fld: str, value: float, kind: str, how: str) -> float:
        src[f"{group}.{fld}"] = Source(float(value), field_info(_GROUPS[group])[fld][0], kind, how)
        return float(value)

    landings = v["travel"]["landings_m"]
    motion = MotionParams(
        lowest=put("motion", "lowest", landings[0], "datasheet", "travel.landings_m (the lowest)"),
        highest=put("motion", "highest", landings[-1], "datasheet", "travel.landings_m (the highest)"),
        rated_speed=put("motion", "rated_speed", v["ride"]["rated_speed_m_s"], "datasheet", "ride.rated_speed_m_s"),
        acceleration=put("motion", "acceleration", v["ride"]["acceleration_m_s2"], "datasheet", "ride.acceleration_m_s2"),
        jerk=put("motion", "jerk", v["ride"]["jerk_m_s3"], "datasheet", "ride.jerk_m_s3"),
        rated_load=put("motion", "rated_load", car["rated_load_kg"], "datasheet", "car.rated_load_kg"))

    m, w, d, h = car["mass_kg"], car["width_m"], car["depth_m"], car["height_m"]
    spacing = car.get("shoe_spacing_m")
    half_spacing = put("cabin", "shoe_half_spacing", (spacing if spacing is not None else h + SHOE_EXTRA_M) / 2,
                       "datasheet" if spacing is not None else "derived",
                       "car.shoe_spacing_m / 2" if spacing is not None
                       else f"(car.height_m + {SHOE_EXTRA_M} m of sling) / 2")
    cabin = BodyParams(
        mass=put("cabin", "mass", m, "datasheet", "car.mass_kg"),
        inertia_x=put("cabin", "inertia_x", m * (d ** 2 + h ** 2) / 12, "derived", "a box of the car's size: m(d^2 + h^2)/12"),
        inertia_y=put("cabin", "inertia_y", m * (w ** 2 + h ** 2) / 12, "derived", "a box of the car's size: m(w^2 + h^2)/12"),
        inertia_z=put("cabin", "inertia_z", m * (w ** 2 + d ** 2) / 12, "derived", "a box of the car's size: m(w^2 + d^2)/12"),
        com_height=put("cabin", "com_height", 0.0, "typical", "the empty car's centre of mass between its shoes"),
        half_gauge=put("cabin", "half_gauge", car["rail_gauge_m"] / 2, "datasheet", "car.rail_gauge_m / 2"),
        shoe_half_spacing=half_spacing,
        hitch_height=put("cabin", "hitch_height", half_spacing + HITCH_ABOVE_SHOE_M, "derived",
                         f"shoe_half_spacing + {HITCH_ABOVE_SHOE_M} m: the hitch on the crosshead"))

    cw_mass = m + cw["balance_percent"] / 100.0 * car["rated_load_kg"]
    cw_gauge = cw.get("rail_gauge_m", car["rail_gauge_m"] / 2)
    cw_half_spacing = max(half_spacing - 0.4, 0.1)
    cw_h, cw_d = 2 * cw_half_spacing, 0.2
    cw_w = cw_gauge
    counterweight = BodyParams(
        mass=put("counterweight", "mass", cw_mass, "derived",
                 f"car.mass_kg + counterweight.balance_percent x car.rated_load_kg = {m:g} + "
                 f"{cw['balance_percent']:g} % x {car['rated_load_kg']:g} kg"),
        inertia_x=put("counterweight", "inertia_x", cw_mass * (cw_d ** 2 + cw_h ** 2) / 12, "derived",
                      f"a frame {cw_w:g} x {cw_d:g} x {cw_h:g} m: m(d^2 + h^2)/12"),
        inertia_y=put("counterweight", "inertia_y", cw_mass * (cw_w ** 2 + cw_h ** 2) / 12, "derived",
                      f"a frame {cw_w:g} x {cw_d:g} x {cw_h:g} m: m(w^2 + h^2)/12"),
        inertia_z=put("counterweight", "inertia_z", cw_mass * (cw_w ** 2 + cw_d ** 2) / 12, "derived",
                      f"a frame {cw_w:g} x {cw_d:g} x {cw_h:g} m: m(w^2 + d^2)/12"),
        com_height=put("counterweight", "com_height", 0.0, "typical", "filler weights centred between the shoes"),
        half_gauge=put("counterweight", "half_gauge", cw_gauge / 2,
                       "datasheet" if "rail_gauge_m" in cw else "typical",
                       "counterweight.rail_gauge_m / 2" if "rail_gauge_m" in cw else "half the car's rail gauge, / 2"),
        shoe_half_spacing=put("counterweight", "shoe_half_spacing", cw_half_spacing, "typical",
                              "the car's less 0.4 m: a counterweight frame is shorter than the car's sling"),
        hitch_height=put("counterweight", "hitch_height", cw_half_spacing + HITCH_ABOVE_SHOE_M, "derived",
                         f"shoe_half_spacing + {HITCH_ABOVE_SHOE_M} m"))

    shoes = SLIDING_SHOES
    cw_shoes = dataclasses.replace(shoes, preload_head=SLIDING_CW_PRELOAD_N, preload_blade=SLIDING_CW_PRELOAD_N)
    for group, pads, preload_note in (("cabin_shoes", shoes, ""),
                                      ("counterweight_shoes", cw_shoes, "; a lighter preload on the counterweight")):
        for f in dataclasses.fields(pads):
            put(group, f.name, getattr(pads, f.name), "typical",
                "guides.shoe = sliding: a polymer pad lift shoe" + (preload_note if "preload" in f.name else ""))

    n_ropes, dia = sus["ropes"], sus["rope_diameter_m"]
    r = sus["sheave_diameter_m"] / 2
    rope = RopeParams(
        roping=put("rope", "roping", roping, "datasheet", "suspension.roping"),
        axial_stiffness=put("rope", "axial_stiffness", n_ropes * ROPE_FILL * dia ** 2 * ROPE_MODULUS, "derived",
                            f"suspension.ropes x {ROPE_FILL} d^2 (metallic area) x {ROPE_MODULUS:.0e} Pa"),
        hitch_stiffness=put("rope", "hitch_stiffness", n_ropes * HITCH_PER_ROPE, "typical",
                            f"{HITCH_PER_ROPE:.3g} N/m per rope: the terminations' springs"),
        damping_ratio_time=put("rope", "damping_ratio_time", 1.0e-3, "typical", "steel ropes' internal damping"),
        sheave_height=put("rope", "sheave_height", motion.highest + cabin.hitch_height + SHEAVE_CLEARANCE_M,
                          "derived", f"top landing + hitch_height + {SHEAVE_CLEARANCE_M} m (overtravel, sheave)"),
        sheave_radius=put("rope", "sheave_radius", r, "datasheet", "suspension.sheave_diameter_m / 2"),
        **_pulleys(sus, roping, dia, motion.rated_speed, put))
    r_car = rope.car_radius  # the car's travel per radian of the sheave

    torque, current, pp = mach["rated_torque_n_m"], mach["rated_current_a"], mach["pole_pairs"]
    kt = torque / current
    scale = torque / REFERENCE_MACHINE["torque"]
    ref = REFERENCE_MACHINE
    mass_m = ref["mass"] * scale ** 0.75
    radius_scale = r / ref["sheave_radius"]
    rotor = mach.get("rotor_inertia_kg_m2")
    machine = MachineSetParams(
        mass=put("machine", "mass", mass_m, "typical", "the reference gearless machine (540 N m, 450 kg) "
                                                       "scaled by rated torque^0.75"),
        rocking_inertia=put("machine", "rocking_inertia", ref["rocking_inertia"] * (mass_m / ref["mass"]) * radius_scale ** 2,
                            "typical", "the reference machine's, scaled by mass and sheave radius^2"),
        support_stiffness=put("machine", "support_stiffness", ref["support_stiffness"] * mass_m / ref["mass"],
                              "typical", "the reference machine's, scaled by mass (the same support frequency)"),
        support_damping=put("machine", "support_damping", ref["support_damping"] * mass_m / ref["mass"], "typical",
                            "the reference machine's, scaled by mass"),
        rocking_stiffness=put("machine", "rocking_stiffness", ref["rocking_stiffness"] * (mass_m / ref["mass"]) * radius_scale ** 2,
                              "typical", "the reference machine's, scaled like the rocking inertia"),
        rocking_damping=put("machine", "rocking_damping", ref["rocking_damping"] * (mass_m / ref["mass"]) * radius_scale ** 2,
                            "typical", "the reference machine's, scaled like the rocking inertia"),
        sheave_offset=put("machine", "sheave_offset", ref["sheave_offset"] * radius_scale, "typical",
                          "the reference machine's, scaled by sheave radius"),
        rotor_inertia=put("machine", "rotor_inertia", rotor if rotor is not None else ref["rotor_inertia"] * scale * radius_scale,
                          "datasheet" if rotor is not None else "typical",
                          "machine.rotor_inertia_kg_m2" if rotor is not None
                          else "the reference machine's, scaled by rated torque and sheave radius"),
        bearing_damping=put("machine", "bearing_damping", ref["bearing_damping"] * scale, "typical",
                            "the reference machine's, scaled by rated torque"))

    omega_rated = motion.rated_speed / r_car
    res = mach.get("resistance_ohm")
    if res is None:  # copper loss at rated current a quarter of the rated power: a low-speed gearless machine
        res = 0.25 * torque * omega_rated / (1.5 * current ** 2)
    ind = mach.get("inductance_h", res * 0.023)
    motor = MotorParams(
        pole_pairs=put("motor", "pole_pairs", pp, "datasheet", "machine.pole_pairs"),
        flux_linkage=put("motor", "flux_linkage", kt / (1.5 * pp), "derived",
                         "kt / (1.5 p), kt = machine.rated_torque_n_m / machine.rated_current_a"),
        resistance=put("motor", "resistance", res, "datasheet" if "resistance_ohm" in mach else "typical",
                       "machine.resistance_ohm" if "resistance_ohm" in mach
                       else "copper loss at rated current 25 % of the rated power (a low-speed gearless machine)"),
        inductance_d=put("motor", "inductance_d", ind, "datasheet" if "inductance_h" in mach else "typical",
                         "machine.inductance_h" if "inductance_h" in mach else "R x 23 ms (electrical time constant)"),
        inductance_q=put("motor", "inductance_q", ind, "datasheet" if "inductance_h" in mach else "typical",
                         "machine.inductance_h" if "inductance_h" in mach else "R x 23 ms (electrical time constant)"))

    pulley_mass = (rope.pulley_inertia_cabin + rope.pulley_inertia_cw) / rope.pulley_radius ** 2
    j_eff = machine.rotor_inertia + (m + cw_mass + car["rated_load_kg"] + pulley_mass) * r_car ** 2
    w_s, w_c = 2 * math.pi * SPEED_LOOP_HZ, 2 * math.pi * CURRENT_LOOP_HZ
    kp = j_eff * w_s / kt
    controller = ControllerParams(
        speed_kp=put("controller", "speed_kp", kp, "derived",
                     f"J_eff w / kt for a {SPEED_LOOP_HZ:g} Hz speed loop, J_eff = rotor + (car + counterweight "
                     f"+ rated load{' + pulleys' if roping == 2 else ''}) (r/{roping})^2 = {j_eff:.3g} kg m^2"),
        speed_ki=put("controller", "speed_ki", kp * w_s / 4.3, "derived", "its zero at a 4.3th of the bandwidth"),
        current_kp=put("controller", "current_kp", motor.inductance_q * w_c, "derived",
                       f"L w for a {CURRENT_LOOP_HZ:g} Hz current loop"),
        current_ki=put("controller", "current_ki", motor.resistance * w_c, "derived",
                       f"R w for a {CURRENT_LOOP_HZ:g} Hz current loop"))

    seg = rails_in["segment_length_m"]
    needed = math.ceil((motion.highest + half_spacing + 1e-9) / seg)
    n_seg = rails_in.get("segments", needed)
    rails = RailGeometry(
        bottom=put("cabin_rails", "bottom", 0.0, "typical", "the rails stand on the pit floor, height 0"),
        segment_length=put("cabin_rails", "segment_length", seg, "datasheet", "rails.segment_length_m"),
        n_segments=put("cabin_rails", "n_segments", n_seg, "datasheet" if "segments" in rails_in else "derived",
                       "rails.segments" if "segments" in rails_in
                       else "enough sections for the top landing and the top shoes"),
        bracket_half_span=put("cabin_rails", "bracket_half_span", min(seg / 2, BRACKET_SPACING_M / 2), "typical",
                              f"brackets every {BRACKET_SPACING_M:g} m at most, at least one per section"),
        mu_nominal=put("cabin_rails", "mu_nominal", SLIDING_MU, "typical",
                       f"guides.shoe = sliding on {rails_in['profile']} "
                       f"({RAIL_MASS_PER_M[rails_in['profile']]:g} kg/m), lubricated"))
    for fld in ("bottom", "segment_length", "n_segments", "bracket_half_span", "mu_nominal"):
        s = src[f"cabin_rails.{fld}"]
        src[f"counterweight_rails.{fld}"] = dataclasses.replace(s, how=s.how + " (as the car's)")
    load_height = -h / 2 + LOAD_COM_ABOVE_FLOOR_M
    src["load_height"] = Source(load_height, "m", "derived", f"the car floor (half the car's height below its "
                                                             f"centre) + {LOAD_COM_ABOVE_FLOOR_M} m")

    groups: dict[str, Any] = dict(cabin=cabin, counterweight=counterweight, cabin_shoes=shoes, counterweight_shoes=cw_shoes, rope=rope,
                  machine=machine, motor=motor, controller=controller, cabin_rails=rails, counterweight_rails=rails,
                  motion=motion)
    overrides = sheet.get("overrides", {})
    if isinstance(overrides, Mapping) and "load_height" in overrides:  # the one parameter outside a group
        overrides = dict(overrides)
        value = overrides.pop("load_height")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DatasheetError("overrides.load_height", f"must be a number in m, got {value!r}")
        load_height = float(value)
        src["load_height"] = Source(load_height, "m", "override", "overrides.load_height")
    groups = _apply_overrides(groups, overrides, src)
    check_consistency(groups, v, name)
    try:
        params = LiftParams(name, load_height=load_height, **groups)
    except ValueError as exc:
        raise DatasheetError("travel.landings_m", str(exc)) from None
    return Derived(name, params, dict(sorted(src.items(), key=lambda kv: _ORDER.get(kv[0].split(".")[0], 99))),
                   tuple(landings))


PULLEY_D_PER_ROPE_D = 40  # EN 81-20: pulleys and sheaves at least 40 rope diameters
PULLEY_RIM_KG_PER_M2 = 160.0  # a cast pulley's mass per square metre of its diameter (a 0.4 m pulley: 26 kg)
PULLEY_BEARING_TORQUE_N_M = 0.5  # a pulley's sealed rolling bearings' drag at rated speed


def _pulleys(sus: Mapping[str, Any], roping: int, rope_dia: float, rated_speed: float, put: Any) -> dict[str, float]:
    """The 2:1 bodies' pulleys: their radius, inertia and bearing loss (nothing for 1:1)."""
    if roping == 1:
        none = {f: 0.0 for f in ("pulley_inertia_cabin", "pulley_inertia_cw", "pulley_damping_cabin", "pulley_damping_cw")}
        none["pulley_radius"] = RopeParams.pulley_radius
        return {f: put("rope", f, x, "derived", "suspension.roping = 1:1: no pulleys on the car or counterweight")
                for f, x in none.items()}
    given = "pulley_diameter_m" in sus
    d = sus["pulley_diameter_m"] if given else PULLEY_D_PER_ROPE_D * rope_dia
    n_car = int(sus.get("car_pulleys", 2))
    # a ring-like cast pulley: inertia m (d/2)^2 x 0.7 (rim, hub and spokes)
    one = PULLEY_RIM_KG_PER_M2 * d * d * 0.7 * (d / 2) ** 2
    omega = rated_speed / (d / 2)  # a pulley on a 2:1 body turns at the body's speed over its radius
    out = {"pulley_radius": put("rope", "pulley_radius", d / 2, "datasheet" if given else "typical",
                                "suspension.pulley_diameter_m / 2" if given
                                else f"{PULLEY_D_PER_ROPE_D} rope diameters (EN 81-20's least D/d) / 2"),
           "pulley_inertia_cabin": put("rope", "pulley_inertia_cabin", n_car * one, "derived",
                                       f"{n_car} cast pulley(s) of {d:g} m ({PULLEY_RIM_KG_PER_M2:g} kg/m^2 x d^2): "
                                       "0.7 m (d/2)^2 each" + ("" if "car_pulleys" in sus else
                                                               "; 2 on the car: underslung")),
           "pulley_inertia_cw": put("rope", "pulley_inertia_cw", one, "derived",
                                    f"one cast pulley of {d:g} m: 0.7 m (d/2)^2"),
           "pulley_damping_cabin": put("rope", "pulley_damping_cabin", n_car * PULLEY_BEARING_TORQUE_N_M / omega,
                                       "typical", f"{n_car} x {PULLEY_BEARING_TORQUE_N_M:g} N m of bearing drag "
                                                  "at rated speed, as a viscous loss"),
           "pulley_damping_cw": put("rope", "pulley_damping_cw", PULLEY_BEARING_TORQUE_N_M / omega,
                                    "typical", f"{PULLEY_BEARING_TORQUE_N_M:g} N m of bearing drag at rated "
                                               "speed, as a viscous loss")}
    return out


_GROUPS = {"cabin": BodyParams, "counterweight": BodyParams, "cabin_shoes": ShoeParams,
           "counterweight_shoes": ShoeParams, "rope": RopeParams, "machine": MachineSetParams, "motor": MotorParams,
           "controller": ControllerParams, "cabin_rails": RailGeometry, "counterweight_rails": RailGeometry,
           "motion": MotionParams}
_ORDER = {g: i for i, g in enumerate(["motion", *[g for g in _GROUPS if g != "motion"], "load_height"])}


def _apply_overrides(groups: dict[str, Any], overrides: Any, src: dict[str, Source]) -> dict[str, Any]:
    if not isinstance(overrides, Mapping):
        raise DatasheetError("overrides", "must be a table of parameter groups")
    out = dict(groups)
    for group, values in overrides.items():
        if group not in _GROUPS or not isinstance(values, Mapping):
            raise DatasheetError(f"overrides.{group}", f"unknown parameter group; one of {sorted(_GROUPS)}")
        info = field_info(_GROUPS[group])
        for fld, value in values.items():
            if fld not in info:
                raise DatasheetError(f"overrides.{group}.{fld}", f"unknown parameter; {group} has {sorted(info)}")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise DatasheetError(f"overrides.{group}.{fld}", f"must be a number in {info[fld][0]}, got {value!r}")
            src[f"{group}.{fld}"] = Source(float(value), info[fld][0], "override", f"overrides.{group}.{fld}")
        try:
            out[group] = dataclasses.replace(out[group], **{k: float(x) for k, x in values.items()})
        except (ValueError, TypeError) as exc:
            raise DatasheetError(f"overrides.{group}", str(exc)) from None
    return out


def check_consistency(groups: Mapping[str, Any], v: Mapping[str, Mapping[str, Any]], name: str) -> None:
    """Refuse a datasheet whose numbers do not make a lift, naming them: the machine cannot hold the
    rated load (the worst out-of-balance, at the rated acceleration, needs more than twice the rated
    torque: a drive's peak); the rails end before the travel does (with the shoes above the top
    landing); the counterweight has no room to travel (it moves as far as the car, and hangs below the
    sheave as the car does)."""
    motion, cabin, cw, rope, rails = (groups[k] for k in ("motion", "cabin", "counterweight", "rope", "cabin_rails"))
    balance = cw.mass - cabin.mass
    worst = max(motion.rated_load - balance, balance)  # kg out of balance: the car full, or empty
    moving = cabin.mass + cw.mass + motion.rated_load
    need = (worst * G + moving * motion.acceleration) * rope.car_radius
    torque = v["machine"]["rated_torque_n_m"]
    if need > 2.0 * torque:
        roped = f" roped {int(rope.roping)}:1" if rope.roping != 1 else ""
        raise DatasheetError("machine.rated_torque_n_m",
                             f"{torque:g} N m cannot move the rated load: {worst:.0f} kg out of balance at "
                             f"{motion.acceleration:g} m/s^2 on a {2 * rope.sheave_radius:g} m sheave{roped} needs "
                             f"{need:.0f} N m, more than twice the rated torque")
    top = rails.bottom + rails.segment_length * rails.n_segments
    if motion.highest + cabin.shoe_half_spacing > top:
        raise DatasheetError("rails.segments",
                             f"rails of {int(rails.n_segments)} x {rails.segment_length:g} m end at {top:g} m, below "
                             f"the top shoes at the top landing ({motion.highest:g} + {cabin.shoe_half_spacing:g} m)")
    travel = motion.highest - motion.lowest
    room = rope.sheave_height - cw.hitch_height - cw.shoe_half_spacing
    if travel > room:
        raise DatasheetError("travel.landings_m",
                             f"the counterweight travels {travel:g} m with the car but has {room:.2f} m below the "
                             f"sheave ({rope.sheave_height:g} m, less its frame): it cannot pass the car's travel")
