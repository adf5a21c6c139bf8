"""Typed, immutable parameter sets of a traction lift (1:1 or 2:1 roping), with presets.

Every field carries its unit and a one-line doc in its metadata (``field_info``). Values are SI.
Heights are metres along the rails above the bottom landing, measured at the body's *guide
reference point*: the midpoint between its top and bottom guide shoes. A rail defect at height h
therefore shows up in friction-versus-height centred on h (see ``liftcore.physics.rails``).

Two presets written here (the other shipped lift types are datasheets, ``liftcore.physics.datasheet``):

``test-bench``
    The paper's scaled bench (section 4.3): about 2.5 m of rail, about 1.8 m of travel, cabin and
    counterweight each guided by two rails of four segments, one joint at 1.25 m. Masses, motor
    and rope are those of a bench built from a small servo PMSM and a 4 mm steel cable; where the
    paper gives a figure (first rope mode 10-30 Hz, travel, joint height) we match it.
``mid-rise``
    A full-size machine-room-less lift: 630 kg rated load, 1.0 m/s, about 20 m travel, 5 m rail
    segments, gearless PMSM, six 8 mm ropes. Values follow EN 81-20 practice (counterweight =
    car + 50 % of the rated load) and typical catalogue data of gearless machines.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

G = 9.80665  # m/s², standard gravity


def p(value: float, unit: str, doc: str) -> Any:
    """A dataclass field with a default, its unit and a one-line doc."""
    return field(default=value, metadata={"unit": unit, "doc": doc})


def field_info(obj_or_cls: Any) -> dict[str, tuple[str, str]]:
    """Map each field name of a parameter dataclass to (unit, doc)."""
    return {f.name: (f.metadata.get("unit", ""), f.metadata.get("doc", ""))
            for f in dataclasses.fields(obj_or_cls)}


class _Validated:
    """Reject non-finite or non-positive values where a quantity must be positive."""

    _may_be_zero_or_negative: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]  # a mixin of dataclasses only
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError(f"{type(self).__name__}.{f.name} must be a number "
                                f"({f.metadata.get('unit', '')}), got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {value!r}")
            if f.name not in self._may_be_zero_or_negative and value <= 0:
                raise ValueError(
                    f"{type(self).__name__}.{f.name} must be > 0 "
                    f"({f.metadata.get('unit', '')}), got {value!r}")


@dataclass(frozen=True)
class BodyParams(_Validated):
    """A guided body (cabin or counterweight): rigid, with four guide shoes.

    Shoes sit at (±half_gauge, 0, ±shoe_half_spacing) from the guide reference point; the rope
    hitch at (0, 0, hitch_height).
    """

    mass: float = p(30.0, "kg", "mass of the empty body (car frame and car, or counterweight)")
    inertia_x: float = p(1.0, "kg m²", "moment of inertia about the x axis (rail-to-rail) at the centre of mass")
    inertia_y: float = p(1.0, "kg m²", "moment of inertia about the y axis at the centre of mass")
    inertia_z: float = p(1.0, "kg m²", "moment of inertia about the vertical axis at the centre of mass")
    com_height: float = p(0.0, "m", "height of the empty body's centre of mass above the guide reference point")
    half_gauge: float = p(0.3, "m", "half the distance between the two rails' guide faces")
    shoe_half_spacing: float = p(0.12, "m", "half the vertical distance between top and bottom shoes")
    hitch_height: float = p(0.2, "m", "height of the rope hitch above the guide reference point")
    _may_be_zero_or_negative = ("com_height",)


@dataclass(frozen=True)
class ShoeParams(_Validated):
    """Sliding guide shoe: a U-shaped polymer pad preloaded on the rail head and on both blade faces.

    Each face is a unilateral, preloaded spring-damper: normal force N = smax(N0 + k*delta) where
    smax is a smooth max(., 0) of width ``contact_smoothing`` (so a pad can lift off).
    """

    stiffness_head: float = p(1.0e5, "N/m", "pad stiffness normal to the rail head (x, rail-to-rail)")
    stiffness_blade: float = p(1.0e5, "N/m", "pad stiffness normal to each blade face (y)")
    preload_head: float = p(10.0, "N", "pad preload on the rail head")
    preload_blade: float = p(10.0, "N", "pad preload on each blade face")
    damping_head: float = p(200.0, "N s/m", "pad damping normal to the rail head")
    damping_blade: float = p(200.0, "N s/m", "pad damping normal to each blade face")
    contact_smoothing: float = p(1.0, "N", "width of the smooth max() that lets a pad lift off")
    sliding_velocity_scale: float = p(2.0e-3, "m/s", "velocity scale of the tanh() regularising Coulomb friction")


@dataclass(frozen=True)
class RopeParams(_Validated):
    """Elastic suspension, 1:1 or 2:1 roped.

    1:1: each side's ropes run from the sheave straight down to the body's hitch. 2:1: from the
    sheave down round a pulley on the body (the car's, the counterweight's) and up to a fixed dead
    end in the shaft, so the body moves at half the rope's speed, hangs on two falls, and each fall
    carries half its weight. Either way one side's ropes are one spring of stiffness
    k = 1 / (n L / EA + 1/k_hitch) between the sheave and the body (n the roping factor, L the span
    from the sheave to the hitch or pulley, n L the rope that stretches).
    """

    axial_stiffness: float = p(8.0e5, "N", "EA of all ropes of one fall together")
    hitch_stiffness: float = p(5.0e5, "N/m", "stiffness of the rope terminations (hitch springs), per side")
    damping_ratio_time: float = p(2.0e-4, "s", "stiffness-proportional damping: c = this * k(L)")
    sheave_height: float = p(2.75, "m", "height of the sheave centre above the bottom landing reference")
    sheave_radius: float = p(0.05, "m", "traction sheave radius (rope centre)")
    roping: float = p(1, "1", "roping factor: 1 (1:1) or 2 (2:1, a pulley on the car and on the counterweight)")
    pulley_radius: float = p(0.2, "m", "radius of the bodies' pulleys (rope centre; 2:1 only)")
    pulley_inertia_cabin: float = p(0.0, "kg m²", "inertia of the car's pulleys together (2:1 only; their mass is in the car's)")
    pulley_inertia_cw: float = p(0.0, "kg m²", "inertia of the counterweight's pulleys together (2:1 only)")
    pulley_damping_cabin: float = p(0.0, "N m s/rad", "viscous loss of the car's pulley bearings together (2:1 only)")
    pulley_damping_cw: float = p(0.0, "N m s/rad", "viscous loss of the counterweight's pulley bearings (2:1 only)")
    _may_be_zero_or_negative = ("pulley_inertia_cabin", "pulley_inertia_cw", "pulley_damping_cabin",
                                "pulley_damping_cw")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.roping not in (1, 2):
            raise ValueError(f"RopeParams.roping must be 1 (1:1) or 2 (2:1), got {self.roping!r}")
        for name in self._may_be_zero_or_negative:
            value = getattr(self, name)
            if value < 0:
                raise ValueError(f"RopeParams.{name} must be >= 0, got {value!r}")
            if self.roping == 1 and value != 0:
                raise ValueError(f"RopeParams.{name} is {value!r} but a 1:1 lift has no pulleys on its "
                                 "bodies: it must be 0")

    @property
    def car_radius(self) -> float:
        """Car travel per radian of the sheave (m/rad): the sheave radius over the roping factor."""
        return self.sheave_radius / self.roping


@dataclass(frozen=True)
class MachineSetParams(_Validated):
    """Machine set (motor + sheave + bedplate) on elastic supports: vertical z_m and rocking alpha_m."""

    mass: float = p(25.0, "kg", "mass of the machine set moving on its supports")
    rocking_inertia: float = p(0.4, "kg m²", "moment of inertia about the rocking axis (parallel to the sheave axis)")
    support_stiffness: float = p(5.0e6, "N/m", "vertical stiffness of the supports")
    support_damping: float = p(2.0e3, "N s/m", "vertical damping of the supports")
    rocking_stiffness: float = p(5.0e4, "N m/rad", "rocking stiffness of the supports")
    rocking_damping: float = p(20.0, "N m s/rad", "rocking damping of the supports")
    sheave_offset: float = p(0.06, "m", "horizontal offset of the sheave centre from the support centre")
    rotor_inertia: float = p(0.012, "kg m²", "inertia of rotor + sheave (+ ropes referred to the sheave)")
    bearing_damping: float = p(0.02, "N m s/rad", "viscous loss of the bearings and seals")


@dataclass(frozen=True)
class MotorParams(_Validated):
    """Permanent-magnet synchronous machine in the rotor (dq) frame, amplitude-invariant."""

    pole_pairs: float = p(5.0, "1", "number of pole pairs")
    flux_linkage: float = p(0.08, "Wb", "permanent-magnet flux linkage psi")
    resistance: float = p(0.5, "Ohm", "stator phase resistance")
    inductance_d: float = p(2.0e-3, "H", "d-axis inductance")
    inductance_q: float = p(2.0e-3, "H", "q-axis inductance")


@dataclass(frozen=True)
class ControllerParams(_Validated):
    """Field-oriented control: speed PI -> i_q reference (i_d reference 0), current PIs -> v_q, v_d.

    The current PIs include the usual back-EMF and cross-coupling feed-forward.
    """

    speed_kp: float = p(10.0, "A s/rad", "speed PI proportional gain")
    speed_ki: float = p(80.0, "A/rad", "speed PI integral gain")
    current_kp: float = p(2.5, "V/A", "current PI proportional gain (L * current bandwidth)")
    current_ki: float = p(625.0, "V/(A s)", "current PI integral gain (R * current bandwidth)")


@dataclass(frozen=True)
class RailGeometry(_Validated):
    """Rails as segments joined at fixed heights; every guided body has two rails."""

    bottom: float = p(0.0, "m", "height of the bottom end of the rails")
    segment_length: float = p(0.625, "m", "length of one rail segment (joints every segment_length)")
    n_segments: float = p(4, "1", "number of segments per rail")
    bracket_half_span: float = p(0.3125, "m", "distance from a joint to the nearest brackets (a misaligned joint bends the rail over +-this)")
    mu_nominal: float = p(0.20, "1", "nominal equivalent friction coefficient mu_eq of a healthy, lubricated rail")
    _may_be_zero_or_negative = ("bottom",)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_segments != int(self.n_segments):
            raise ValueError(f"RailGeometry.n_segments must be a whole number, got {self.n_segments!r}")

    @property
    def top(self) -> float:
        return self.bottom + self.segment_length * self.n_segments

    @property
    def joints(self) -> tuple[float, ...]:
        return tuple(self.bottom + self.segment_length * k for k in range(1, int(self.n_segments)))


@dataclass(frozen=True)
class MotionParams(_Validated):
    """Travel limits and the ride profile used for trips."""

    lowest: float = p(0.35, "m", "lowest height of the cabin guide reference point (bottom landing)")
    highest: float = p(2.15, "m", "highest height of the cabin guide reference point (top landing)")
    rated_speed: float = p(0.5, "m/s", "rated speed")
    acceleration: float = p(0.5, "m/s²", "acceleration limit of the speed reference")
    jerk: float = p(1.0, "m/s³", "jerk limit of the speed reference")
    rated_load: float = p(20.0, "kg", "rated load")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.lowest < self.highest:
            raise ValueError(f"MotionParams.lowest ({self.lowest} m) must be below highest ({self.highest} m)")


#: the override group of the lift's own numbers (its load height), beside the sub-systems' groups
LIFT_GROUP = "lift"


@dataclass(frozen=True)
class LiftParams:
    """One lift: every sub-system's parameters. Immutable; derive variants with ``replace``."""

    name: str
    cabin: BodyParams
    counterweight: BodyParams
    cabin_shoes: ShoeParams
    counterweight_shoes: ShoeParams
    rope: RopeParams
    machine: MachineSetParams
    motor: MotorParams
    controller: ControllerParams
    cabin_rails: RailGeometry
    counterweight_rails: RailGeometry
    motion: MotionParams
    load_height: float = p(0.0, "m", "height of a load's centre of mass above the cabin guide reference point")

    def __post_init__(self) -> None:
        # the travel must keep every shoe on its rails and every rope hitch below the sheave
        for body, rails, lo, hi in (
                (self.cabin, self.cabin_rails, self.motion.lowest, self.motion.highest),
                (self.counterweight, self.counterweight_rails,
                 self.motion.lowest, self.motion.highest)):
            if lo - body.shoe_half_spacing < rails.bottom or hi + body.shoe_half_spacing > rails.top:
                raise ValueError(
                    f"{self.name}: travel {lo}..{hi} m with shoes +-{body.shoe_half_spacing} m leaves "
                    f"the rails ({rails.bottom}..{rails.top} m)")
        if self.motion.highest + self.cabin.hitch_height >= self.rope.sheave_height:
            raise ValueError(f"{self.name}: the cabin hitch at the top landing reaches the sheave "
                             f"({self.rope.sheave_height} m)")

    def replace(self, **changes: Any) -> "LiftParams":
        """A copy with whole sub-systems replaced, e.g. ``replace(motor=MotorParams(...))``."""
        return dataclasses.replace(self, **changes)

    def with_overrides(self, overrides: Mapping[str, Mapping[str, float]]) -> "LiftParams":
        """A copy with individual fields overridden: ``{"motor": {"resistance": 0.6}}``; the lift's own
        numbers (``load_height``) in the group ``lift``: ``{"lift": {"load_height": -0.6}}``.

        Unknown sub-systems or fields raise ``KeyError`` naming them.
        """
        changes: dict[str, Any] = {}
        for group, values in overrides.items():
            if group == LIFT_GROUP:
                unknown = set(values) - {"load_height"}
                if unknown:
                    raise KeyError(f"unknown parameter(s) {sorted(unknown)} in group {group!r}")
                if "load_height" in values:
                    value = values["load_height"]
                    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                        raise ValueError(f"lift.load_height must be a finite number (m), got {value!r}")
                    changes["load_height"] = float(value)
                continue
            if group not in {f.name for f in dataclasses.fields(self)} or group in ("name", "load_height"):
                raise KeyError(f"unknown parameter group {group!r}")
            sub = getattr(self, group)
            known = {f.name for f in dataclasses.fields(sub)}
            unknown = set(values) - known
            if unknown:
                raise KeyError(f"unknown parameter(s) {sorted(unknown)} in group {group!r}")
            changes[group] = dataclasses.replace(sub, **values)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def overrides_from(self, base: "LiftParams") -> dict[str, dict[str, float]]:
        """The overrides that make ``base`` into this lift (``base.with_overrides(them)`` equals it but
        for the name): every field whose value differs, by group."""
        out: dict[str, dict[str, float]] = {}
        for f in dataclasses.fields(self):
            if f.name == "name":
                continue
            mine, theirs = getattr(self, f.name), getattr(base, f.name)
            if f.name == "load_height":
                if mine != theirs:
                    out.setdefault(LIFT_GROUP, {})["load_height"] = float(mine)
                continue
            diff = {g.name: float(getattr(mine, g.name)) for g in dataclasses.fields(mine)
                    if getattr(mine, g.name) != getattr(theirs, g.name)}
            if diff:
                out[f.name] = diff
        return out


def _test_bench() -> LiftParams:
    # Cabin: a 0.6 m x 0.6 m x 0.6 m steel frame car of 30 kg; rails 0.6 m apart, shoes 0.24 m apart
    # vertically (a small car frame), so the kink of a misaligned joint (+-0.31 m, brackets at
    # segment mid-points) is wider than the shoe spacing and both shoes' contributions merge into
    # one friction peak centred on the joint. Box inertia m(a²+b²)/12 = 30*0.72/12 = 1.8 kg m².
    cabin = BodyParams(mass=30.0, inertia_x=1.8, inertia_y=1.8, inertia_z=1.8, com_height=0.0,
                       half_gauge=0.30, shoe_half_spacing=0.12, hitch_height=0.35)
    # Counterweight = car + 50 % of the rated load (20 kg) = 40 kg of steel plates in a slim frame.
    counterweight = BodyParams(mass=40.0, inertia_x=0.9, inertia_y=0.5, inertia_z=0.5, com_height=0.0,
                               half_gauge=0.15, shoe_half_spacing=0.12, hitch_height=0.30)
    # Polymer pads: 1e5 N/m and 10 N preload per face give ~12*0.2*10 = 24 N of baseline friction
    # on the car, about 8 % of its weight: a tight bench guide, as the paper's figure 7 suggests.
    shoes = ShoeParams()
    cw_shoes = ShoeParams(preload_head=6.0, preload_blade=6.0)
    # 4 mm 7x19 steel cable: metallic area ~8 mm², E ~100 GPa -> EA ~8e5 N. With 70 kg suspended the
    # first vertical mode is 12-25 Hz over the travel, inside the paper's 10-30 Hz.
    rope = RopeParams(axial_stiffness=8.0e5, hitch_stiffness=2.0e6, damping_ratio_time=2.0e-4,
                      sheave_height=2.75, sheave_radius=0.05)
    machine = MachineSetParams()
    # Small servo PMSM: kt = 1.5 * 5 * 0.08 = 0.6 N m/A; peak ~15 A on the bench.
    motor = MotorParams(pole_pairs=5.0, flux_linkage=0.08, resistance=0.5,
                        inductance_d=2.0e-3, inductance_q=2.0e-3)
    # Current loop bandwidth 250 Hz (kp = L*wc, ki = R*wc, wc = 2*pi*200 rad/s, rounded); speed loop
    # ~5 Hz on J_eff = J + (m_c + m_cw) r² ≈ 0.2 kg m².
    controller = ControllerParams(speed_kp=10.0, speed_ki=80.0, current_kp=2.5, current_ki=625.0)
    # Four segments of 0.625 m: joints at 0.625, 1.25 (the paper's joint between segments 3 and 4
    # counted from the top) and 1.875 m.
    rails = RailGeometry(bottom=0.0, segment_length=0.625, n_segments=4, bracket_half_span=0.3125,
                         mu_nominal=0.20)
    motion = MotionParams(lowest=0.35, highest=2.15, rated_speed=0.5, acceleration=0.5, jerk=1.0,
                          rated_load=20.0)
    return LiftParams("test-bench", cabin, counterweight, shoes, cw_shoes, rope, machine, motor,
                      controller, rails, rails, motion, load_height=-0.05)


def _mid_rise() -> LiftParams:
    # Car 2.1 m x 1.4 m x 2.3 m with sling: ~700 kg; inertia of a box of that size.
    cabin = BodyParams(mass=700.0, inertia_x=420.0, inertia_y=560.0, inertia_z=360.0, com_height=0.0,
                       half_gauge=0.80, shoe_half_spacing=1.4, hitch_height=1.6)
    # EN 81 balance: counterweight = car + 0.5 * 630 kg = 1015 kg.
    counterweight = BodyParams(mass=1015.0, inertia_x=300.0, inertia_y=120.0, inertia_z=200.0,
                               com_height=0.0, half_gauge=0.40, shoe_half_spacing=1.0, hitch_height=1.2)
    shoes = ShoeParams(stiffness_head=5.0e5, stiffness_blade=5.0e5, preload_head=60.0, preload_blade=60.0,
                       damping_head=2.0e3, damping_blade=2.0e3, contact_smoothing=5.0,
                       sliding_velocity_scale=2.0e-3)
    cw_shoes = dataclasses.replace(shoes, preload_head=40.0, preload_blade=40.0)
    # Six 8 mm ropes (metallic area ~27 mm² each, E ~100 GPa): EA ~1.6e7 N. Hitch springs 4e6 N/m.
    rope = RopeParams(axial_stiffness=1.6e7, hitch_stiffness=4.0e6, damping_ratio_time=1.0e-3,
                      sheave_height=24.0, sheave_radius=0.16)
    machine = MachineSetParams(mass=450.0, rocking_inertia=60.0, support_stiffness=4.0e7,
                               support_damping=4.0e4, rocking_stiffness=4.0e6, rocking_damping=4.0e3,
                               sheave_offset=0.25, rotor_inertia=6.0, bearing_damping=2.0)
    # Gearless PMSM, 20 poles: kt = 1.5 * 10 * 0.9 = 13.5 N m/A; out-of-balance 315 kg at r=0.16 m is
    # ~495 N m -> ~37 A, about a catalogue 6.5 kW machine's rated current.
    motor = MotorParams(pole_pairs=10.0, flux_linkage=0.9, resistance=0.35,
                        inductance_d=8.0e-3, inductance_q=8.0e-3)
    # J_eff = 6 + 2345 * 0.16² ≈ 66 kg m²; 4 Hz speed loop -> kp = J_eff * 2π*4 / kt ≈ 123 A s/rad.
    controller = ControllerParams(speed_kp=120.0, speed_ki=700.0, current_kp=10.0, current_ki=440.0)
    rails = RailGeometry(bottom=0.0, segment_length=5.0, n_segments=5, bracket_half_span=1.25,
                         mu_nominal=0.15)
    motion = MotionParams(lowest=1.5, highest=21.5, rated_speed=1.0, acceleration=0.8, jerk=1.2,
                          rated_load=630.0)
    return LiftParams("mid-rise", cabin, counterweight, shoes, cw_shoes, rope, machine, motor,
                      controller, rails, rails, motion, load_height=-0.6)


PRESETS = {"test-bench": _test_bench, "mid-rise": _mid_rise}


def preset_names() -> list[str]:
    """Every preset: the two written here and the lift types shipped as datasheets
    (``liftcore/physics/lift_types/*.toml``, of which these two are two)."""
    from liftcore.physics.datasheet import builtin_names

    return sorted(set(PRESETS) | set(builtin_names()))


def preset(name: str) -> LiftParams:
    """Return the named preset: ``test-bench`` and ``mid-rise`` as written here, any other from its
    shipped datasheet (``liftcore.physics.datasheet.builtin``), e.g. ``low-rise-mrl``."""
    if name in PRESETS:
        return PRESETS[name]()
    from liftcore.physics.datasheet import builtin_params

    try:
        return builtin_params(name)
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; choose one of {preset_names()}") from None
