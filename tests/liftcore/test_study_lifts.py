"""The selection study over several drawn lifts (``liftmon study --mismatch nominal --mismatch-seeds``):
the aggregation (median, spread, majority flag), resuming per (lift, pair), and the paper's conclusions
that hold on the median of three lifts of a small study. (Which conclusions change with the seeds on the
full study is measured in the README, not asserted here: the aggregate of a few pairs is not the full
study's.)"""

import json

import numpy as np
import pytest

from liftcore.cli.study import parse_seeds as _seeds
from liftcore.physics.mismatch import Mismatch
from liftcore.study import selection

MODELS = ["x1", "x5", "x5np"]
SENSORS = ["y1", "y2", "y5", "y6", "y16", "y18"]
SEEDS = [1, 2, 3]
NOMINAL = selection.StudyCondition("test-bench", mismatch=Mismatch(1.0))


def run(out, seeds, calls=None):
    return selection.run_study(NOMINAL, out, models=MODELS, sensors=SENSORS, n_trips=3, jobs=2, seeds=seeds,
                               progress=(lambda d, n, note: calls.append((d, n))) if calls is not None else None)


@pytest.fixture(scope="module")
def lifts(tmp_path_factory):
    out = tmp_path_factory.mktemp("lifts")
    calls = []
    return out, run(out, SEEDS, calls), calls


def pair(results, model, sensors):
    return next(r for r in results["pairs"] if r["model"] == model and r["sensors"] == sensors)


def fric(results, model, sensors):
    return pair(results, model, sensors)["rmse"]["f_fric_c"]


def test_one_record_per_pair_from_the_median_with_every_lift_kept(lifts):
    out, results, calls = lifts
    on_disk = json.loads((out / "results.json").read_text())
    assert len(on_disk["pairs"]) == len(MODELS) * len(SENSORS)
    assert calls[-1] == (len(SEEDS) * len(MODELS) * len(SENSORS),) * 2  # progress counts (lift, pair) units
    for r in on_disk["pairs"]:
        assert {"model", "sensors", "pbh_cond", "rmse", "covariance_growth", "epsilon", "verdict"} <= set(r)
        if r["verdict"] == "excluded":
            continue
        assert [x["seed"] for x in r["lifts"]] == SEEDS
        for u, v in r["rmse"].items():
            per = [x["rmse"][u] for x in r["lifts"]]
            assert v == pytest.approx(float(np.median(per)))
            assert r["rmse_spread"][u] == {"min": min(per), "max": max(per), "lifts": per}
        assert r["pbh_cond"] == pytest.approx(float(np.median([x["pbh_cond"] for x in r["lifts"]])))
        # flagged on a majority of lifts, by the kind most of them flag
        votes = [x["verdict"] for x in r["lifts"]]
        assert r["verdict_votes"] == {v: votes.count(v) for v in r["verdict_votes"]}
        assert (r["verdict"] == "observable") == (votes.count("observable") >= 2)
        if votes.count("not observable (covariance)") >= 2:
            assert r["verdict"] == "not observable (covariance)"
    # the three lifts are different lifts: the same pair gives different errors
    assert len(set(pair(results, "x1", "y1")["rmse_spread"]["f_fric_c"]["lifts"])) == 3
    cond = on_disk["condition"]
    assert cond["mismatch"]["seeds"] == SEEDS and "median of 3 lifts" in cond["label"]
    assert [c["mismatch"]["seed"] for c in cond["lifts"]] == SEEDS
    assert [x["seed"] for x in on_disk["lifts"]] == SEEDS
    assert all([f["id"] for f in x["findings"]] == [1, 2, 3, 4, 5] for x in on_disk["lifts"])


def test_majority_rule_on_hand_made_lifts():
    def rec(verdict, rmse):
        return {"model": "m", "groups": "g", "sensors": "s", "sensor_groups": "F", "n_states": 3,
                "verdict": verdict, "rmse": {"f_fric_c": rmse}, "rmse_relative": {"f_fric_c": rmse / 10},
                "covariance_growth": {"f_fric_c": 1.0}, "covariance_information": {"f_fric_c": 0.1},
                "pbh_cond": rmse * 100, "epsilon": 1.0, "nis_mean": 1.0, "pbh_observable": True,
                "pbh_detectable": verdict != "not detectable (PBH)", "pbh_weakest_states": ["v"],
                "pbh_weakest_eigenvalue": [0, 0], "trip_bias": {"f_fric_c": [rmse]},
                "trip_rmse": {"f_fric_c": [rmse]},
                "covariance_flagged": ["f_fric_c"] if verdict == "not observable (covariance)" else []}

    cov, pbh, ok = "not observable (covariance)", "not detectable (PBH)", "observable"

    def agg(*vs):
        return selection.aggregate_records([(k, [rec(v, r)]) for k, (v, r) in enumerate(vs)])[0]

    assert agg((cov, 1.0), (ok, 2.0), (ok, 9.0))["verdict"] == ok
    assert agg((cov, 1.0), (cov, 2.0), (ok, 9.0))["verdict"] == cov
    assert agg((pbh, 1.0), (pbh, 2.0), (cov, 9.0))["verdict"] == pbh
    assert agg((pbh, 1.0), (cov, 2.0), (ok, 9.0))["verdict"] == cov  # flagged on 2 of 3, a tie of kinds
    a = agg((ok, 1.0), (ok, 2.0), (ok, 9.0))
    assert a["rmse"]["f_fric_c"] == 2.0 and a["rmse_spread"]["f_fric_c"]["max"] == 9.0


def test_support_force_sets_look_observable_yet_are_inaccurate_on_the_median_lift(lifts):
    _, results, _ = lifts
    a, b, drive = pair(results, "x1", "y1"), pair(results, "x1", "y2"), pair(results, "x1", "y6")
    assert a["verdict"] == "observable" and a["pbh_detectable"] and b["verdict"] == "observable"
    assert a["rmse"]["f_fric_c"] > 3 * b["rmse"]["f_fric_c"]
    assert a["rmse_relative"]["f_fric_c"] > 0.3 and b["rmse_relative"]["f_fric_c"] < 0.1
    # not only the median: A is worse than B by > 3x on every lift
    for la, lb in zip(a["lifts"], b["lifts"]):
        assert la["rmse"]["f_fric_c"] > 3 * lb["rmse"]["f_fric_c"]
    assert drive["verdict"] == "not observable (covariance)"
    assert results["findings"][0]["reproduced"] == "yes"


@pytest.mark.parametrize("model", ["x5", "x5np"])
def test_cabin_position_with_the_encoder_worsens_the_estimate_on_every_lift(lifts, model):
    _, results, _ = lifts
    assert fric(results, model, "y5") > 3 * fric(results, model, "y6")
    for w, wo in zip(pair(results, model, "y5")["lifts"], pair(results, model, "y6")["lifts"]):
        assert w["rmse"]["f_fric_c"] > wo["rmse"]["f_fric_c"]


@pytest.mark.parametrize("sensors", ["y16", "y18"])
def test_sets_without_currents_and_voltages_are_flagged_by_pbh_not_covariance(lifts, sensors):
    _, results, _ = lifts
    r = pair(results, "x5np", sensors)
    assert r["verdict"] == "not detectable (PBH)"
    assert r["covariance_growth"]["f_fric_c"] < selection.GROWTH_LIMIT
    assert pair(results, "x5np", "y6")["verdict"] == "observable"


def test_pulley_states_do_not_worsen_the_median_lift(lifts):
    _, results, _ = lifts
    assert fric(results, "x5", "y6") <= fric(results, "x5np", "y6") * (1 + selection.EQUAL_TOLERANCE)
    assert results["findings"][3]["reproduced"] != "yes"
    top = results["recommendation"][0]
    assert top["sensors"] == "y6" and selection.pair_cost(top["sensors"]) == 0  # drive signals only


def test_resumes_per_lift_and_pair_and_more_seeds_reuse_the_lifts_done(lifts):
    out, results, _ = lifts
    stamp = {p: p.stat().st_mtime_ns for p in (out / "lifts").rglob("*.json")}
    assert len(stamp) == len(SEEDS) * len(MODELS) * len(SENSORS)
    calls = []
    again = run(out, SEEDS, calls)
    assert calls == [(len(stamp), len(stamp))]  # all found done, nothing submitted
    assert again["pairs"] == results["pairs"]
    # a subset of the lifts: nothing computed, the median of two
    calls = []
    two = run(out, [1, 3], calls)
    assert calls == [(2 * len(MODELS) * len(SENSORS),) * 2]
    r = pair(two, "x1", "y1")
    assert r["rmse"]["f_fric_c"] == pytest.approx(np.mean([x["rmse"]["f_fric_c"] for x in r["lifts"]]))
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    with pytest.raises(ValueError, match="another configuration"):
        selection.run_study(NOMINAL, out, models=MODELS, sensors=SENSORS, n_trips=4, jobs=1, seeds=SEEDS)
    with pytest.raises(ValueError, match="needs a model mismatch|need a model mismatch"):
        selection.run_study("test-bench", out / "exact", models=MODELS, sensors=SENSORS, n_trips=3, seeds=SEEDS)
    run(out, SEEDS)  # leave the three-lift results in place for the report test


def test_report_shows_the_median_and_each_lifts_spread(lifts):
    out, results, _ = lifts
    html = (out / "report.html").read_text()
    assert "median over the lifts" in html and "Per-lift spread" in html
    assert "PBH worst condition number" in html and "RMSE of the estimated unknown input" in html
    # each heatmap cell: the median, the lifts' min-max under it, the lifts' votes in its title
    r = pair(results, "x1", "y1")
    lo, hi = min(x["rmse_relative"]["f_fric_c"] for x in r["lifts"]), max(x["rmse_relative"]["f_fric_c"] for x in r["lifts"])
    assert f"{r['rmse_relative']['f_fric_c']:.2g}<br><small>{lo:.2g}-{hi:.2g}</small>" in html
    assert "(lifts: 3 observable)" in html
    assert all(f"<th>lift {k}</th>" in html for k in SEEDS)
    assert "<script" not in html and "http" not in html.replace("http-equiv", "")
    table = selection.compare_studies([results])
    assert "median of 3 lifts" in table["conditions"][0]


def test_seed_lists_on_the_command_line():
    import argparse

    assert _seeds("3") == [1, 2, 3] and _seeds("1,2,5") == [1, 2, 5] and _seeds("4-6") == [4, 5, 6]
    for bad in ("1,1", "x", "0"):
        with pytest.raises(argparse.ArgumentTypeError):
            _seeds(bad)
