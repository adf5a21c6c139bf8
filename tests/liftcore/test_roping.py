"""2:1 roping, checked against known answers.

* a stiff 2:1 lift against the closed form of the rigid 2:1 system (car acceleration, the tension of
  one fall), written here from the physical parameters: the sheave's radius, the car moving at half
  the rope's speed, the car's pulleys rolling on the fixed fall;
* the limit where a 2:1 and a 1:1 lift are one system: a 2:1 lift with twice the sheave radius,
  half the ropes' EA and a quarter of the terminations' stiffness, weightless pulleys and stiff
  machine supports, rides as the 1:1 lift it equals;
* at rest each fall carries half the suspended weight, the machine half of both sides (the dead
  ends the rest); the energy balance closes on a 2:1 trip.
"""

import dataclasses

import numpy as np
import pytest

from liftcore.physics import twin
from liftcore.physics.params import G, preset
from liftcore.physics.rails import JointMisalignment


def _moving_mean(x, n):
    return np.convolve(x, np.ones(n) / n, mode="same")


def _stiff(params, factor):
    """The lift with ropes, terminations and machine supports ``factor`` times stiffer: its rigid limit."""
    rope = dataclasses.replace(params.rope, axial_stiffness=params.rope.axial_stiffness * factor,
                               hitch_stiffness=params.rope.hitch_stiffness * factor)
    m = params.machine
    machine = dataclasses.replace(m, support_stiffness=m.support_stiffness * factor,
                                  rocking_stiffness=m.rocking_stiffness * factor)
    return params.replace(rope=rope, machine=machine)


@pytest.mark.parametrize("name,h0,h1,load", [("low-rise-mrl", 1.5, 10.5, 400.0), ("goods", 13.5, 1.5, 1500.0)])
def test_stiff_two_to_one_lift_follows_the_rigid_closed_form(name, h0, h1, load):
    params = _stiff(preset(name), 100.0)
    rope = params.rope
    assert rope.roping == 2 and rope.pulley_inertia_cabin > 0
    res = twin.simulate_trip(params, h0, h1, load_kg=load, rate_hz=1000.0)
    o = res.outputs
    omega = res.states[:, res.state_names.index("omega")]
    v = o["v_cabin"]
    R, rp = rope.sheave_radius, rope.pulley_radius
    m_c, m_w = params.cabin.mass + load, params.counterweight.mass
    # the pulleys roll on the fixed fall at the body's speed over their radius: J / rp^2 of mass
    mp_c, mp_w = rope.pulley_inertia_cabin / rp ** 2, rope.pulley_inertia_cw / rp ** 2
    cp_c, cp_w = rope.pulley_damping_cabin / rp ** 2, rope.pulley_damping_cw / rp ** 2
    J, b = params.machine.rotor_inertia, params.machine.bearing_damping
    F_c, F_w = o["f_fric_cabin"], o["f_fric_cw"]
    # sheave: J alpha = tau - b omega - R (T_c - T_w), with each fall at the sheave carrying half a
    # body's rope pull; the car rides at R/2 per radian, the counterweight at -R/2
    r_car = R / 2
    alpha = (o["torque"] - b * omega - r_car * ((m_c - m_w) * G - F_c + F_w + (cp_c + cp_w) * v)) / (
        J + (m_c + mp_c + m_w + mp_w) * r_car ** 2)
    a_closed = r_car * alpha
    # the car with its pulleys: 2 T_sheave - (mp a + cp v) = m_c (a + g) - F_c (the fixed fall carries
    # the sheave fall's tension less what turns the pulleys)
    tension_closed = (m_c * (a_closed + G) - F_c + mp_c * a_closed + cp_c * v) / 2
    n = 25  # 25 ms: the stiff rope's modes averaged out, the ride's jerk phases (~1 s) kept
    moving = np.abs(v) > 0.05 * params.motion.rated_speed
    a_twin, a_cf = _moving_mean(o["a_cabin"], n)[moving], _moving_mean(a_closed, n)[moving]
    scale = np.max(np.abs(a_cf))
    assert scale > 0.8 * params.motion.acceleration
    assert np.max(np.abs(a_twin - a_cf)) < 0.01 * scale
    t_twin, t_cf = (_moving_mean(x, n)[moving] for x in (o["rope_tension_cabin"], tension_closed))
    assert np.max(np.abs(t_twin / t_cf - 1)) < 0.01
    # and the car travels half the sheave's rope: z = R phi / 2 from where it started
    phi = res.states[:, res.state_names.index("phi")]
    np.testing.assert_allclose(o["z_cabin"] - o["z_cabin"][0], r_car * (phi - phi[0]), atol=2e-3 * abs(h1 - h0))


def test_two_to_one_lift_equal_to_a_one_to_one_lift_rides_as_it():
    one = _stiff(preset("mid-rise"), 1.0)
    m = one.machine
    one = one.replace(machine=dataclasses.replace(m, support_stiffness=m.support_stiffness * 100,
                                                  rocking_stiffness=m.rocking_stiffness * 100))
    r = one.rope
    two = one.replace(rope=dataclasses.replace(r, roping=2, sheave_radius=2 * r.sheave_radius,
                                               axial_stiffness=r.axial_stiffness / 2,
                                               hitch_stiffness=r.hitch_stiffness / 4))
    kw = dict(load_kg=300.0, faults=[JointMisalignment(10.0, 1.5)], rate_hz=500.0)
    a, b = twin.simulate_trip(one, 2.0, 12.0, **kw), twin.simulate_trip(two, 2.0, 12.0, **kw)
    for out in ("z_cabin", "a_cabin", "f_fric_cabin", "f_rope_cabin", "i_q", "phi"):
        scale = np.max(np.abs(a.outputs[out]))
        assert np.max(np.abs(b.outputs[out] - a.outputs[out])) < 2e-3 * scale, out
    # each fall carries half the car's pull, on twice the radius: the motor's torque is the 1:1 lift's
    np.testing.assert_allclose(b.outputs["rope_tension_cabin"], b.outputs["f_rope_cabin"] / 2)
    scale = np.max(np.abs(a.outputs["torque"]))
    assert np.max(np.abs(b.outputs["torque"] - a.outputs["torque"])) < 2e-3 * scale


@pytest.mark.parametrize("name,height,load", [("low-rise-mrl", 1.5, 0.0), ("goods", 9.5, 2000.0)])
def test_two_to_one_lift_at_rest_hangs_half_on_each_fall(name, height, load):
    params = preset(name)
    r = twin.run(params, np.zeros(200), 1000.0, height, load_kg=load)
    cabin_weight = (params.cabin.mass + load) * G
    cw_weight = params.counterweight.mass * G
    np.testing.assert_allclose(r.outputs["f_rope_cabin"], cabin_weight, rtol=5e-3)
    np.testing.assert_allclose(r.outputs["rope_tension_cabin"], cabin_weight / 2, rtol=5e-3)
    np.testing.assert_allclose(r.outputs["rope_tension_cw"], cw_weight / 2, rtol=5e-3)
    # the machine carries one fall of each side; the dead ends in the shaft carry the others
    support = params.machine.mass * G + (cabin_weight + cw_weight) / 2
    np.testing.assert_allclose(r.outputs["f_support"], support, rtol=5e-3)


@pytest.mark.parametrize("name,h0,h1,load", [("low-rise-mrl", 10.5, 1.5, 630.0), ("goods", 1.5, 13.5, 800.0)])
def test_two_to_one_energy_balance_closes(name, h0, h1, load):
    params = preset(name)
    r = twin.simulate_trip(params, h0, h1, load_kg=load, load_offset=(0.1, -0.1), with_energy=True,
                           faults=[JointMisalignment(params.cabin_rails.joints[0], 1.0)])
    stored, e_in, e_loss = r.energy[:, 0], r.energy[-1, 1], r.energy[-1, 2]
    d_stored = stored[-1] - stored[0]
    assert abs(e_in) > 0.05 * abs(d_stored) + 1.0
    residual = e_in - (d_stored + e_loss)
    assert abs(residual) < 0.02 * (abs(e_in) + abs(d_stored) + e_loss) / 2


def test_one_to_one_lift_has_no_pulleys_on_its_bodies():
    rope = preset("mid-rise").rope
    with pytest.raises(ValueError, match="pulley_inertia_cabin .*1:1 lift has no pulleys"):
        dataclasses.replace(rope, pulley_inertia_cabin=0.3)
    with pytest.raises(ValueError, match="roping must be 1 .* or 2"):
        dataclasses.replace(rope, roping=3)
