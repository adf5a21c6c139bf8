"""The selection study on a subset of pairs: the paper's conclusions that our twin reproduces,
resumability, and the report. (The full study is `liftmon study`; see the issue notes for where our
twin disagrees with the paper and why.)"""

import json

import pytest

from liftcore import selection

MODELS = ["x1", "x5", "x5np", "x13"]
SENSORS = ["y1", "y2", "y3", "y4", "y5", "y6", "y16", "y17", "y18"]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    calls = []
    results = selection.run_study("test-bench", out, models=MODELS, sensors=SENSORS, n_trips=3, jobs=2,
                                  progress=lambda d, n, note: calls.append((d, n)))
    return out, results, calls


def pair(results, model, sensors):
    return next(r for r in results["pairs"] if r["model"] == model and r["sensors"] == sensors)


def test_results_json_has_one_record_per_pair(study):
    out, results, calls = study
    on_disk = json.loads((out / "results.json").read_text())
    assert len(on_disk["pairs"]) == len(MODELS) * len(SENSORS)
    for r in on_disk["pairs"]:
        assert {"model", "sensors", "pbh_cond", "rmse", "covariance_growth", "epsilon", "verdict"} <= set(r)
    assert calls[-1] == (len(MODELS) * len(SENSORS),) * 2
    # excluded by the rule: a model without machine equations is not offered machine sensors
    assert pair(results, "x13", "y6")["verdict"] == "excluded"


def test_joint_estimation_of_both_frictions_needs_the_rope_tension(study):
    _, results, _ = study
    with_tension = pair(results, "x1", "y2")
    assert with_tension["verdict"] == "observable"
    assert max(with_tension["rmse_relative"].values()) < 0.05
    drive_only = pair(results, "x1", "y6")
    assert drive_only["verdict"] == "not observable (covariance)"
    assert drive_only["rmse"]["f_fric_c"] > 5 * with_tension["rmse"]["f_fric_c"]


@pytest.mark.parametrize("model", ["x5", "x5np"])
@pytest.mark.parametrize("with_zc,without_zc", [("y3", "y4"), ("y5", "y6"), ("y17", "y18")])
def test_adding_cabin_position_to_the_encoder_worsens_the_estimate(study, model, with_zc, without_zc):
    _, results, _ = study
    assert pair(results, model, with_zc)["rmse"]["f_fric_c"] > 3 * pair(results, model, without_zc)["rmse"]["f_fric_c"]


@pytest.mark.parametrize("sensors", ["y16", "y18"])
def test_sets_without_currents_and_voltages_are_flagged(study, sensors):
    _, results, _ = study
    # our twin flags them by PBH (the friction is unobservable at s = 0: in steady motion the speed
    # loop's integrator hides it from an encoder), not by covariance growth as the paper does
    assert pair(results, "x5np", sensors)["verdict"] != "observable"
    assert pair(results, "x5np", "y6")["verdict"] == "observable"


def test_resumes_without_recomputing(study):
    out, results, _ = study
    stamp = {p.name: p.stat().st_mtime_ns for p in (out / "pairs").iterdir()}
    calls = []
    again = selection.run_study("test-bench", out, models=MODELS, sensors=SENSORS, n_trips=3, jobs=2,
                                progress=lambda d, n, note: calls.append(d))
    assert calls == [len(stamp)]  # everything found done, nothing submitted
    assert {p.name: p.stat().st_mtime_ns for p in (out / "pairs").iterdir()} == stamp
    assert again["pairs"] == results["pairs"]
    with pytest.raises(ValueError, match="another configuration"):
        selection.run_study("test-bench", out, models=MODELS, sensors=SENSORS, n_trips=4, jobs=1)


def test_report_is_self_contained_with_both_heatmaps(study):
    out, _, _ = study
    html = (out / "report.html").read_text()
    assert "PBH worst condition number" in html and "RMSE of the estimated unknown input" in html
    assert "<script" not in html and "http" not in html.replace("http-equiv", "")
    # the paper's conclusions, checked against this run, are stated in the report
    assert "findings against this study" in html and "Adding the cabin position Z_c" in html
