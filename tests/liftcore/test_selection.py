"""The selection study on a subset of pairs: the paper's conclusions that our twin reproduces,
under which condition (exact model, or the real lift differing from its model by the nominal
tolerances of liftcore.physics.mismatch), resumability, and the report. (The full study is `liftmon study`;
see the issue notes for where our twin disagrees with the paper and why.)"""

import json

import pytest

from liftcore.physics.mismatch import Mismatch
from liftcore.study import selection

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


# --- model mismatch: the real lift differs from its model ------------------------------------------

MISMATCH_MODELS = ["x1", "x5", "x5np"]
MISMATCH_SENSORS = ["y1", "y2", "y6", "y16", "y18"]


@pytest.fixture(scope="module")
def mismatched(tmp_path_factory):
    cond = selection.StudyCondition("test-bench", mismatch=Mismatch(1.0, seed=1))
    out = tmp_path_factory.mktemp("mismatch")
    return out, selection.run_study(cond, out, models=MISMATCH_MODELS, sensors=MISMATCH_SENSORS,
                                    n_trips=3, jobs=2)


@pytest.fixture(scope="module")
def ablated(tmp_path_factory):
    """Only the controller, rope and machine-support tolerances (same seed, same draws)."""
    cond = selection.StudyCondition("test-bench", mismatch=Mismatch(1.0, seed=1,
                                                                    groups=("rope", "support", "controller")))
    out = tmp_path_factory.mktemp("ablated")
    return selection.run_study(cond, out, models=["x1", "x5np"], sensors=MISMATCH_SENSORS, n_trips=3, jobs=2)


def test_the_condition_is_recorded_and_resuming_under_another_is_refused(mismatched):
    out, results = mismatched
    on_disk = json.loads((out / "results.json").read_text())
    cond = on_disk["condition"]
    assert cond["mismatch"]["scale"] == 1.0 and cond["mismatch"]["seed"] == 1 and cond["frame"] == "as-built"
    assert {d["target"] for d in cond["mismatch"]["draws"]} >= {"rope.axial_stiffness", "sensor:f_support.gain"}
    assert [f["id"] for f in on_disk["findings"]] == [1, 2, 3, 4, 5]
    assert all(f["condition"] == cond["label"] for f in on_disk["findings"])
    html = (out / "report.html").read_text()
    assert "nominal tolerances, seed 1" in html and "rope.axial_stiffness" in html
    with pytest.raises(ValueError, match="another configuration"):
        selection.run_study(selection.StudyCondition("test-bench", mismatch=Mismatch(1.0, seed=2)), out,
                            models=MISMATCH_MODELS, sensors=MISMATCH_SENSORS, n_trips=3, jobs=1)


def test_support_force_joint_estimation_fails_only_when_the_lift_differs_from_its_model(study, mismatched, ablated):
    _, exact, _ = study
    _, real = mismatched
    # exact model: the support force (A) separates the two frictions nearly as well as the rope tension (B)
    assert pair(exact, "x1", "y1")["rmse"]["f_fric_c"] < 2 * pair(exact, "x1", "y2")["rmse"]["f_fric_c"]
    # a real lift: A is inaccurate while PBH still calls it observable (the paper's finding), B stays accurate
    a, b = pair(real, "x1", "y1"), pair(real, "x1", "y2")
    assert a["verdict"] == "observable" and b["verdict"] == "observable"
    assert a["rmse"]["f_fric_c"] > 3 * b["rmse"]["f_fric_c"]
    assert a["rmse_relative"]["f_fric_c"] > 0.3 and b["rmse_relative"]["f_fric_c"] < 0.1
    # the error is a bias the model error sets, not noise
    assert selection._bias_share(a) > 0.5
    assert real["findings"][0]["reproduced"] == "yes"
    # rope and machine-support tolerances alone are enough: F_s ~ 1 kN carries the weights and rope forces
    assert pair(ablated, "x1", "y1")["rmse"]["f_fric_c"] > 3 * pair(ablated, "x1", "y2")["rmse"]["f_fric_c"]


def test_encoder_only_sets_rely_on_the_controller_model_yet_their_covariance_does_not_grow(study, ablated):
    _, exact, _ = study
    for s in ("y16", "y18"):
        r = pair(ablated, "x5np", s)
        # the estimate comes through the speed PI's integrator: a 5-10 % gain error degrades it ...
        assert r["rmse"]["f_fric_c"] > 1.8 * pair(exact, "x5np", s)["rmse"]["f_fric_c"]
        # ... but the EKF's covariance does not see model error: flagged by PBH, not by growth
        assert r["verdict"] == "not detectable (PBH)"
        assert r["covariance_growth"]["f_fric_c"] < selection.GROWTH_LIMIT
    # with the measured currents and voltages the controller's gains do not matter
    assert pair(ablated, "x5np", "y6")["rmse"]["f_fric_c"] < 1.1 * pair(exact, "x5np", "y6")["rmse"]["f_fric_c"]


def test_pulley_states_help_an_exact_model_and_stop_mattering_for_a_real_lift(study, mismatched):
    _, exact, _ = study
    _, real = mismatched
    assert pair(exact, "x5", "y6")["rmse"]["f_fric_c"] < 0.8 * pair(exact, "x5np", "y6")["rmse"]["f_fric_c"]
    assert exact["recommendation"][0]["groups"] == "abdefg"
    x5, x5np = pair(real, "x5", "y6")["rmse"]["f_fric_c"], pair(real, "x5np", "y6")["rmse"]["f_fric_c"]
    assert abs(x5 - x5np) < selection.EQUAL_TOLERANCE * x5np
    # equal accuracy, fewer states: the paper's recommendation, a,b,e,f,g with y6
    top = real["recommendation"][0]
    assert (top["groups"], top["sensors"]) == ("abefg", "y6")
    assert real["findings"][4]["reproduced"] == "yes"


def test_comparison_tabulates_each_finding_per_condition(study, mismatched):
    from liftcore.study.report import comparison_report

    _, exact, _ = study
    _, real = mismatched
    table = selection.compare_studies([exact, real])
    assert len(table["conditions"]) == 2 and "mismatch: none" in table["conditions"][0]
    first = table["findings"][0]["conditions"]
    assert [c["reproduced"] for c in first] == ["partly", "yes"]  # A is accurate only for an exact model
    html = comparison_report(table)
    assert "<script" not in html and html.count("<tr>") == 1 + len(selection.PAPER_FINDINGS)
