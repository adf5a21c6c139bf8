"""Physics of the digital twin, checked against known answers.

* static equilibrium: rope tensions equal the suspended weights;
* symmetry: with no fault and a centred load, up and down trips give mirror-image friction;
* locality: a misaligned joint changes friction around its height, more for a larger offset;
* energy: electrical energy in = change of stored energy + losses;
* accuracy: the compiled RK4 simulator matches scipy's Radau at tight tolerances;
* the generated Jacobian matches finite differences of the generated right-hand side.
"""

import numpy as np
import pytest

from liftcore.physics import twin
from liftcore.physics.params import G, preset
from liftcore.physics.rails import JointMisalignment, RailSet


@pytest.fixture(scope="module")
def bench():
    return preset("test-bench")


def rrms(a, ref):
    return float(np.sqrt(np.mean((a - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


def at_cruise(result, fraction=0.9):
    v = np.abs(result.outputs["v_cabin"])
    return v > fraction * v.max()


@pytest.mark.parametrize("name,height,load", [
    ("test-bench", 0.35, 0.0), ("test-bench", 1.25, 20.0), ("test-bench", 2.15, 7.5),
    ("mid-rise", 1.5, 0.0), ("mid-rise", 12.0, 630.0), ("mid-rise", 21.5, 300.0),
])
def test_standstill_rope_tension_equals_suspended_weight(name, height, load):
    params = preset(name)
    w_ref = np.zeros(200)  # 0.2 s at standstill
    r = twin.run(params, w_ref, 1000.0, height, load_kg=load)
    cabin_weight = (params.cabin.mass + load) * G
    cw_weight = params.counterweight.mass * G
    np.testing.assert_allclose(r.outputs["f_rope_cabin"], cabin_weight, rtol=5e-3)
    np.testing.assert_allclose(r.outputs["f_rope_cw"], cw_weight, rtol=5e-3)
    # and it really is at rest: no guide force, height held
    assert np.max(np.abs(r.outputs["f_fric_cabin"])) < 1e-6 * cabin_weight
    assert np.max(np.abs(r.outputs["z_cabin"] - height)) < 1e-9
    # the machine support carries everything: its weight and both rope sides
    support = params.machine.mass * G + cabin_weight + cw_weight
    np.testing.assert_allclose(r.outputs["f_support"], support, rtol=5e-3)


def test_up_and_down_trips_give_mirror_image_friction(bench):
    # mu_eq differs from segment to segment so friction really varies with height
    rails = RailSet.for_lift(bench, mu={"cabin-left": (0.18, 0.24, 0.20, 0.16),
                                        "cabin-right": (0.22, 0.17, 0.25, 0.19)})
    up = twin.simulate_trip(bench, 0.35, 2.15, rails=rails)
    down = twin.simulate_trip(bench, 2.15, 0.35, rails=rails)
    grid = np.linspace(0.7, 1.8, 221)

    def profile(r):
        m = at_cruise(r)
        h, f = r.height[m], r.outputs["f_fric_cabin"][m]
        order = np.argsort(h)
        return np.interp(grid, h[order], f[order])

    f_up, f_down = profile(up), profile(down)
    assert np.all(f_up < 0) and np.all(f_down > 0)  # friction opposes the motion
    spread = f_up.max() - f_up.min()
    assert spread > 2.0  # the segments' mu_eq shows: a non-trivial profile
    # Mirror image up to the car's lightly damped pitch ringing after each step of mu_eq (it rings
    # above a joint going up, below it going down): within 2 % of the friction, same shape.
    np.testing.assert_allclose(f_up, -f_down, atol=0.02 * np.mean(np.abs(f_up)))
    assert np.corrcoef(f_up, -f_down)[0, 1] > 0.97


@pytest.fixture(scope="module")
def joint_trips(bench):
    healthy = twin.simulate_trip(bench, 0.35, 2.15, load_kg=10)
    faulty = {mm: twin.simulate_trip(bench, 0.35, 2.15, load_kg=10,
                                     faults=[JointMisalignment(1.25, mm)]) for mm in (0.5, 1.0, 2.0)}
    return healthy, faulty


def test_joint_misalignment_changes_friction_locally_at_its_height(joint_trips, bench):
    healthy, faulty = joint_trips
    moving = at_cruise(healthy, 0.5)
    peaks = {}
    for mm, r in faulty.items():
        change = np.abs(r.outputs["f_fric_cabin"] - healthy.outputs["f_fric_cabin"]) * moving
        k = int(np.argmax(change))
        assert abs(r.height[k] - 1.25) < 0.05, f"{mm} mm: peak at {r.height[k]:.3f} m"
        # local: beyond the bent span (+-bracket half-span) plus the shoe half-spacing, no change
        reach = bench.cabin_rails.bracket_half_span + bench.cabin.shoe_half_spacing + 0.05
        far = moving & (np.abs(r.height - 1.25) > reach)
        assert np.max(change[far]) < 0.02 * change[k]
        peaks[mm] = change[k]
    assert peaks[0.5] < peaks[1.0] < peaks[2.0]
    assert peaks[0.5] > 1.0  # newtons: a real, visible change


def test_larger_offset_changes_rope_tension_more(joint_trips):
    healthy, faulty = joint_trips
    d = [np.max(np.abs(faulty[mm].outputs["f_rope_cabin"] - healthy.outputs["f_rope_cabin"]))
         for mm in (0.5, 1.0, 2.0)]
    assert d[0] < d[1] < d[2]


@pytest.mark.parametrize("name,h0,h1,load,offset", [
    ("test-bench", 0.35, 2.15, 20.0, (0.1, 0.05)),
    ("test-bench", 2.1, 0.5, 0.0, (0.0, 0.0)),
    ("mid-rise", 1.5, 21.5, 630.0, (0.2, -0.1)),
])
def test_energy_balance_closes(name, h0, h1, load, offset):
    params = preset(name)
    r = twin.simulate_trip(params, h0, h1, load_kg=load, load_offset=offset, with_energy=True,
                           faults=[JointMisalignment(params.cabin_rails.joints[1], 1.0)])
    stored, e_in, e_loss = r.energy[:, 0], r.energy[-1, 1], r.energy[-1, 2]
    d_stored = stored[-1] - stored[0]
    assert abs(e_in) > 0.05 * abs(d_stored) + 1.0  # a trip that really draws or returns energy
    assert e_loss > 0
    residual = e_in - (d_stored + e_loss)
    assert abs(residual) < 0.02 * (abs(e_in) + abs(d_stored) + e_loss) / 2


@pytest.fixture(scope="module")
def radau_reference(bench):
    rails = RailSet.for_lift(bench, [JointMisalignment(1.25, 1.0)])
    w_ref = twin.speed_reference(bench, 0.4, 2.1, 1000.0, 0.3, 0.3)
    kw = {"load_kg": 10.0, "load_offset": (0.05, 0.0), "rails": rails}
    ref = twin.run_scipy(bench, w_ref, 1000.0, 0.4, method="Radau", rtol=1e-9, atol=1e-9, **kw)
    return w_ref, kw, ref


@pytest.mark.parametrize("method,limit", [("ab2", 1e-3), ("midpoint", 1e-3), ("rk4", 1e-3)])
def test_compiled_simulator_matches_scipy_radau(bench, radau_reference, method, limit):
    w_ref, kw, ref = radau_reference
    fast = twin.run(bench, w_ref, 1000.0, 0.4, method=method, **kw)
    assert fast.internal_rate_hz >= 2000.0
    assert fast.info["method"] == method
    for name in ("f_rope_cabin", "a_cabin", "f_fric_cabin"):
        assert rrms(fast.outputs[name], ref.outputs[name]) < limit, name


def test_second_order_integrators_converge_at_their_order(bench, radau_reference):
    """From the 2 kHz floor to 4 kHz the error of AB2 and the midpoint rule falls by about 2**2:
    they are the second-order methods they claim to be (the reference: RK4 at 8 kHz)."""
    w_ref, kw, _ = radau_reference
    fine = _simulate(bench, w_ref, kw, "rk4", 8)
    for method in ("ab2", "midpoint"):
        coarse, finer = (rrms(_simulate(bench, w_ref, kw, method, n), fine) for n in (2, 4))
        assert 4 / 1.6 < coarse / finer < 4 * 1.6, (method, coarse, finer)


def _simulate(bench, w_ref, kw, method, n_sub):
    """f_rope_cabin of the trip by ``method`` at ``n_sub`` steps per 1 kHz sample."""
    _, _, module, p, FT, MT, x0 = twin._prepare(bench, w_ref, 1000.0, 0.4, kw["load_kg"],
                                               kw["load_offset"], kw["rails"])
    n = w_ref.size
    X, Y, E = np.empty((n, x0.size)), twin._output_buffer(module, n), np.empty((1, 3))
    module.simulate(x0, w_ref.reshape(n, 1), 1e-3, n_sub, twin.METHODS[method], p, FT, MT, False,
                    X, Y, E)
    return Y[:, module.OUTPUT_NAMES.index("f_rope_cabin")]


def test_amplification_matches_the_known_stability_limits():
    # real-axis limits: AB2 -1, midpoint -2, RK4 -2.785 (Hairer & Wanner, Solving ODEs II)
    assert twin.amplification("ab2", -0.999) < 1.0 < twin.amplification("ab2", -1.001)
    assert twin.amplification("midpoint", -1.999) < 1.0 < twin.amplification("midpoint", -2.001)
    assert twin.amplification("rk4", -2.78) < 1.0 < twin.amplification("rk4", -2.79)
    # RK4 contains part of the imaginary axis (to 2.83), the two second-order methods none of it
    assert twin.amplification("rk4", 2.0j) <= 1.0
    assert twin.amplification("midpoint", 0.1j) > 1.0
    assert twin.amplification("ab2", 0.1j) > 1.0
    # AB2's recursion is second order: its principal root matches exp(z) to O(z^3)
    z = 0.01
    assert abs(twin.amplification("ab2", z) - np.exp(z)) < 1e-6
    with pytest.raises(ValueError, match="unknown integration method"):
        twin.amplification("euler", -0.1)


def test_internal_step_follows_the_fastest_mode(bench):
    r = twin.run(bench, np.zeros(10), 1000.0, 1.0)
    lam = r.info["lambda_max"]
    assert 1.0 / r.internal_rate_hz <= min(1 / 2000, twin.STEP_FACTOR / lam) + 1e-15
    # the 250 Hz current loop (1250 rad/s) is the fastest mode of the bench
    assert 1000 < lam < 2000
    assert twin.substeps(1000.0, 1e5) > twin.substeps(1000.0, 1e3)
    assert twin.substeps(500.0, 10.0) == 4  # never below 2 kHz


def test_internal_step_resolves_the_oscillatory_modes(bench):
    r = twin.run(bench, np.zeros(10), 1000.0, 1.0)
    lam = r.info["eigenvalues"]
    oscillatory = lam[np.abs(lam.imag) > np.abs(lam.real)]
    assert oscillatory.size  # rope, shoe and drive modes
    assert np.max(np.abs(oscillatory)) / r.internal_rate_hz <= twin.OSCILLATION_RESOLUTION + 1e-12


def test_internal_step_keeps_every_mode_stable():
    well_damped = np.array([-1250.0, -50 + 300j, -50 - 300j])
    assert twin.twin_substeps(1000.0, well_damped, "ab2") == 2  # the 2 kHz floor
    # a lightly damped ~1000 rad/s mode: inside |lambda| h <= 1 at 2 kHz, but outside AB2's region
    light = np.array([-2 + 990j, -2 - 990j])
    n_sub = twin.twin_substeps(1000.0, light, "ab2")
    assert n_sub > 2
    h = 1e-3 / n_sub
    assert np.all(twin.amplification("ab2", twin.STABILITY_MARGIN * light * h) <= 1.0)
    # RK4's region holds it where the resolution rule (25 steps per period) puts the step
    assert twin.twin_substeps(1000.0, light, "rk4") == 4
    assert n_sub > 4
    with pytest.raises(RuntimeError, match="no stable internal step"):  # a mode that grows
        twin.twin_substeps(1000.0, np.array([5.0, -1250.0]), "ab2")


def test_generated_jacobian_matches_finite_differences(bench):
    module = twin.compiled_twin()
    values = twin.parameter_values(bench, 12.0, (0.08, -0.05))
    p = twin.parameter_vector(module, values)
    FT, MT = RailSet.for_lift(bench, [JointMisalignment(1.25, 1.5)]).tables()
    r = twin.simulate_trip(bench, 0.8, 1.6, load_kg=12.0, load_offset=(0.08, -0.05),
                           faults=[JointMisalignment(1.25, 1.5)])
    k = int(np.argmin(np.abs(r.height - 1.2)))  # on the bent rail, moving
    x = r.states[k].copy()
    u = np.array([r.w_ref[k]])
    n = x.size
    J = np.empty((n, n))
    module.jac(0.0, x, u, p, FT, MT, J)
    f0, f1, f2 = np.empty(n), np.empty(n), np.empty(n)
    Jfd = np.empty((n, n))
    for j in range(n):
        h = 1e-7 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        module.rhs(0.0, xp, u, p, FT, MT, f1)
        module.rhs(0.0, xm, u, p, FT, MT, f2)
        Jfd[:, j] = (f1 - f2) / (2 * h)
    module.rhs(0.0, x, u, p, FT, MT, f0)
    scale = np.maximum(np.abs(J), np.abs(J).max(axis=1, keepdims=True) * 1e-6 + 1e-9)
    # the smooth contact and friction laws are sharply curved: central differences agree to ~1e-3
    # at this step (a wrong derivative is off by O(1))
    assert np.max(np.abs(J - Jfd) / scale) < 5e-3


def test_twin_has_every_table1_state():
    module = twin.compiled_twin()
    names = set(module.STATE_NAMES)
    for body in ("c", "cw"):
        for q in ("x", "y", "z", "alpha", "beta", "gamma"):
            assert f"{q}_{body}" in names and f"d{q}_{body}" in names
    assert {"phi", "omega", "z_m", "dz_m", "alpha_m", "dalpha_m", "i_d", "i_q",
            "x_s", "x_q", "x_d"} <= names
    assert len(names) == 35


def test_friction_emerges_from_contact_and_grows_with_load_eccentricity(bench):
    means = []
    for offset in ((0.0, 0.0), (0.1, 0.0), (0.2, 0.0)):
        r = twin.simulate_trip(bench, 0.4, 2.1, load_kg=20.0, load_offset=offset)
        means.append(float(np.mean(r.outputs["f_fric_cabin"][at_cruise(r)])))
    # more eccentric load tilts the car against its shoes: larger normal forces, more friction
    assert means[0] > means[1] > means[2]  # negative (upward trip): more friction is more negative
    # with a centred load, friction is mu * sum of the pad preloads (12 faces)
    shoes = bench.cabin_shoes
    expected = -bench.cabin_rails.mu_nominal * 4 * (shoes.preload_head + 2 * shoes.preload_blade)
    assert means[0] == pytest.approx(expected, rel=0.01)


def test_run_rejects_bad_input(bench):
    with pytest.raises(ValueError, match="outside the travel"):
        twin.run(bench, np.zeros(10), 1000.0, 3.0)
    with pytest.raises(ValueError, match="w_ref must be"):
        twin.run(bench, np.array([0.0, np.nan]), 1000.0, 1.0)
    with pytest.raises(ValueError, match="load offset x"):
        twin.run(bench, np.zeros(10), 1000.0, 1.0, load_kg=10, load_offset=(0.5, 0.0))
    with pytest.raises(ValueError, match="load must be"):
        twin.run(bench, np.zeros(10), 1000.0, 1.0, load_kg=-1)


def test_simulate_stops_at_the_first_non_finite_state(bench):
    """Far above the step twin_substeps picks (4 ms against 0.25 ms), AB2 is unstable on the
    bench's drive modes (h lambda ~ -3): simulate must say where the states stopped being finite."""
    rate = 250.0
    w_ref = twin.speed_reference(bench, 0.4, 2.1, rate)
    _, _, module, p, FT, MT, x0 = twin._prepare(bench, w_ref, rate, 0.4, 0.0, (0.0, 0.0), None)
    n = w_ref.size
    X, Y, E = np.empty((n, x0.size)), twin._output_buffer(module, n), np.empty((1, 3))
    done = module.simulate(x0, w_ref.reshape(n, 1), 1.0 / rate, 1, twin.METHODS["ab2"], p, FT, MT, False,
                           X, Y, E)
    assert 1 < done < n
    assert np.all(np.isfinite(X[:done - 1])) and not np.all(np.isfinite(X[done - 1]))
    assert twin.twin_substeps(rate, twin.modes(module, x0, p, FT, MT), "ab2") > 4
