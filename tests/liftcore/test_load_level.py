"""The load level of a trip whose load is not known exactly (liftcore.analysis, step 4): a load
error shifts the estimated friction by dL (g + a) and nothing else tells it from a uniform friction
change in one trip, so it is taken out; a joint's local deviation is kept."""

from __future__ import annotations

import numpy as np
import pytest

from liftcore.analysis import analyse_trip, load_level, load_uncertain
from liftcore.monitoring import binning
from liftcore.physics import sensors, twin
from liftcore.physics.params import G, preset
from liftcore.physics.rails import JointMisalignment
from liftcore.trip.triplog import LOAD_SOURCE_DEVICE, LOAD_SOURCE_KEY, LOAD_TOLERANCE_KEY

LOAD, ERROR = 60.0, 4.0  # kg: the device reads 4 kg too much (about 40 N against 25 N of friction)


def _trip(load_kg, faults=()):
    p = preset("test-bench")
    res = twin.simulate_trip(p, p.motion.lowest, p.motion.highest, load_kg=load_kg, rate_hz=500.0, faults=faults)
    return sensors.trip_log(res, trip_id="t", seed=3, faults=tuple(faults))


def _reported(log, load_kg, device=True):
    extra = {**log.meta.extra, **({LOAD_SOURCE_KEY: LOAD_SOURCE_DEVICE, LOAD_TOLERANCE_KEY: 5.0}
                                  if device else {})}
    return type(log)(log.meta.model_copy(update={"load_kg": load_kg, "extra": extra}), dict(log.columns))


@pytest.fixture(scope="module")
def config():
    p = preset("test-bench")
    return {"preset": "test-bench", "estimator": {"model": "x5np", "sensors": "y6", "cw_friction": "twin"},
            "bin_edges": binning.height_bins(p.motion.lowest, p.motion.highest, 0.05).tolist()}


def test_load_level_is_a_robust_fit_of_the_sensitivity():
    rng = np.random.default_rng(1)
    s = 9.81 + np.r_[np.linspace(0, 1, 5), np.zeros(30), -np.linspace(1, 0, 5)]
    d = 3.0 * s + rng.normal(0, 0.5, s.size)  # a load error of 3 kg and the bins' scatter
    assert load_level(d, s) == pytest.approx(3.0, abs=0.03)
    d[18:21] += 30.0  # a joint: three bins 30 N off do not move the level
    assert load_level(d, s) == pytest.approx(3.0, abs=0.03)
    d[0] = np.nan  # bins not travelled are left out
    assert load_level(d, s) == pytest.approx(3.0, abs=0.03)
    assert load_level(np.full(s.size, np.nan), s) == 0.0


def test_a_wide_excursion_on_a_structured_profile_does_not_move_the_level():
    # a real lift's normal profile has structure of a few N (its joints, its segments' friction),
    # and a bench joint's response spans a third of the travel: bounded (Huber) weights alone let
    # those bins pull the level by a fifth of the peak; the biweight gives them none
    rng = np.random.default_rng(2)
    n = 40
    s = 9.81 + np.r_[np.linspace(0, 1, 5), np.zeros(n - 10), -np.linspace(1, 0, 5)]
    structure = 2.0 * np.sin(np.arange(n) * 1.3) + rng.normal(0, 0.3, n)
    d = 3.0 * s + structure
    healthy = load_level(d, s)
    x = np.arange(n)
    d[12:26] += 27.0 * np.exp(-0.5 * ((x[12:26] - 19) / 3.0) ** 2)  # 14 bins, peak 27 N
    # Huber alone: 5.0 N (18 % of the peak); the biweight keeps the flanks under 3 spreads only
    assert abs(load_level(d, s) - healthy) * 9.81 < 1.0  # N: under 4 % of the peak


def test_only_an_uncertain_load_is_taken_out(config):
    log = _trip(LOAD)
    assert not load_uncertain(_reported(log, LOAD, device=False))
    assert load_uncertain(_reported(log, LOAD)) and load_uncertain(_reported(log, None, device=False))
    known = analyse_trip(_reported(log, LOAD, device=False), config)
    assert "load_level" not in known.meta
    with pytest.raises(ValueError, match="load_level must be one of"):
        analyse_trip(log, {**config, "load_level": "sometimes"})


def test_a_load_error_leaves_the_deviation_and_a_joint_stays(config):
    log = _trip(LOAD)
    known = analyse_trip(_reported(log, LOAD, device=False), config).directions["up"].deviation
    kept = analyse_trip(_reported(log, LOAD + ERROR), {**config, "load_level": "keep"}).directions["up"].deviation
    ok = np.isfinite(known)
    # the error as it was: dL g at cruise, the whole profile shifted
    assert np.median(kept[ok] - known[ok]) == pytest.approx(ERROR * G, rel=0.05)
    out = analyse_trip(_reported(log, LOAD + ERROR), config)
    level = out.meta["load_level"]["up"]["kg"]
    base = analyse_trip(_reported(log, LOAD), config)
    assert level - base.meta["load_level"]["up"]["kg"] == pytest.approx(ERROR, rel=0.02)
    # taken out: the same deviation as with the right load, to a fraction of a newton
    diff = out.directions["up"].deviation - base.directions["up"].deviation
    assert np.sqrt(np.nanmean(diff ** 2)) < 0.1
    # a 1 mm joint keeps its local deviation (its mean over the travel is what goes with the level)
    joint = preset("test-bench").cabin_rails.joints[1]
    bad = _trip(LOAD, (JointMisalignment(joint, 1.0, "cabin-right"),))
    with_joint = analyse_trip(_reported(bad, LOAD + ERROR), config).directions["up"]
    shape_known = (analyse_trip(_reported(bad, LOAD, device=False), config).directions["up"].deviation - known)
    shape_out = with_joint.deviation - base.directions["up"].deviation
    peak = int(np.nanargmax(np.abs(shape_known)))
    assert abs(shape_known[peak]) > 10.0
    assert shape_out[peak] == pytest.approx(shape_known[peak], rel=0.1)
