"""Virtual sensors on the twin (liftcore.physics.sensors) and the trip logs made from them.

* the sensor groups and sets are those of the paper's Table 3 (checked against an independent
  copy of the table, in the paper's own symbols);
* noise is seeded, has the configured standard deviation, and scales to zero; the encoder is
  quantised to its counts;
* a synthetic trip log validates, carries the ground truth, and a service log has only the
  drive's channels;
* issue 2's bad-input requirement on twin-made logs: a missing channel, a NaN, time running
  backwards and a rate that contradicts the metadata are each rejected naming channel and row.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from liftcore.physics import sensors, twin
from liftcore.physics.params import preset
from liftcore.physics.rails import JointMisalignment, RailSet
from liftcore.physics.sensors import (
    COMMISSIONING_CHANNELS,
    SENSOR_GROUPS,
    SENSOR_SETS,
    SERVICE_CHANNELS,
    TRUTH,
    SensorNoise,
    channels_of,
    measure,
    trip_log,
)
from liftcore.trip.channels import REQUIRED_CHANNELS
from liftcore.trip.codecs import read_trip, write_trip
from liftcore.trip.triplog import TripLog, TripLogError
from liftcore.trip.validation import validate

# Table 3 of the paper ("Sets of sensors studied"), transcribed in the paper's own symbols.
PAPER_GROUPS = {
    "A": ("Fs",),  # Force 1: force in the machine support
    "B": ("Fc",),  # Force 2: cabin side cable tension
    "C": ("Ac", "Zc"),  # Cabin 1: cabin acc. and position
    "D": ("Ac",),  # Cabin 2: cabin acc.
    "E": ("Zc",),  # Cabin 3: cabin position
    "F": ("α", "ϕ"),  # Encoder: rotor acc. and position
    "G": ("iq", "id", "Vq", "Vd"),  # Machine 1: quad. and direct current and voltage
    "H": ("iq", "Vq"),  # Machine 2: quad. current and voltage
}
PAPER_SETS = {
    "y1": "A, C, F, G", "y2": "B, C, F, G", "y3": "C, F, G", "y4": "D, F, G", "y5": "E, F, G",
    "y6": "F, G", "y7": "C, G", "y8": "A, C, F, H", "y9": "B, C, F, H", "y10": "C, F, H",
    "y11": "D, F, H", "y12": "E, F, H", "y13": "F, H", "y14": "C, H", "y15": "C,F", "y16": "D,F",
    "y17": "E,F", "y18": "F",
}
# the paper's symbols -> trip-log channels (liftcore.trip schema)
SYMBOL_TO_CHANNEL = {"Fs": "f_support", "Fc": "f_rope_cabin", "Ac": "a_cabin", "Zc": "z_cabin",
                     "α": "alpha", "ϕ": "phi", "iq": "i_q", "id": "i_d", "Vq": "v_q", "Vd": "v_d"}


@pytest.fixture(scope="module")
def trip():
    """A 5.9 s bench trip with a misaligned joint (about 0.1 s once the twin is compiled)."""
    bench = preset("test-bench")
    return twin.simulate_trip(bench, 0.4, 2.1, load_kg=10.0, load_offset=(0.05, 0.0),
                              rails=RailSet.for_lift(bench, [JointMisalignment(1.25, 1.0)]))


@pytest.fixture(scope="module")
def log(trip):
    return trip_log(trip, trip_id="bench-0001", seed=11, faults=[JointMisalignment(1.25, 1.0)])


# --- Table 3 ---------------------------------------------------------------------------------------

def test_sensor_groups_are_those_of_table_3():
    expected = {g: tuple(SYMBOL_TO_CHANNEL[s] for s in symbols) for g, symbols in PAPER_GROUPS.items()}
    assert SENSOR_GROUPS == expected


def test_sensor_sets_are_those_of_table_3():
    expected = {y: tuple(g.strip() for g in groups.split(",")) for y, groups in PAPER_SETS.items()}
    assert SENSOR_SETS == expected
    assert list(SENSOR_SETS) == [f"y{k}" for k in range(1, 19)]


def test_every_table_3_channel_is_a_twin_output_and_a_log_channel(trip):
    from liftcore.trip.channels import CHANNELS
    for channels in SENSOR_GROUPS.values():
        for name in channels:
            assert name in trip.outputs and name in CHANNELS
    assert set(SERVICE_CHANNELS) | set(COMMISSIONING_CHANNELS) == set(SYMBOL_TO_CHANNEL.values())


@pytest.mark.parametrize("sensor_set,expected", [
    ("y1", ("f_support", "a_cabin", "z_cabin", "alpha", "phi", "i_q", "i_d", "v_q", "v_d")),
    ("y2", ("f_rope_cabin", "a_cabin", "z_cabin", "alpha", "phi", "i_q", "i_d", "v_q", "v_d")),
    ("y9", ("f_rope_cabin", "a_cabin", "z_cabin", "alpha", "phi", "i_q", "v_q")),
    ("y13", ("alpha", "phi", "i_q", "v_q")),
    ("y14", ("a_cabin", "z_cabin", "i_q", "v_q")),
    ("y16", ("a_cabin", "alpha", "phi")),
    ("y18", ("alpha", "phi")),
])
def test_channels_of_a_sensor_set(sensor_set, expected):
    assert channels_of(sensor_set) == expected


def test_channels_of_every_set_is_the_union_of_its_groups_without_repeats():
    for y, groups in SENSOR_SETS.items():
        channels = channels_of(y)
        assert len(set(channels)) == len(channels), y
        assert set(channels) == {c for g in groups for c in SENSOR_GROUPS[g]}, y


def test_channels_of_an_unknown_set_names_it():
    with pytest.raises(KeyError, match="unknown sensor set 'y19'; choose y1..y18"):
        channels_of("y19")


# --- noise -------------------------------------------------------------------------------------------

NOISY = ("alpha", "i_q", "i_d", "v_q", "v_d", "a_cabin", "z_cabin", "f_rope_cabin", "f_support")


def test_noise_is_reproducible_with_a_seed_and_differs_across_seeds(trip):
    noise = SensorNoise()
    a = measure(trip, NOISY, noise, seed=7)
    b = measure(trip, NOISY, noise, seed=7)
    c = measure(trip, NOISY, noise, seed=8)
    for name in NOISY:
        np.testing.assert_array_equal(a[name], b[name])
        assert not np.array_equal(a[name], c[name]), name
    # a seed is a seed, not global state: drawing in between does not change the result
    np.random.default_rng(7).normal(size=100)
    np.random.seed(123)
    np.testing.assert_array_equal(measure(trip, NOISY, noise, seed=7)["i_q"], a["i_q"])


def test_noise_has_the_configured_standard_deviation(trip):
    noise = SensorNoise(alpha=0.3, i_q=0.05, i_d=0.01, v_q=0.2, v_d=0.1, a_cabin=0.02,
                        z_cabin=1e-3, f_rope_cabin=2.0, f_support=4.0)
    readings = measure(trip, NOISY, noise, seed=2024)
    n = trip.t.size
    for name in NOISY:
        error = readings[name] - trip.outputs[name]
        std = getattr(noise, name)
        # n = 5901 samples: the sample std is within ~1 % of the true one; allow 10 %
        assert np.std(error) == pytest.approx(std, rel=0.10), name
        assert abs(np.mean(error)) < 5 * std / math.sqrt(n), name  # white, zero-mean


def test_zero_noise_gives_the_twin_outputs(trip):
    clean = SensorNoise().scaled(0.0)
    readings = measure(trip, NOISY + ("phi",), clean, seed=1)
    for name in NOISY:
        np.testing.assert_array_equal(readings[name], trip.outputs[name])
    # the encoder keeps its resolution: within one count below the true angle
    q = 2 * math.pi / clean.counts_per_rev
    d = trip.outputs["phi"] - readings["phi"]
    assert np.all((d >= 0) & (d < q))


def test_scaled_multiplies_every_noise_level_and_keeps_the_resolution():
    base = SensorNoise()
    double = base.scaled(2.0)
    for f in dataclasses.fields(SensorNoise):
        if f.name == "counts_per_rev":
            assert double.counts_per_rev == base.counts_per_rev
        else:
            assert getattr(double, f.name) == 2.0 * getattr(base, f.name), f.name
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="noise scale must be >= 0"):
            base.scaled(bad)


@pytest.mark.parametrize("counts", [2048, 8192])
def test_encoder_angle_is_quantised_to_its_counts(trip, counts):
    noise = SensorNoise(counts_per_rev=counts)
    phi = measure(trip, ("phi",), noise, seed=0)["phi"]
    q = 2 * math.pi / counts
    k = phi / q
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)  # whole counts
    d = trip.outputs["phi"] - phi
    assert np.all((d >= 0) & (d < q))  # floor: at most one count below the truth
    # starting from rest the reading steps by single counts
    assert 1 in np.diff(np.round(k))
    # the trip turns the sheave by ~34 rad: the reading spans that many counts
    assert np.ptp(k) == pytest.approx(np.ptp(trip.outputs["phi"]) / q, abs=1.0)


def test_encoder_without_quantisation_is_exact(trip):
    phi = measure(trip, ("phi",), SensorNoise(counts_per_rev=0), seed=0)["phi"]
    np.testing.assert_array_equal(phi, trip.outputs["phi"])


def test_default_noise_per_preset():
    assert sensors.default_noise("test-bench") == SensorNoise()
    mid = sensors.default_noise("mid-rise")
    assert mid.f_rope_cabin > SensorNoise().f_rope_cabin  # full-size forces, full-size instruments
    assert sensors.default_noise("unknown") == SensorNoise()


# --- trip logs ----------------------------------------------------------------------------------------

def test_synthetic_commissioning_log_is_valid_and_carries_the_truth(trip, log):
    validate(log)
    assert set(REQUIRED_CHANNELS) <= set(log.names)
    assert set(COMMISSIONING_CHANNELS) <= set(log.names)
    for column, output in TRUTH.items():
        assert column.startswith("true_")
        np.testing.assert_array_equal(log[column], trip.outputs[output])
    assert {"true_f_fric_cabin", "true_f_fric_cw", "true_f_rope_cabin", "true_f_rope_cw",
            "true_z_cabin"} <= set(log.names)
    np.testing.assert_array_equal(log["t"], trip.t)
    np.testing.assert_array_equal(log["w_ref"], trip.w_ref)
    m = log.meta
    assert (m.rate_hz, m.mode, m.load_kg, m.preset, m.source) == (1000.0, "commissioning", 10.0,
                                                                  "test-bench", "synthetic")
    assert m.extra["seed"] == 11 and m.extra["load_offset"] == [0.05, 0.0]
    assert m.extra["faults"] == [{"kind": "JointMisalignment", "height": 1.25, "offset_mm": 1.0,
                                  "rail": "cabin-right", "axis": "x", "half_width": None}]


def test_service_log_lacks_the_commissioning_channels(trip):
    service = trip_log(trip, trip_id="bench-0002", mode="service", seed=1)
    validate(service)
    assert service.meta.mode == "service"
    assert not set(COMMISSIONING_CHANNELS) & set(service.names)
    assert set(SERVICE_CHANNELS) <= set(service.names)
    # the same seed gives the same noise on the channels both modes share
    commissioning = trip_log(trip, trip_id="bench-0003", mode="commissioning", seed=1)
    for name in SERVICE_CHANNELS:
        np.testing.assert_array_equal(service[name], commissioning[name])


def test_log_without_truth_and_a_bad_mode(trip):
    bare = trip_log(trip, trip_id="bench-0004", truth=False)
    assert not [n for n in bare.names if n.startswith("true_")]
    validate(bare)
    with pytest.raises(ValueError, match="mode must be 'service' or 'commissioning', got 'debug'"):
        trip_log(trip, trip_id="bench-0005", mode="debug")


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_synthetic_log_survives_a_file_round_trip(log, tmp_path, suffix):
    path = tmp_path / f"trip{suffix}"
    write_trip(log, path)
    back = read_trip(path)
    validate(back)
    assert back == log


# --- bad input, on twin-made logs -------------------------------------------------------------------

def problems_of(bad: TripLog):
    with pytest.raises(TripLogError) as err:
        validate(bad)
    return err.value


@pytest.mark.parametrize("channel", ["alpha", "i_q", "phi", "t"])
def test_a_missing_channel_is_rejected_naming_it(log, channel):
    bad = TripLog(log.meta, {n: v for n, v in log.columns.items() if n != channel})
    err = problems_of(bad)
    assert f"missing required channel '{channel}'" in str(err)
    assert [(p.channel, p.row) for p in err.problems] == [(channel, None)]


@pytest.mark.parametrize("channel,row", [("i_q", 1234), ("true_f_fric_cabin", 4000), ("t", 17)])
def test_a_nan_is_rejected_naming_channel_and_row(log, channel, row):
    values = np.array(log[channel])
    values[row] = np.nan
    err = problems_of(log.with_columns({channel: values}))
    assert f"channel '{channel}' row {row}: value is NaN" in str(err)
    assert (channel, row) in [(p.channel, p.row) for p in err.problems]


def test_time_running_backwards_is_rejected_naming_the_row(log):
    t = np.array(log["t"])
    t[2000], t[2001] = t[2001], t[2000]
    err = problems_of(log.with_columns({"t": t}))
    assert "channel 't' row 2001: time is not strictly increasing" in str(err)


def test_a_rate_that_contradicts_the_metadata_is_rejected(log):
    # the metadata claims 500 Hz for a 1 kHz log
    err = problems_of(TripLog(log.meta.model_copy(update={"rate_hz": 500.0}), log.columns))
    assert "channel 't': sampling rate 1000.0 Hz does not match metadata rate_hz 500.0" in str(err)
    # every second row dropped: 500 Hz of data under a 1 kHz header
    halved = TripLog(log.meta, {n: v[::2] for n, v in log.columns.items()})
    err = problems_of(halved)
    assert "sampling rate 500.0 Hz does not match metadata rate_hz 1000.0" in str(err)
    assert [p.channel for p in err.problems] == ["t"]
