"""The FMI 2.0 FMU of the twin, generated from the same equations as the numba simulator.

* the C rhs, outputs and rail functions equal the numba ones at random states (to rounding);
* FMPy's model-exchange simulation of a test-bench trip matches ``twin.run``;
* the modelDescription passes FMPy's validation, and its start values are the rest equilibrium;
* a family model (x5np) exports too, and ``liftmon fmu`` writes an FMU / rejects bad arguments.

Skipped when the C compiler or FMPy (which ships the FMI 2.0 headers) is missing.
"""

import ctypes
import os
import shutil
import zipfile

import numpy as np
import pytest

from liftcore.codegen import c_code as ccode
from liftcore.fmi import export as fmu
from liftcore.physics import twin
from liftcore.physics.params import preset
from liftcore.physics.rails import Bump, JointMisalignment, Narrowing, RailSet, rail_mu, rail_offset

pytest.importorskip("fmpy")
if shutil.which(os.environ.get("CC") or "gcc") is None:
    pytest.skip("no C compiler (gcc)", allow_module_level=True)

FAULTS = [JointMisalignment(1.25, 1.0), Narrowing(0.7, 0.9, 0.4, "cabin-left"),
          Bump(1.5, 0.3, "cw-right", "y")]
MU = {"cabin-right": (0.20, 0.22, 0.18, 0.25)}  # per segment: the blend at each joint is exercised
LOAD, OFFSET, H0, H1 = 10.0, (0.05, 0.02), 1.05, 1.45


def rrms(a, ref):
    return float(np.sqrt(np.mean((a - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


@pytest.fixture(scope="module")
def bench():
    return preset("test-bench")


@pytest.fixture(scope="module")
def rails(bench):
    return RailSet.for_lift(bench, FAULTS, mu=MU)


@pytest.fixture(scope="module")
def twin_fmu(tmp_path_factory, rails):
    path = tmp_path_factory.mktemp("fmu") / "twin.fmu"
    res = fmu.export_fmu(path, "twin", "test-bench", start_height=H0, load_kg=LOAD, load_offset=OFFSET,
                         rails=rails)
    return res


class Lib:
    """The FMU's binary through ctypes: the generated model functions, not the fmi2 API."""

    def __init__(self, fmu_path, identifier, tmp):
        with zipfile.ZipFile(fmu_path) as zf:
            zf.extractall(tmp)
        self.lib = ctypes.CDLL(str(tmp / "binaries" / fmu.FMI_PLATFORM / f"{identifier}.so"))
        d, pd, i = ctypes.c_double, ctypes.POINTER(ctypes.c_double), ctypes.c_int
        self.lib.liftmon_rhs.argtypes = [d, pd, pd, pd, pd, pd, pd]
        self.lib.liftmon_outputs.argtypes = [d, pd, pd, pd, pd, pd, pd, pd]
        self.lib.liftmon_rail_offset.argtypes = [pd, i, i, i, d]
        self.lib.liftmon_rail_offset.restype = d
        self.lib.liftmon_rail_mu.argtypes = [pd, i, i, d]
        self.lib.liftmon_rail_mu.restype = d

    @staticmethod
    def ptr(a):
        return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def rhs(self, x, u, p, FT, MT):
        dx = np.empty(x.size)
        self.lib.liftmon_rhs(0.0, *map(self.ptr, (x, u, p, FT, MT, dx)))
        return dx

    def outputs(self, x, u, p, FT, MT, dx, ny):
        y = np.empty(ny)
        self.lib.liftmon_outputs(0.0, *map(self.ptr, (x, u, p, FT, MT, dx, y)))
        return y


def _max_rel(a, b):
    scale = np.maximum(np.abs(b), 1e-300)
    return float(np.max(np.where(a == b, 0.0, np.abs(a - b) / scale)))


def _compare_at_random_states(lib, module, p, FT, MT, x0, rng, n=300):
    FTp = ccode.pad_fault_table(FT, fmu.FAULT_ROWS)
    names = list(module.STATE_NAMES)
    worst_f = worst_y = 0.0
    for _ in range(n):
        x = x0 * (1 + 1e-2 * rng.standard_normal(x0.size)) + 1e-5 * rng.standard_normal(x0.size)
        x[names.index("z_c")] = rng.uniform(0.35, 2.15)  # across every joint, fault and mu blend
        x[names.index("z_cw")] = 2.5 - x[names.index("z_c")] + 1e-3 * rng.standard_normal()
        u = rng.uniform(-5.0, 5.0, len(module.INPUT_NAMES))
        f_nb = np.empty(x.size)
        module.rhs(0.0, x, u, p, FT, MT, f_nb)
        y_nb = np.empty(len(module.OUTPUT_NAMES))
        module.outputs(0.0, x, u, p, FT, MT, f_nb, y_nb)
        f_c = lib.rhs(x, u, p, FTp, MT)
        y_c = lib.outputs(x, u, p, FTp, MT, f_c, y_nb.size)
        worst_f = max(worst_f, _max_rel(f_c, f_nb))
        worst_y = max(worst_y, _max_rel(y_c, y_nb))
    return worst_f, worst_y


def test_c_rhs_and_outputs_equal_numba(twin_fmu, rails, bench, tmp_path):
    lib = Lib(twin_fmu.path, twin_fmu.identifier, tmp_path)
    module = twin.compiled_twin()
    p = twin.parameter_vector(module, twin.parameter_values(bench, LOAD, OFFSET))
    FT, MT = rails.tables()
    x0 = twin.equilibrium(module, p, FT, MT, H0, twin.parameter_values(bench, LOAD, OFFSET))
    worst_f, worst_y = _compare_at_random_states(lib, module, p, FT, MT, x0, np.random.default_rng(1))
    print(f"C vs numba, max relative difference: rhs {worst_f:.2e}, outputs {worst_y:.2e}")
    # the same expressions, but the twin's numba f computes its parameter-only subexpressions once
    # per trip (sim_params) and the C code inline: a different rounding order (seen: 1.2e-11 on a
    # component with cancellation), far below any modelling or integration error
    assert worst_f < 1e-9 and worst_y < 1e-9
    # the rail functions themselves, with their derivatives, on every rail
    FTp = ccode.pad_fault_table(FT, fmu.FAULT_ROWS)
    joints = np.array(bench.cabin_rails.joints)
    near = (joints[:, None] + np.array([-0.009, -0.003, 0.0, 0.003, 0.009])).ravel()  # mu blends
    for h in np.concatenate([np.linspace(0.0, 2.5, 501), near, [0.7, 0.9, 1.25, 1.5]]):
        for rail in range(4):
            for axis in range(2):
                for der in range(3):
                    assert lib.lib.liftmon_rail_offset(lib.ptr(FTp), rail, axis, der, h) == pytest.approx(
                        rail_offset(FT, rail, axis, der, h), rel=1e-13, abs=1e-300)
            for der in range(2):
                assert lib.lib.liftmon_rail_mu(lib.ptr(MT), rail, der, h) == pytest.approx(
                    rail_mu(MT, rail, der, h), rel=1e-13, abs=1e-300)


def test_fmu_starts_at_rest(twin_fmu, tmp_path):
    """Start values are the equilibrium: the FMU's derivatives at its start vanish."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(str(twin_fmu.path))
    unzipped = extract(str(twin_fmu.path), unzipdir=str(tmp_path / "x"))
    model = FMU2Model(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=twin_fmu.identifier,
                      instanceName="rest")
    model.instantiate()
    model.setupExperiment(startTime=0.0)
    model.enterInitializationMode()
    model.exitInitializationMode()
    dx = np.empty(md.numberOfContinuousStates)
    model.getDerivatives(dx.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), dx.size)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    z, f_rope = model.getReal([vr["z_cabin"], vr["f_rope_cabin"]])
    # FMU state: serialize, perturb, restore
    state = model.getFMUstate()
    blob = model.serializeFMUstate(state)
    model.setReal([vr["state.z_c"]], [H0 + 0.1])
    assert model.getReal([vr["z_cabin"]])[0] == pytest.approx(H0 + 0.1)
    restored = model.deSerializeFMUstate(blob)
    model.setFMUstate(restored)
    assert model.getReal([vr["z_cabin"]])[0] == z
    model.setFMUstate(model.deSerializeFMUstate(blob, state))  # into an existing state
    assert model.getReal([vr["z_cabin"]])[0] == z
    model.freeFMUstate(state)
    model.freeFMUstate(restored)
    model.terminate()
    model.freeInstance()
    assert np.max(np.abs(dx)) < 1e-7
    assert z == pytest.approx(H0, abs=1e-9)
    assert f_rope > 0


def test_fmpy_trip_matches_twin(twin_fmu, rails, bench):
    """FMPy (CVode) on the FMU against the compiled simulator by RK4 (its most accurate method:
    the default AB2's own error, ~6e-4 on a_cabin here, would blur what is tested), same speed
    reference.

    FMPy holds a model-exchange FMU's inputs constant between communication points, while the
    twin interpolates w_ref linearly: at a 1 ms interval that hold alone costs about 1.6e-3 on
    a_cabin, so the FMU runs at 0.2 ms (rtol 1e-6) and is compared at the twin's 1 kHz samples.
    """
    from fmpy import simulate_fmu

    rate, every = 1000.0, 5
    w_ref = twin.speed_reference(bench, H0, H1, rate, 0.1, 0.1)
    t = np.arange(w_ref.size) / rate
    ref = twin.run(bench, w_ref, rate, H0, load_kg=LOAD, load_offset=OFFSET, rails=rails, method="rk4")
    signal = np.array(list(zip(t, w_ref)), dtype=[("time", float), ("w_ref", float)])
    names = ["f_rope_cabin", "a_cabin", "f_fric_cabin", "z_cabin", "i_q"]
    res = simulate_fmu(str(twin_fmu.path), start_time=0.0, stop_time=t[-1], input=signal, output=names,
                       output_interval=1.0 / (rate * every), relative_tolerance=1e-6)
    assert np.allclose(res["time"][::every][:t.size], t, atol=1e-9)
    errors = {n: rrms(res[n][::every][:t.size], ref.outputs[n]) for n in names}
    print("FMU (fmpy CVode) vs twin.run, relative RMS:", {n: f"{e:.2e}" for n, e in errors.items()})
    for n in ("f_rope_cabin", "a_cabin", "f_fric_cabin"):
        assert errors[n] < 1e-3, n
    assert abs(ref.outputs["f_fric_cabin"]).max() > 1.0  # friction is really there


def test_model_description_is_valid(twin_fmu, bench):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(twin_fmu.path)) == []
    md = read_model_description(str(twin_fmu.path), validate=True)
    assert md.fmiVersion == "2.0" and md.modelExchange is not None and md.coSimulation is not None
    assert md.modelExchange.modelIdentifier == md.coSimulation.modelIdentifier == twin_fmu.identifier
    assert md.modelExchange.providesDirectionalDerivative and md.coSimulation.providesDirectionalDerivative
    assert md.coSimulation.canInterpolateInputs
    by = {v.name: v for v in md.modelVariables}
    assert by["f_rope_cabin"].unit == "N" and by["w_ref"].unit == "rad/s" and by["a_cabin"].unit == "m/s2"
    # dependencies: z_cabin is the cabin height (state z_c) alone; a_cabin is an acceleration, so
    # it depends on what der(dz_c) depends on; nothing depends on the input but through the drive
    deps = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert deps["z_cabin"] == {"state.z_c"}
    der = {u.variable.name: {d.name for d in u.dependencies} for u in md.derivatives}
    assert deps["a_cabin"] == der["der(state.dz_c)"] and "state.z_c" in deps["a_cabin"]
    assert der["der(state.z_c)"] == {"state.dz_c"}
    assert "w_ref" in set().union(*der.values()) and "w_ref" not in der["der(state.dz_c)"]
    init = {u.variable.name: {d.name for d in u.dependencies} for u in md.initialUnknowns}
    assert {"m_c", "state.dz_c"} <= init["der(state.dz_c)"] and "rail.fault[1].rail" in init["f_fric_cabin"]
    assert md.numberOfContinuousStates == 35 and md.numberOfEventIndicators == 0
    by = {v.name: v for v in md.modelVariables}
    assert [v.name for v in md.modelVariables if v.causality == "input"] == ["w_ref"]
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert {"f_rope_cabin", "a_cabin", "f_fric_cabin", "z_cabin", "i_q"} <= outputs
    # states in the twin's order, each with its derivative; starts = the equilibrium at H0
    assert [d.variable.derivative.name for d in md.derivatives] == [f"state.{n}" for n in twin.compiled_twin().STATE_NAMES]
    assert float(by["state.z_c"].start) == pytest.approx(H0)
    assert float(by["m_c"].start) == pytest.approx(bench.cabin.mass + LOAD)
    # the fault table holds the three faults, the rest unused
    assert [float(by[f"rail.fault[{k}].rail"].start) for k in range(1, fmu.FAULT_ROWS + 1)] == [1, 0, 3] + [-1] * 5
    assert float(by["rail.cabin_right.mu[4]"].start) == pytest.approx(0.25)


def test_family_model_exports(tmp_path):
    """x5np (groups a,b,e,f,g): friction as FMU inputs; C equals numba; valid description."""
    from fmpy.validation import validate_fmu

    res = fmu.export_fmu(tmp_path / "x5np.fmu", "x5np", "test-bench", start_height=1.0, load_kg=5.0)
    assert validate_fmu(str(res.path)) == []
    assert set(res.inputs) == {"w_ref", "f_fric_c", "f_fric_cw"} and res.n_states == 11
    em = fmu.prepare("x5np", "test-bench", start_height=1.0, load_kg=5.0)
    lib = Lib(res.path, res.identifier, tmp_path / "x")
    worst_f, worst_y = _compare_at_random_states(lib, em.module, em.p, em.FT, em.MT, em.x0,
                                                 np.random.default_rng(2), n=100)
    assert worst_f < 1e-12 and worst_y < 1e-12


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_single_kind_exports(tmp_path, kind):
    """--kind me / cs: a valid FMU offering only that kind; the binary refuses the other."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model, FMU2Slave
    from fmpy.validation import validate_fmu

    res = fmu.export_fmu(tmp_path / f"{kind}.fmu", "x5np", "test-bench", start_height=1.0, kind=kind)
    assert validate_fmu(str(res.path)) == [] and res.kinds == (kind,)
    md = read_model_description(str(res.path))
    assert (md.modelExchange is not None) == (kind == "me") and (md.coSimulation is not None) == (kind == "cs")
    other = FMU2Slave if kind == "me" else FMU2Model
    wrong = other(guid=md.guid, unzipDirectory=extract(str(res.path), str(tmp_path / "x")),
                  modelIdentifier=res.identifier, instanceName="wrong")
    with pytest.raises(Exception, match="Failed to instantiate"):
        wrong.instantiate()
    with pytest.raises(ValueError, match="kind must be one of"):
        fmu.export_fmu(tmp_path / "bad.fmu", "x5np", "test-bench", kind="mecs")


def test_cli_fmu(tmp_path, capsys):
    from liftcore.cli import main

    out = tmp_path / "bench.fmu"
    assert main(["fmu", "--preset", "test-bench", "--start-height", "1.0", "--load", "5",
                 "--fault", "joint:1.25:0.5", "-o", str(out)]) == 0
    assert "FMI 2.0 Model Exchange + Co-Simulation FMU liftmon_twin" in capsys.readouterr().out
    with zipfile.ZipFile(out) as zf:
        assert {"modelDescription.xml", "binaries/linux64/liftmon_twin.so", "sources/liftmon_twin.c"} <= set(zf.namelist())
    for argv, message in ((["-o", str(tmp_path / "a.zip")], "must end in .fmu"),
                          (["--start-height", "9", "-o", str(out)], "outside the travel"),
                          (["--model", "x9", "-o", str(out)], "groups a (control) and e")):
        with pytest.raises(SystemExit) as exc:
            main(["fmu", "--preset", "test-bench", *argv])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


def test_a_two_to_one_lift_exports_and_its_fmu_rides_as_its_twin(tmp_path):
    """Issue 24: the FMU export follows 2:1 roping (the same equations in the car's travel, the lift's
    values in the FMU's parameters): FMPy on the low-rise 2:1 lift's FMU against its twin."""
    from fmpy import simulate_fmu

    lift = preset("low-rise-mrl")
    assert lift.rope.roping == 2
    h0, h1, load, rate, every = 4.5, 5.2, 300.0, 1000.0, 5
    rails = RailSet.for_lift(lift, [JointMisalignment(5.0, 1.0)])
    res = fmu.export_fmu(tmp_path / "mrl.fmu", "twin", "low-rise-mrl", start_height=h0, load_kg=load, rails=rails)
    w_ref = twin.speed_reference(lift, h0, h1, rate, 0.1, 0.1)
    t = np.arange(w_ref.size) / rate
    ref = twin.run(lift, w_ref, rate, h0, load_kg=load, rails=rails, method="rk4")
    signal = np.array(list(zip(t, w_ref)), dtype=[("time", float), ("w_ref", float)])
    names = ["f_rope_cabin", "a_cabin", "f_fric_cabin", "z_cabin"]
    out = simulate_fmu(str(res.path), start_time=0.0, stop_time=t[-1], input=signal, output=names,
                       output_interval=1.0 / (rate * every), relative_tolerance=1e-6)
    for n in ("f_rope_cabin", "a_cabin", "f_fric_cabin"):
        assert rrms(out[n][::every][:t.size], ref.outputs[n]) < 1e-3, n
    assert abs(out["z_cabin"][-1] - ref.outputs["z_cabin"][-1]) < 1e-4
