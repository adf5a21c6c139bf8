"""FMI both ways: liftmon's exported FMU through the import path, third-party FMUs, bad input.

* round trip: the exported twin FMU run by ``liftcore.fmi.twin`` (Model Exchange by liftmon's
  integrator, Co-Simulation by the FMU's own) matches ``twin.run`` on a test-bench and a mid-rise
  trip within 1e-4 relative RMS on rope tension, cabin acceleration and friction;
* directional derivatives of the exported FMU equal central differences of its own derivatives;
* an FMU liftmon did not generate (tests/liftcore/fmu_fixtures/rope_cabin.c, compiled here with gcc
  against fmpy's FMI 2.0 headers) reproduces its closed-form solution through the import path,
  with its units (kN) converted and its start height taken from the trip;
* corrupt zip, missing platform binary, FMI version other than 2.0, a mapping naming a missing
  variable, unit mismatches: each a clear error; an FMU that segfaults or hangs in its smoke run
  is reported by the child process that ran it.
"""

import json
import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fmpy")
if shutil.which(os.environ.get("CC") or "gcc") is None:
    pytest.skip("no C compiler (gcc)", allow_module_level=True)

from liftcore.fmi import export as fx  # noqa: E402
from liftcore.fmi.isolation import smoke_run  # noqa: E402
from liftcore.fmi.mapping import FMUImportError  # noqa: E402
from liftcore.fmi.twin import FMUTwin  # noqa: E402
from liftcore.physics import twin  # noqa: E402
from liftcore.physics.params import preset  # noqa: E402
from liftcore.physics.rails import JointMisalignment, RailSet  # noqa: E402

FIXTURES = Path(__file__).parent / "fmu_fixtures"
RATE = 1000.0


def rrms(a, ref):
    return float(np.sqrt(np.mean((a - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


# --- round trip --------------------------------------------------------------------------------------

TRIPS = {  # preset: (start, end, load, faults): a faulted test-bench ride, one mid-rise floor
    "test-bench": (0.6, 1.6, 12.0, [JointMisalignment(1.25, 1.0)]),
    "mid-rise": (None, 3.5, 300.0, []),
}


_TRIPS_BUILT: dict = {}


def _trip(name, tmp_path_factory):
    """The exported FMU of a trip's lift and the native twin's run of it (built once per module)."""
    if name in _TRIPS_BUILT:
        return _TRIPS_BUILT[name]
    params = preset(name)
    h0, h1, load, faults = TRIPS[name]
    h0 = params.motion.lowest if h0 is None else h0
    rails = RailSet.for_lift(params, faults)
    path = tmp_path_factory.mktemp("rt") / f"{name}.fmu"
    res = fx.export_fmu(path, "twin", name, start_height=h0, load_kg=load, rails=rails, rate_hz=RATE)
    w_ref = twin.speed_reference(params, h0, h1, RATE, 0.2, 0.2)
    ref = twin.run(params, w_ref, RATE, h0, load_kg=load, rails=rails)
    _TRIPS_BUILT[name] = (name, res, w_ref, ref)
    return _TRIPS_BUILT[name]


@pytest.fixture(scope="module", params=sorted(TRIPS))
def round_trip(request, tmp_path_factory):
    return _trip(request.param, tmp_path_factory)


@pytest.fixture(scope="module")
def bench_trip(tmp_path_factory):
    return _trip("test-bench", tmp_path_factory)


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_round_trip_matches_native_twin(round_trip, kind):
    name, res, w_ref, ref = round_trip
    with FMUTwin(res.path, kind=kind) as ft:
        out = ft.run({"w_ref": w_ref}, RATE, load_kg=ref.load_kg)
    errors = {n: rrms(out.outputs[n], ref.outputs[n]) for n in ("f_rope_cabin", "a_cabin", "f_fric_cabin", "f_fric_cw")}
    print(f"{name} {kind}: relative RMS against twin.run", {n: f"{e:.1e}" for n, e in errors.items()})
    for n, e in errors.items():
        assert e < 1e-4, (n, e)
    assert np.ptp(ref.outputs["a_cabin"]) > 0.1 and np.ptp(ref.outputs["f_fric_cabin"]) > 0.1  # a real ride
    if kind == "me":  # liftmon's integrator chose the native twin's rule and step from the FMU's Jacobian
        assert out.info["method"] == "ab2" and out.info["n_sub"] == ref.info["n_sub"]
        assert np.allclose(out.states, ref.states, rtol=1e-7, atol=1e-9)


def test_held_inputs_are_worse_than_interpolated(bench_trip):
    """The reason the importer drives inputs itself: a Co-Simulation master that holds w_ref over
    each interval (no input derivatives) is visibly off on the cabin acceleration."""
    name, res, w_ref, ref = bench_trip
    from fmpy import simulate_fmu

    t = np.arange(w_ref.size) / RATE
    signal = np.array(list(zip(t, w_ref)), dtype=[("time", float), ("w_ref", float)])
    held = simulate_fmu(str(res.path), fmi_type="CoSimulation", stop_time=t[-1], input=signal,
                        output=["a_cabin"], output_interval=1.0 / RATE)
    e_held = rrms(held["a_cabin"][:t.size], ref.outputs["a_cabin"])
    assert e_held > 1e-4, e_held  # fmpy's own CS run works, but holds the input


# --- directional derivatives -------------------------------------------------------------------------

def test_directional_derivatives_match_differences(bench_trip, tmp_path):
    name, res, w_ref, ref = bench_trip
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Model

    md = read_model_description(str(res.path))
    model = FMU2Model(guid=md.guid, unzipDirectory=extract(str(res.path), str(tmp_path / "x")),
                      modelIdentifier=res.identifier, instanceName="dd")
    model.instantiate()
    model.setupExperiment(startTime=0.0)
    model.enterInitializationMode()
    model.exitInitializationMode()
    model.enterContinuousTimeMode()
    vr = {v.name: v.valueReference for v in md.modelVariables}
    x_vr = [d.variable.derivative.valueReference for d in md.derivatives]
    dx_vr = [d.variable.valueReference for d in md.derivatives]
    y_vr = [vr[n] for n in ("a_cabin", "f_fric_cabin", "f_rope_cabin", "torque")]
    rng = np.random.default_rng(7)
    along = np.flatnonzero(np.arange(len(x_vr)) % 5 == 0)  # a spread of states, not all 35
    worst = 0.0
    for trial in range(4):
        x = ref.states[rng.integers(50, ref.t.size - 50)] * (1 + 1e-3 * rng.standard_normal(len(x_vr)))
        u = rng.uniform(-3.0, 3.0)
        model.setReal([vr["w_ref"]], [u])
        model.setReal(x_vr, list(x))

        def unknowns(xx, uu):
            model.setReal(x_vr, list(xx))
            model.setReal([vr["w_ref"]], [uu])
            return np.array(model.getReal(dx_vr + y_vr))

        model.setReal(x_vr, list(x))
        for j in list(along) + ["u"]:
            known = [vr["w_ref"]] if j == "u" else [x_vr[j]]
            model.setReal(x_vr, list(x))
            model.setReal([vr["w_ref"]], [u])
            dd = np.array(model.getDirectionalDerivative(dx_vr + y_vr, known, [1.0]))
            if j == "u":
                h = 1e-6
                fd = (unknowns(x, u + h) - unknowns(x, u - h)) / (2 * h)
            else:
                h = 1e-6 * max(abs(x[j]), 1e-3)
                xp, xm = x.copy(), x.copy()
                xp[j] += h
                xm[j] -= h
                fd = (unknowns(xp, u) - unknowns(xm, u)) / (2 * h)
            scale = np.maximum(np.abs(fd), 1e-6 * np.max(np.abs(fd)) + 1e-12)
            err = float(np.max(np.abs(dd - fd) / scale))
            worst = max(worst, err)
            assert err < 1e-4, (trial, j, err)
    print(f"directional derivative vs central differences: worst relative error {worst:.1e}")
    model.terminate()
    model.freeInstance()


# --- a third-party FMU ---------------------------------------------------------------------------------

ROPE_CABIN = dict(m=200.0, k=2.0e4, c=150.0, b=40.0, r=0.1)

_MD = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="{version}" modelName="RopeCabin" guid="{{8c4e810f-3df3-4a00-8276-176fa3c9f000}}"
  generationTool="hand-written C (liftmon test fixture)" numberOfEventIndicators="0">
  <ModelExchange modelIdentifier="rope_cabin"/>
  <CoSimulation modelIdentifier="rope_cabin" canHandleVariableCommunicationStepSize="true" canInterpolateInputs="true"/>
  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit><Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit><Unit name="rad/s"><BaseUnit s="-1" rad="1"/></Unit>
    <Unit name="kN"><BaseUnit kg="1" m="1" s="-2" factor="1000"/></Unit><Unit name="N"><BaseUnit kg="1" m="1" s="-2"/></Unit>
    <Unit name="kg"><BaseUnit kg="1"/></Unit>
  </UnitDefinitions>
  <DefaultExperiment startTime="0" stopTime="1" stepSize="0.001"/>
  <ModelVariables>
    <ScalarVariable name="s" valueReference="0" causality="local" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="y" valueReference="1" causality="local" variability="continuous" initial="exact"><Real unit="m" start="0"/></ScalarVariable>
    <ScalarVariable name="v" valueReference="2" causality="local" variability="continuous" initial="exact"><Real unit="m/s" start="0"/></ScalarVariable>
    <ScalarVariable name="der(s)" valueReference="3" causality="local" variability="continuous"><Real derivative="1"/></ScalarVariable>
    <ScalarVariable name="der(y)" valueReference="4" causality="local" variability="continuous"><Real derivative="2"/></ScalarVariable>
    <ScalarVariable name="der(v)" valueReference="5" causality="local" variability="continuous"><Real derivative="3"/></ScalarVariable>
    <ScalarVariable name="w" valueReference="6" causality="input" variability="continuous"><Real unit="rad/s" start="0"/></ScalarVariable>
    <ScalarVariable name="cabin.z" valueReference="7" causality="output" variability="continuous"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="cabin.v" valueReference="8" causality="output" variability="continuous"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="cabin.a" valueReference="9" causality="output" variability="continuous"><Real unit="m/s2"/></ScalarVariable>
    <ScalarVariable name="rope.F" valueReference="10" causality="output" variability="continuous"><Real unit="kN"/></ScalarVariable>
    <ScalarVariable name="guide.F" valueReference="11" causality="output" variability="continuous"><Real unit="N"/></ScalarVariable>
    <ScalarVariable name="m" valueReference="12" causality="parameter" variability="fixed" initial="exact"><Real unit="kg" start="200"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="13" causality="parameter" variability="fixed" initial="exact"><Real start="20000"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="14" causality="parameter" variability="fixed" initial="exact"><Real start="150"/></ScalarVariable>
    <ScalarVariable name="b" valueReference="15" causality="parameter" variability="fixed" initial="exact"><Real start="40"/></ScalarVariable>
    <ScalarVariable name="r" valueReference="16" causality="parameter" variability="fixed" initial="exact"><Real unit="m" start="0.1"/></ScalarVariable>
    <ScalarVariable name="z0" valueReference="17" causality="parameter" variability="fixed" initial="exact"><Real unit="m" start="1.5"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="8"/><Unknown index="9"/><Unknown index="10"/><Unknown index="11"/><Unknown index="12"/></Outputs>
    <Derivatives><Unknown index="4"/><Unknown index="5"/><Unknown index="6"/></Derivatives>
    <InitialUnknowns><Unknown index="4"/><Unknown index="5"/><Unknown index="6"/><Unknown index="8"/><Unknown index="9"/><Unknown index="10"/><Unknown index="11"/><Unknown index="12"/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""

MAPPING = {
    "description": "a supplier's rope-and-cabin model",
    "inputs": {"w_ref": {"variable": "w", "unit": "rad/s"}, "start_height_m": "z0"},
    "outputs": {"z_cabin": "cabin.z", "v_cabin": "cabin.v", "a_cabin": {"variable": "cabin.a", "unit": "m/s2"},
                "f_rope_cabin": "rope.F", "f_fric_cabin": "guide.F"},
}


def build_rope_cabin(out: Path, *, defines=(), version="2.0", platform="linux64", md=None, extra=()) -> Path:
    """Compile the fixture's C (with the ``extra`` fixture sources) with gcc against fmpy's FMI 2.0
    headers and zip it as an FMU."""
    from fmpy import __file__ as fmpy_init

    headers = Path(fmpy_init).parent / "c-code"
    so = out.with_suffix(".so")
    cmd = [os.environ.get("CC") or "gcc", "-std=gnu99", "-O1", "-fPIC", "-shared", *[f"-D{d}" for d in defines],
           "-I", str(headers), "-o", str(so), str(FIXTURES / "rope_cabin.c"), *[str(FIXTURES / e) for e in extra],
           "-lm"]
    subprocess.run(cmd, check=True, capture_output=True)
    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("modelDescription.xml", md or _MD.format(version=version))
        zf.write(so, f"binaries/{platform}/rope_cabin.so")
        zf.write(FIXTURES / "rope_cabin.c", "sources/rope_cabin.c")
    return out


def rope_cabin_exact(t, w0, w1, m, k, c, b, r):
    """Closed form of the fixture for w = w0 + w1 t from rest: v, a, rope force (N), guide force.

    With beta = r w and e = s - y the rope stretch: e' = beta - v, m v' = k e + c (beta - v) - b v.
    Particular solution v_p = beta + v1, e_p = e0 + e1 t (e1 = b r w1 / k = -v1,
    e0 = (m r w1 + (c + b) v1 + b r w0) / k); the rest q = v - v_p obeys m q'' + (c + b) q' + k q = 0.
    """
    beta0, beta1 = r * w0, r * w1
    e1 = b * beta1 / k
    v1 = -e1
    e0 = (m * beta1 + (c + b) * v1 + b * beta0) / k
    q0 = -(beta0 + v1)
    d0 = -e0
    dq0 = (k * d0 - (c + b) * q0) / m
    sigma = (c + b) / (2 * m)
    wd = np.sqrt(k / m - sigma ** 2)
    A, B = q0, (dq0 + sigma * q0) / wd
    decay = np.exp(-sigma * t)
    q = decay * (A * np.cos(wd * t) + B * np.sin(wd * t))
    dq = decay * ((-sigma * A + wd * B) * np.cos(wd * t) + (-sigma * B - wd * A) * np.sin(wd * t))
    # d from d' = -q: d = (m q' + (c + b) q) / k
    d = (m * dq + (c + b) * q) / k
    v = beta0 + beta1 * t + v1 + q
    e = e0 + e1 * t + d
    a = beta1 + dq
    f_rope = m * 9.81 + k * e + c * (beta0 + beta1 * t - v)
    return v, a, f_rope, b * v


@pytest.fixture(scope="module")
def rope_cabin(tmp_path_factory):
    return build_rope_cabin(tmp_path_factory.mktemp("tp") / "rope_cabin.fmu")


@pytest.mark.parametrize("kind", ["me", "cs"])
def test_third_party_fmu_reproduces_its_closed_form(rope_cabin, kind):
    n = 801
    t = np.arange(n) / 500.0
    w0, w1 = 2.0, 3.0
    w = w0 + w1 * t  # a ramp: linear between samples, so both integrators see it exactly
    with FMUTwin(rope_cabin, MAPPING, kind=kind) as ft:
        assert ft.kind == kind
        out = ft.run({"w_ref": w}, 500.0, start_height=2.25)
    v, a, f_rope, f_guide = rope_cabin_exact(t, w0, w1, **ROPE_CABIN)
    assert out.outputs["z_cabin"][0] == pytest.approx(2.25)  # the start height went to parameter z0
    z_exact = 2.25 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2) / 500.0])  # trapezoid of v
    errors = {"v_cabin": rrms(out.outputs["v_cabin"], v), "a_cabin": rrms(out.outputs["a_cabin"], a),
              "f_rope_cabin": rrms(out.outputs["f_rope_cabin"], f_rope),  # kN in the FMU, N here
              "f_fric_cabin": rrms(out.outputs["f_fric_cabin"], f_guide)}
    print(f"third-party {kind}: relative RMS against the closed form", {k: f"{e:.1e}" for k, e in errors.items()})
    tol = 2e-4 if kind == "me" else 1e-7  # liftmon's AB2 at the twin's step / the FMU's RK4 at 0.1 ms
    for name, e in errors.items():
        assert e < tol, (name, e)
    assert np.max(np.abs(out.outputs["z_cabin"] - z_exact)) < 1e-5
    if kind == "me":
        assert out.info["method"] == "ab2"  # its modes are damped; Jacobian by differences (none provided)
        # and it is AB2: second order, a step half as long has a quarter of the error
        h = 1.0 / out.internal_rate_hz
        with FMUTwin(rope_cabin, _mapping("solver", {"step": h / 2}), kind="me") as ft:
            finer = ft.run({"w_ref": w}, 500.0, start_height=2.25)
        ratio = errors["a_cabin"] / rrms(finer.outputs["a_cabin"], a)
        assert 3.5 < ratio < 4.5, ratio


def test_held_input_would_miss_the_ramp(rope_cabin):
    """ME with the input held over each interval (what simulate_fmu does) is measurably worse than
    liftmon's stage-wise input on the same FMU, same step."""
    from fmpy import simulate_fmu

    t = np.arange(401) / 500.0
    w = 2.0 + 3.0 * t
    v, a, _, _ = rope_cabin_exact(t, 2.0, 3.0, **ROPE_CABIN)
    signal = np.array(list(zip(t, w)), dtype=[("time", float), ("w", float)])
    held = simulate_fmu(str(rope_cabin), fmi_type="ModelExchange", stop_time=t[-1], input=signal,
                        output=["cabin.a"], output_interval=1 / 500.0, relative_tolerance=1e-8)
    with FMUTwin(rope_cabin, MAPPING, kind="me") as ft:
        ours = ft.run({"w_ref": w}, 500.0, start_height=1.5)
    assert rrms(ours.outputs["a_cabin"], a) < 0.1 * rrms(held["cabin.a"][:t.size], a)


def test_fmu_check_cli(rope_cabin, tmp_path, capsys):
    from liftcore.cli import main

    m = tmp_path / "map.json"
    m.write_text(json.dumps(MAPPING))
    status = main(["fmu", "check", str(rope_cabin), "--mapping", str(m)])
    out = capsys.readouterr().out
    assert "FMI 2.0 Model Exchange + Co-Simulation" in out and "rope.F" in out and "kN" in out
    assert "smoke run   ok" in out
    assert "NOT usable as the twin of a trip" in out and "gives no f_fric_cw" in out  # it has no counterweight
    assert status == 1
    full = tmp_path / "full.json"
    full.write_text(json.dumps({**MAPPING, "outputs": {**MAPPING["outputs"], "f_fric_cw": "guide.F"}}))
    assert main(["fmu", "check", str(rope_cabin), "--mapping", str(full)]) == 0
    assert "  usable as the twin of a trip" in capsys.readouterr().out


def _ball(tmp_path) -> Path:
    from fmpy import __file__ as fmpy_init

    so = tmp_path / "bouncing_ball.so"
    subprocess.run([os.environ.get("CC") or "gcc", "-std=c99", "-O1", "-fPIC", "-shared", "-I",
                    str(Path(fmpy_init).parent / "c-code"), "-o", str(so), str(FIXTURES / "bouncing_ball.c"), "-lm"],
                   check=True, capture_output=True)
    path = tmp_path / "ball.fmu"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("modelDescription.xml", _BALL_MD)
        zf.write(so, "binaries/linux64/bouncing_ball.so")
    return path


def test_fmu_check_of_an_fmu_no_trip_signal_drives(tmp_path, capsys):
    """An FMU with no inputs at all (as the Reference FMUs BouncingBall, VanDerPol, Dahlquist): the
    smoke run runs it; the verdict says plainly why it is not a twin, and the exit status agrees,
    also when a mapping binds every output the analysis needs."""
    from liftcore.cli import main

    ball = _ball(tmp_path)
    assert main(["fmu", "check", str(ball)]) == 1
    out = capsys.readouterr().out
    assert "smoke run   ok" in out and "no input takes w_ref" in out, out
    assert "NOT usable as the twin of a trip" in out and "gives no f_fric_cabin, f_fric_cw, z_cabin" in out
    m = tmp_path / "height.json"
    m.write_text(json.dumps({"outputs": {"z_cabin": "ball.h", "v_cabin": "ball.v"}}))
    status = main(["fmu", "check", str(ball), "--mapping", str(m)])
    out = capsys.readouterr().out
    assert "smoke run   ok" in out and "gives no f_fric_cabin, f_fric_cw," in out and status == 1, out
    assert "usable as the twin of a trip" not in out.replace("NOT usable as the twin of a trip", "")
    m.write_text(json.dumps({"outputs": {"z_cabin": "ball.h", "f_fric_cabin": "ball.v", "f_fric_cw": "ball.v"}}))
    assert main(["fmu", "check", str(ball), "--mapping", str(m)]) == 1  # a speed is no force
    assert "unit mismatch for output 'f_fric_cabin'" in capsys.readouterr().err


# --- bad input -------------------------------------------------------------------------------------------

def _md_variant(**changes):
    text = _MD.format(version="2.0")
    for old, new in changes.items():
        text = text.replace(old, new)
    return text


def test_bad_archives(rope_cabin, tmp_path):
    junk = tmp_path / "junk.fmu"
    junk.write_bytes(os.urandom(4096))
    with pytest.raises(FMUImportError, match="not a zip archive"):
        FMUTwin(junk)
    truncated = tmp_path / "truncated.fmu"
    data = rope_cabin.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(FMUImportError, match="zip archive"):
        FMUTwin(truncated)
    flipped = tmp_path / "flipped.fmu"  # one byte of a member changed: its CRC fails
    with zipfile.ZipFile(rope_cabin) as zf:
        info = zf.getinfo("sources/rope_cabin.c")
    raw = bytearray(data)
    raw[info.header_offset + 30 + len(info.filename) + 10] ^= 0xFF
    flipped.write_bytes(bytes(raw))
    with pytest.raises(FMUImportError, match="damaged zip archive"):
        FMUTwin(flipped)
    with pytest.raises(FMUImportError, match="does not exist"):
        FMUTwin(tmp_path / "nowhere.fmu")


def test_missing_binary_and_other_fmi_versions(tmp_path):
    win = build_rope_cabin(tmp_path / "win.fmu", platform="win64")
    with pytest.raises(FMUImportError, match=r"no binary for this platform \(linux64\).*binaries for win64"):
        FMUTwin(win)
    for version in ("1.0", "3.0"):
        f = build_rope_cabin(tmp_path / f"v{version}.fmu", md=_md_variant(**{'fmiVersion="2.0"': f'fmiVersion="{version}"'}))
        with pytest.raises(FMUImportError, match=f"FMI {version} FMU; liftmon imports FMI 2.0 only"):
            FMUTwin(f)


def _mapping(section, entries, replace=False):
    out = json.loads(json.dumps(MAPPING))
    out[section] = dict(entries) if replace else {**out.get(section, {}), **entries}
    return out


@pytest.mark.parametrize("mapping, message", [
    (_mapping("outputs", {"z_cabin": "cabin.height"}),
     "names FMU variable 'cabin.height' for output 'z_cabin'.*no such variable"),
    (_mapping("outputs", {"f_rope_cabin": {"variable": "rope.F", "unit": "N"}}),
     "unit mismatch for output 'f_rope_cabin': the mapping says 'N' for FMU variable 'rope.F', the FMU declares 'kN'"),
    (_mapping("outputs", {"z_cabin": "rope.F"}),
     "unit mismatch for output 'z_cabin': liftmon's z_cabin is in m, FMU variable 'rope.F' is in 'kN'"),
    (_mapping("outputs", {"z_cabin": "m"}), "'m' mapped to output 'z_cabin' has causality 'parameter'"),
    (_mapping("inputs", {"start_height_m": "z0"}, replace=True), r"input\(s\) w are not in mapping"),
    (_mapping("inputs", {"i_q": "k"}), "'k' is a parameter but 'i_q' is a trip-log signal"),
    (_mapping("parameters", {"cabin.z": 3.0}), "not a parameter of the FMU"),
    (_mapping("solver", {"method": "euler"}), "does not follow the schema at solver/method"),
    (_mapping("outputs", {"z_cabin": {"unit": "m"}}), "does not follow the schema at outputs/z_cabin"),
])
def test_bad_mappings(rope_cabin, mapping, message):
    with pytest.raises(FMUImportError, match=message):
        FMUTwin(rope_cabin, mapping)


def test_mapping_file_errors(rope_cabin, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FMUImportError, match="is not JSON"):
        FMUTwin(rope_cabin, bad)
    with pytest.raises(FMUImportError, match="offers no Co-Simulation"):
        me_only = build_rope_cabin(tmp_path / "me.fmu", md=_md_variant(**{
            '<CoSimulation modelIdentifier="rope_cabin" canHandleVariableCommunicationStepSize="true" canInterpolateInputs="true"/>': ""}))
        FMUTwin(me_only, MAPPING, kind="cs")


@pytest.mark.parametrize("kind, fault, message", [
    ("me", "FAULT_CRASH", "crashed (segmentation fault)"),
    ("cs", "FAULT_CRASH", "crashed (segmentation fault)"),
    ("cs", "FAULT_HANG", "did not finish a 0.5 s smoke run within 20 s"),  # the child needs a few s to start
])
def test_smoke_run_survives_crash_and_hang(tmp_path, kind, fault, message):
    """The smoke run is a child process: the FMU's segfault or endless loop ends it, not the caller
    (which goes on to the next check; test_fmu_check_cli runs a healthy smoke run)."""
    bad = build_rope_cabin(tmp_path / f"{fault}.fmu", defines=[fault])
    m = tmp_path / "map.json"
    m.write_text(json.dumps(MAPPING))
    res = smoke_run(bad, m, kind, timeout_s=20.0 if fault == "FAULT_HANG" else 120.0)
    assert not res.ok and message in res.message, res.message


# --- the CLI with an FMU as the twin ----------------------------------------------------------------------

def test_simulate_and_estimate_with_twin_fmu(tmp_path, capsys):
    """``--twin-fmu``: the exported twin gives the same synthetic log and the same estimate KPIs as
    the native twin (within 1 %; in fact to rounding)."""
    from liftcore.cli import main
    from liftcore.trip.codecs import load_trip

    fmu_path = tmp_path / "bench.fmu"
    common = ["--preset", "test-bench", "--load", "20"]
    assert main(["fmu", *common, "--start-height", "0.5", "-o", str(fmu_path)]) == 0
    trip = ["simulate", *common, "--from-height", "0.5", "--to-height", "1.7", "--seed", "3"]
    assert main([*trip, "-o", str(tmp_path / "native.parquet")]) == 0
    assert main([*trip, "--twin-fmu", str(fmu_path), "-o", str(tmp_path / "fmu.parquet")]) == 0
    native_log, fmu_log = load_trip(tmp_path / "native.parquet"), load_trip(tmp_path / "fmu.parquet")
    for col in ("a_cabin", "f_rope_cabin", "i_q", "true_f_fric_cabin", "true_f_fric_cw"):
        assert rrms(np.asarray(fmu_log[col]), np.asarray(native_log[col])) < 1e-6, col
    capsys.readouterr()
    summaries = []
    for extra in ([], ["--twin-fmu", str(fmu_path)]):
        assert main(["estimate", str(tmp_path / "native.parquet"), "--preset", "test-bench", *extra]) == 0
        summaries.append(json.loads(capsys.readouterr().out))
    native_kpi, fmu_kpi = summaries[0]["kpi"], summaries[1]["kpi"]
    for k in ("rms_deviation_n", "max_deviation_n"):
        assert fmu_kpi[k] == pytest.approx(native_kpi[k], rel=1e-2), k
    assert fmu_kpi["max_deviation_height_m"] == pytest.approx(native_kpi["max_deviation_height_m"], abs=1e-3)
    # usage errors name the problem
    for argv, message in (([*trip, "--twin-fmu", str(tmp_path / "none.fmu"), "-o", str(tmp_path / "x.parquet")],
                           "does not exist"),
                          ([*trip[:-2], "--from-height", "0.9", "--twin-fmu", str(fmu_path), "-o",
                            str(tmp_path / "x.parquet")], "the FMU's cabin starts at 0.5000 m but the trip at 0.9000 m"),
                          ([*trip, "--fault", "joint:1.0:0.5", "--twin-fmu", str(fmu_path), "-o",
                            str(tmp_path / "x.parquet")], "cannot be combined with --twin-fmu")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert message in capsys.readouterr().err


# --- the service's trip analysis with an installation's FMU ---------------------------------------------

def test_trip_analysis_with_twin_fmu_matches_native(tmp_path):
    """``liftcore.analysis.analyse_trip`` (what the service's worker runs per trip) with
    ``twin_fmu`` in the installation config: the FMU runs in a limited child process and the KPIs
    equal those of the native twin within 1 %; a crashing FMU fails the trip with a message naming it."""
    from liftcore.analysis import analyse_trip
    from liftcore.estimation.family import ModelError
    from liftcore.physics import sensors

    params = preset("test-bench")
    rails = RailSet.for_lift(params, [JointMisalignment(1.25, 1.0)])
    result = twin.simulate_trip(params, 0.4, 2.0, load_kg=15.0, rails=rails)
    log = sensors.trip_log(result, trip_id="fmu-kpi", mode="service", seed=5)
    # the installation's twin: the healthy lift (the native analysis also runs the fault-free twin)
    fmu_path = fx.export_fmu(tmp_path / "inst.fmu", "twin", "test-bench", start_height=0.4, load_kg=15.0).path
    config = {"preset": "test-bench", "estimator": {"model": "x5np", "sensors": "y6", "cw_friction": "twin"},
              "bin_edges": list(np.linspace(0.3, 2.1, 10))}
    native = analyse_trip(log, config).to_dict()
    ours = analyse_trip(log, {**config, "twin_fmu": {"path": str(fmu_path), "timeout_s": 120}}).to_dict()
    assert native["directions"].keys() == ours["directions"].keys() == {"up"}
    k_native, k_ours = native["directions"]["up"]["kpis"], ours["directions"]["up"]["kpis"]
    for key in ("rms_deviation", "max_abs_deviation", "mean_f_estimated", "mean_f_twin"):
        assert k_ours[key] == pytest.approx(k_native[key], rel=1e-2), key
    assert k_ours["max_deviation_height"] == pytest.approx(k_native["max_deviation_height"], abs=1e-3)
    crash = build_rope_cabin(tmp_path / "crash.fmu", defines=["FAULT_CRASH"])
    m = tmp_path / "map.json"
    m.write_text(json.dumps({**MAPPING, "outputs": {**MAPPING["outputs"], "f_fric_cw": "guide.F"}}))
    with pytest.raises(ModelError, match=r"crash.fmu: the FMU crashed \(segmentation fault\)"):
        analyse_trip(log, {**config, "twin_fmu": {"path": str(crash), "mapping": str(m), "timeout_s": 120}})


_BALL_MD = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="BouncingBall" guid="{a1b2c3d4-0000-4000-8000-000000000bb1}"
  generationTool="hand-written C (liftmon test fixture)" numberOfEventIndicators="1">
  <ModelExchange modelIdentifier="bouncing_ball"/>
  <UnitDefinitions><Unit name="m"><BaseUnit m="1"/></Unit><Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit></UnitDefinitions>
  <ModelVariables>
    <ScalarVariable name="h" valueReference="0" causality="local" variability="continuous" initial="calculated"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="v" valueReference="1" causality="local" variability="continuous" initial="calculated"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="der(h)" valueReference="2" causality="local" variability="continuous"><Real derivative="1"/></ScalarVariable>
    <ScalarVariable name="der(v)" valueReference="3" causality="local" variability="continuous"><Real derivative="2"/></ScalarVariable>
    <ScalarVariable name="ball.h" valueReference="4" causality="output" variability="continuous"><Real unit="m"/></ScalarVariable>
    <ScalarVariable name="ball.v" valueReference="5" causality="output" variability="continuous"><Real unit="m/s"/></ScalarVariable>
    <ScalarVariable name="g" valueReference="6" causality="parameter" variability="fixed" initial="exact"><Real start="9.81"/></ScalarVariable>
    <ScalarVariable name="e" valueReference="7" causality="parameter" variability="fixed" initial="exact"><Real start="0.8"/></ScalarVariable>
    <ScalarVariable name="h0" valueReference="8" causality="parameter" variability="fixed" initial="exact"><Real unit="m" start="1"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="5"/><Unknown index="6"/></Outputs>
    <Derivatives><Unknown index="3"/><Unknown index="4"/></Derivatives>
    <InitialUnknowns><Unknown index="1"/><Unknown index="2"/><Unknown index="3"/><Unknown index="4"/><Unknown index="5"/><Unknown index="6"/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def test_third_party_state_events(tmp_path):
    """A Model Exchange FMU with a state event (the bouncing ball): the importer's integrator
    detects the impacts through the event indicator and lets the FMU reflect the ball; impact
    times and apex heights follow the closed form (events located to the end of a 0.5 ms step)."""
    path = _ball(tmp_path)
    rate, n = 1000.0, 3001
    with FMUTwin(path, {"outputs": {"z_cabin": "ball.h", "v_cabin": "ball.v"}}) as ft:
        assert ft.kind == "me"
        res = ft.run({"w_ref": np.zeros(n)}, rate, start_height=1.0)
    h, v = res.outputs["z_cabin"], res.outputs["v_cabin"]
    g, e, h0 = 9.81, 0.8, 1.0
    t1 = np.sqrt(2 * h0 / g)
    impacts = t1 + np.concatenate([[0.0], np.cumsum(2 * t1 * e ** np.arange(1, 12))])
    impacts = impacts[impacts < (n - 1) / rate - 0.05]  # 6 impacts in 3 s
    up = np.flatnonzero((v[1:] > 0) & (v[:-1] <= 0)) + 1  # samples where the velocity turned upward
    assert res.info["events"] == impacts.size == up.size
    # located to the step's end (h = 0.5 ms), each impact is late by up to h, and the flight after
    # it longer by up to 2 e h: the error grows by at most (1 + 2 e) h per impact, plus a sample
    h_step = 1.0 / res.internal_rate_hz
    bound = (1 + 2 * e) * h_step * np.arange(1, impacts.size + 1) + 1.0 / rate
    assert np.all(np.abs(up / rate - impacts) <= bound), (up / rate - impacts, bound)
    apex = [h[a:b].max() for a, b in zip(up, list(up[1:]) + [n])]
    assert np.allclose(apex[:-1], h0 * e ** (2 * np.arange(1, len(apex))), rtol=2e-2), apex  # last: cut off
    assert h.min() > -1e-2  # never far below the floor


def test_fmu_starting_elsewhere_is_refused(bench_trip):
    name, res, w_ref, ref = bench_trip
    with FMUTwin(res.path, kind="cs") as ft:
        with pytest.raises(FMUImportError, match=r"the FMU's cabin starts at 0.6000 m but the trip at 1.2000 m"):
            ft.run({"w_ref": w_ref}, RATE, start_height=1.2)
