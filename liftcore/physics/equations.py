"""The lift's component equations, written once.

Each function below is one component (a guided body with its shoes, a rope side, the machine set,
the sheave, the PMSM, the field-oriented controller). :func:`lift_model` composes them according to
a frozen :class:`LiftModelConfig`, read at build time only; a switched-off component gets an
explicit substitute (rigid rope, rigid machine support, friction as an input). The high-fidelity
twin is the configuration with everything on (:data:`TWIN`); the estimation family of the paper's
Table 2 is made from the same components by switching groups off.

Coordinates (SI; heights along the rails above the bottom landing):

* cabin / counterweight: x (rail to rail), y, z (height of the guide reference point, the midpoint
  between top and bottom shoes), alpha/beta/gamma (small rotations about x/y/z); rates dx, dz, ...
* sheave: phi (absolute angle; r*phi equals the cabin height when the ropes are unstretched and
  the machine undeflected), omega. ``r`` is the car's travel per radian: the sheave radius over
  the roping factor. A 2:1 lift is written in body travel: its ropes' pull on a body (both falls),
  their stiffness against the body's height, and the sheave's torque r * (pull_c - pull_cw) are
  exactly the 2:1 system's (``liftcore.physics.twin.model_values`` converts), so every model of
  the family describes 1:1 and 2:1 lifts with the same equations;
* machine set: z_m (vertical deflection of the supports), alpha_m (rocking); rates;
* PMSM: i_d, i_q; controller integrators x_s (speed), x_q, x_d (currents).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import sympy as sp

from liftcore.codegen.symbolic import (
    ModelBuilder,
    RailMu,
    RailOffset,
    SymbolicModel,
    smooth_contact,
    smooth_max0,
    smooth_max0_energy,
)

GRAVITY = 9.80665

Friction = Literal["contact", "input"]


@dataclass(frozen=True)
class LiftModelConfig:
    """Which components a model has. Read once, when the model is built.

    The paper's groups (Table 2) map onto these switches: a ``controller``; b ``motor="dq"``;
    c ``motor="q"``; d ``machine_set="vertical"``; e ``vertical``; f the sheave (always present);
    g/h cabin/counterweight friction as inputs (augmented to unknown inputs by
    ``liftcore.estimation.family``); i ``torque_input``. The twin has everything on, with lateral 6-DOF bodies
    whose friction emerges from shoe contact.
    """

    name: str = "twin"
    lateral: bool = True  # 6-DOF bodies with guide-shoe contact; else vertical-only bodies
    vertical: bool = True  # elastic ropes and body heights as states; else rigid coupling z = r*phi
    cabin_friction: Friction = "contact"  # emerges from shoe contact, or an input force
    cw_friction: Friction = "contact"
    machine_set: Literal["full", "vertical", "rigid"] = "full"
    motor: Literal["dq", "q", "torque-input"] = "dq"  # currents i_d,i_q / i_q only / torque as input
    controller: bool = True  # FOC PI states; else the drive's voltages are inputs
    torque_input: bool = False  # the sheave's drive torque is an input (group i) instead of the PMSM's

    def __post_init__(self) -> None:
        if self.lateral and not self.vertical:
            raise ValueError("lateral body dynamics need the vertical dynamics (group e)")
        if not self.vertical and self.machine_set != "rigid":
            raise ValueError("the machine-set vibration (group d) needs the vertical dynamics (group e)")
        if self.lateral and "input" in (self.cabin_friction, self.cw_friction):
            raise ValueError("with lateral dynamics friction emerges from the shoes; it is not an input")
        if not self.lateral and "contact" in (self.cabin_friction, self.cw_friction):
            raise ValueError("without lateral dynamics friction must be an input")
        if self.controller and self.motor == "torque-input":
            raise ValueError("the controller (group a) needs a machine model (group b or c)")
        if self.motor == "torque-input" and self.torque_input:
            raise ValueError("torque is already an input without a machine model")


TWIN = LiftModelConfig()

TWIN_STATE_ORDER = [
    "x_c", "y_c", "z_c", "alpha_c", "beta_c", "gamma_c",
    "dx_c", "dy_c", "dz_c", "dalpha_c", "dbeta_c", "dgamma_c",
    "x_cw", "y_cw", "z_cw", "alpha_cw", "beta_cw", "gamma_cw",
    "dx_cw", "dy_cw", "dz_cw", "dalpha_cw", "dbeta_cw", "dgamma_cw",
    "phi", "omega",
    "z_m", "dz_m", "alpha_m", "dalpha_m",
    "i_d", "i_q",
    "x_s", "x_q", "x_d",
]


def _cross_small(theta, p):
    """theta x p for small rotations theta = (alpha, beta, gamma)."""
    a, b, g = theta
    px, py, pz = p
    return (b * pz - g * py, g * px - a * pz, a * py - b * px)


def guided_body(m: ModelBuilder, s: str, rails: tuple[int, int], lateral: bool, friction: Friction,
                rigid_height: sp.Expr | None = None):
    """A cabin (s='c') or counterweight (s='cw') with gravity and, if lateral, four guide shoes.

    With ``rigid_height`` (no vertical dynamics) the body has no coordinate of its own: its height
    is that expression of the sheave angle and its mass is carried by the sheave's inertia.
    Returns the height of the rope hitch as a function of the coordinates.
    """
    mass = m.param(f"m_{s}")
    ex, ey, ez = m.param(f"ex_{s}"), m.param(f"ey_{s}"), m.param(f"ez_{s}")
    hitch = m.param(f"hitch_{s}")
    # a 2:1 body's pulleys roll on the fixed fall: they turn at the body's speed over their
    # radius, so their inertia and bearing loss act as a mass and a damper on the body's height
    # (both parameters 0 on a 1:1 lift)
    pulley_mass, pulley_damping = m.param(f"mp_{s}"), m.param(f"cp_{s}")
    if rigid_height is not None:
        m.potential(mass * GRAVITY * rigid_height)
        m.damper(rigid_height, pulley_damping, tag=f"pulley_{s}")
        velocity = m.time_derivative(rigid_height)
        m.load(m.input(f"f_fric_{s}"), velocity, tag=f"guide_{s}", dissipative=False)
        m.input_power += m.input(f"f_fric_{s}") * velocity
        return rigid_height + hitch
    z, dz = m.coordinate(f"z_{s}", mass + pulley_mass)
    m.potential(mass * GRAVITY * z)
    m.damper(z, pulley_damping, tag=f"pulley_{s}")
    if not lateral:
        if friction == "input":
            m.external_force(f"z_{s}", m.input(f"f_fric_{s}"), tag=f"guide_{s}")
        return z + hitch
    x, _ = m.coordinate(f"x_{s}", mass)
    y, _ = m.coordinate(f"y_{s}", mass)
    al, _ = m.coordinate(f"alpha_{s}", m.param(f"Ix_{s}"))
    be, _ = m.coordinate(f"beta_{s}", m.param(f"Iy_{s}"))
    ga, _ = m.coordinate(f"gamma_{s}", m.param(f"Iz_{s}"))
    theta = (al, be, ga)
    gauge, half = m.param(f"gauge_{s}"), m.param(f"shoe_half_{s}")
    kh, kb = m.param(f"k_head_{s}"), m.param(f"k_blade_{s}")
    n0h, n0b = m.param(f"n0_head_{s}"), m.param(f"n0_blade_{s}")
    ch, cb = m.param(f"c_head_{s}"), m.param(f"c_blade_{s}")
    smooth, vscale = m.param(f"smooth_{s}"), m.param(f"vslide_{s}")

    for side, rail in ((-1, rails[0]), (1, rails[1])):
        for level in (-1, 1):
            p = (side * gauge - ex, -ey, level * half - ez)  # shoe relative to the centre of mass
            rot = _cross_small(theta, p)
            du_x, du_y = x + rot[0], y + rot[1]
            h = z + level * half + rot[2]
            # head face: compression grows as the shoe moves towards its rail or the rail stands in
            d_head = RailOffset(rail, 0, 0, h) + side * du_x
            faces = [(d_head, kh, n0h, ch)]
            # blade faces: the U-shoe grips the blade from both sides
            d_blade = du_y - RailOffset(rail, 1, 0, h)
            faces += [(d_blade, kb, n0b, cb), (-d_blade, kb, n0b, cb)]
            normal = sp.Integer(0)
            for delta, k, n0, c in faces:
                g = n0 + k * delta
                force = smooth_max0(g, smooth)
                m.spring(delta, force, smooth_max0_energy(g, k, smooth), tag=f"guide_{s}")
                m.damper(delta, c * smooth_contact(g, smooth), tag=f"guide_{s}")
                normal += force
            if friction == "contact":
                v_slide = dz + _cross_small(
                    (m.coord(f"alpha_{s}").v, m.coord(f"beta_{s}").v, m.coord(f"gamma_{s}").v), p)[2]
                f_coulomb = -RailMu(rail, 0, h) * normal * sp.tanh(v_slide / vscale)
                m.load(f_coulomb, v_slide, tag=(f"guide_{s}", f"coulomb_{s}"))
    # rope hitch at (0, 0, hitch) from the guide reference point
    ph = (-ex, -ey, hitch - ez)
    return z + hitch + _cross_small(theta, ph)[2]


def machine_set(m: ModelBuilder, mode: str):
    """The machine set on its supports. Returns (sheave vertical displacement, stator angle rate)."""
    if mode == "rigid":
        return sp.Integer(0), sp.Integer(0), sp.Integer(0)
    mm = m.param("m_m")
    zm, dzm = m.coordinate("z_m", mm)
    m.potential(m.param("k_m") * zm * zm / 2 + mm * GRAVITY * zm)
    m.damper(zm, m.param("c_m"))
    m.output("f_support", -m.param("k_m") * zm - m.param("c_m") * dzm)
    if mode == "vertical":
        return zm, sp.Integer(0), sp.Integer(0)
    am, dam = m.coordinate("alpha_m", m.param("J_m"))
    m.potential(m.param("k_am") * am * am / 2)
    m.damper(am, m.param("c_am"))
    return zm + m.param("e_s") * am, am, dam


def rope_side(m: ModelBuilder, s: str, stretch: sp.Expr, span: sp.Expr):
    """One elastic rope side: k(L) = 1/(L/EA + 1/k_hitch), stiffness-proportional damping."""
    k = 1 / (span / m.param("EA") + 1 / m.param("k_hitch"))
    m.potential(k * stretch * stretch / 2, tag=f"rope_{s}")
    m.damper(stretch, m.param("tau_rope") * k, tag=f"rope_{s}")


def lift_model(cfg: LiftModelConfig = TWIN) -> SymbolicModel:
    """Assemble the lift model of configuration ``cfg`` from the component equations."""
    m = ModelBuilder(cfg.name)
    r = m.param("r")

    # machine set first: its deflection moves the sheave
    s_m, stator, dstator = machine_set(m, cfg.machine_set)
    sheave_inertia = m.param("J_r")
    if not cfg.vertical:  # rigid ropes: the bodies move with the sheave rim
        sheave_inertia = sheave_inertia + (m.param("m_c") + m.param("m_cw") + m.param("mp_c")
                                           + m.param("mp_cw")) * r * r
    phi, omega = m.coordinate("phi", sheave_inertia, rate_name="omega")

    if cfg.vertical:
        zc_hitch = guided_body(m, "c", (0, 1), cfg.lateral, cfg.cabin_friction)
        zw_hitch = guided_body(m, "cw", (2, 3), cfg.lateral, cfg.cw_friction)
        zc, zw = m.coord("z_c").q, m.coord("z_cw").q
        # stretch = geometric span - unstretched span, in body travel; see the module docstring for
        # the phi convention. A 2:1 side's sheave fall is one of its n_rope falls: the machine's
        # deflection s_m moves the body's rope end by s_m / n_rope.
        s_body = s_m / m.param("n_rope")
        stretch_c = r * phi + s_body - (zc_hitch - m.param("hitch_c"))
        stretch_w = m.param("H_sum") - r * phi + s_body - (zw_hitch - m.param("hitch_cw"))
        h_s = m.param("H_s")
        rope_side(m, "c", stretch_c, h_s - zc - m.param("hitch_c"))
        rope_side(m, "cw", stretch_w, h_s - zw - m.param("hitch_cw"))
    else:
        zc = r * phi
        zw = m.param("H_sum") - r * phi
        guided_body(m, "c", (0, 1), False, "input", rigid_height=zc)
        guided_body(m, "cw", (2, 3), False, "input", rigid_height=zw)

    # sheave bearing and motor act between rotor and stator
    w_rel = omega - dstator
    m.damper(phi - stator, m.param("b_r"))
    pp, psi, R = m.param("pole_pairs"), m.param("psi"), m.param("R_s")
    Ld, Lq = m.param("L_d"), m.param("L_q")
    w_e = pp * w_rel

    i_d = m.state("i_d") if cfg.motor == "dq" else sp.Integer(0)
    i_q = m.state("i_q") if cfg.motor in ("dq", "q") else None
    if i_q is not None:
        torque = sp.Rational(3, 2) * pp * (psi * i_q + (Ld - Lq) * i_d * i_q)
        if cfg.controller:
            # field-oriented control with back-EMF / cross-coupling feed-forward
            w_ref = m.input("w_ref")
            x_s, x_q = m.state("x_s"), m.state("x_q")
            e_w = w_ref - w_rel
            iq_ref = m.param("kp_w") * e_w + m.param("ki_w") * x_s
            e_q = iq_ref - i_q
            v_q = m.param("kp_i") * e_q + m.param("ki_i") * x_q + w_e * (Ld * i_d + psi)
            m.rhs("x_s", e_w)
            m.rhs("x_q", e_q)
            if cfg.motor == "dq":
                x_d = m.state("x_d")
                v_d = m.param("kp_i") * (-i_d) + m.param("ki_i") * x_d - w_e * Lq * i_q
                m.rhs("x_d", -i_d)
        else:  # the drive's measured voltages drive the machine model
            v_q = m.input("v_q")
            v_d = m.input("v_d") if cfg.motor == "dq" else sp.Integer(0)
        if cfg.motor == "dq":
            m.rhs("i_d", (v_d - R * i_d + w_e * Lq * i_q) / Ld)
            m.input_power += sp.Rational(3, 2) * v_d * i_d
            m.loss += sp.Rational(3, 2) * R * i_d * i_d
            m.stored += sp.Rational(3, 4) * Ld * i_d * i_d
        m.rhs("i_q", (v_q - R * i_q - w_e * (Ld * i_d + psi)) / Lq)
        m.input_power += sp.Rational(3, 2) * v_q * i_q
        m.loss += sp.Rational(3, 2) * R * i_q * i_q
        m.stored += sp.Rational(3, 4) * Lq * i_q * i_q
    if cfg.torque_input or i_q is None:
        # group i (or no machine model): the drive torque on the sheave is an input
        tau = m.input("tau")
        m.load(tau, w_rel, dissipative=False)
        m.input_power += tau * w_rel
    else:
        m.load(torque, w_rel, dissipative=False)

    # sensors and ground truth: only what this model describes
    m.output("phi", phi - stator)
    m.output("alpha", m.rate_of("omega") - (m.rate_of("dalpha_m") if cfg.machine_set == "full" else 0))
    if i_q is not None:
        m.output("i_q", i_q)
        if cfg.motor == "dq":
            m.output("i_d", i_d)
        if cfg.controller:
            m.output("v_q", v_q)
            if cfg.motor == "dq":
                m.output("v_d", v_d)
        m.output("torque", torque)
    if cfg.vertical:
        m.output("a_cabin", m.rate_of("dz_c"))
        m.output("z_cabin", zc)
        m.output("f_rope_cabin", m.tagged_force("rope_c", "z_c"))
        m.output("f_rope_cw", m.tagged_force("rope_cw", "z_cw"))
        # the tension in one fall: the ropes' pull on the body shared by its n_rope falls
        m.output("rope_tension_cabin", m.tagged_force("rope_c", "z_c") / m.param("n_rope"))
        m.output("rope_tension_cw", m.tagged_force("rope_cw", "z_cw") / m.param("n_rope"))
        m.output("v_cabin", m.coord("z_c").v)
        if cfg.machine_set == "rigid":  # the support carries the machine and both rope sides
            m.output("f_support", m.param("m_m") * GRAVITY + (m.tagged_force("rope_c", "z_c")
                     + m.tagged_force("rope_cw", "z_cw")) / m.param("n_rope"))
    else:
        m.output("z_cabin", zc)
        m.output("v_cabin", r * omega)
    m.output("z_cw", zw)
    if cfg.lateral:
        m.output("f_fric_cabin", m.tagged_force("guide_c", "z_c"))
        m.output("f_fric_cw", m.tagged_force("guide_cw", "z_cw"))
        m.output("f_coulomb_cabin", m.tagged_force("coulomb_c", "z_c"))
        m.output("f_coulomb_cw", m.tagged_force("coulomb_cw", "z_cw"))

    if cfg == TWIN:
        m.order(TWIN_STATE_ORDER)
    return m.build(config=cfg)
