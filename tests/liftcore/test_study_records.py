"""The study's typed records and their JSON edge: a pair file or results.json record reads back into the
same record and writes out the same JSON; the verdicts are the strings results.json has always held."""

import json

import pytest

from liftcore.study.findings import bias_share, paper_findings
from liftcore.study.records import PairRecord, Reproduced, Verdict


def record(verdict="observable", rmse=2.0, **extra):
    return {"model": "x5np", "groups": "abefg", "sensors": "y6", "sensor_groups": "FGH", "n_states": 12,
            "verdict": verdict, "rmse": {"f_fric_c": rmse, "f_fric_cw": 1.0},
            "rmse_relative": {"f_fric_c": rmse / 20, "f_fric_cw": 0.1},
            "covariance_growth": {"f_fric_c": 1.1}, "covariance_information": {"f_fric_c": 0.01},
            "pbh_cond": 1e6, "epsilon": 1.0, "trip_bias": {"f_fric_c": [1.0, -1.0, 1.0, -1.0]}, **extra}


def test_json_round_trip_is_exact_and_absent_optional_fields_stay_absent():
    d = record()
    r = PairRecord.from_dict(json.loads(json.dumps(d)))
    assert r.verdict is Verdict.OBSERVABLE and r.verdict == "observable"
    assert r.to_dict() == d
    excluded = {"model": "x13", "groups": "abc", "sensors": "y6", "sensor_groups": "FGH", "n_states": 9,
                "verdict": "excluded", "reason": "no machine equations", "pbh_cond": None, "epsilon": None,
                "rmse": {}, "rmse_relative": {}, "covariance_growth": {}, "covariance_information": {}}
    assert PairRecord.from_dict(excluded).to_dict() == excluded and PairRecord.from_dict(excluded).excluded


def test_bad_records_name_what_is_wrong():
    with pytest.raises(ValueError, match="lacks .*verdict"):
        PairRecord.from_dict({k: v for k, v in record().items() if k != "verdict"})
    with pytest.raises(ValueError, match="'maybe' is not a valid Verdict"):
        PairRecord.from_dict(record(verdict="maybe"))
    # a field of another version is left out (study-compare reads results.json of older runs)
    assert "pbh_rank" not in PairRecord.from_dict(record(pbh_rank=3)).to_dict()


def test_bias_share_of_a_pure_per_trip_bias_is_one():
    assert bias_share(PairRecord.from_dict(record(rmse=1.0))) == pytest.approx(1.0)
    assert bias_share(PairRecord.from_dict(record(rmse=2.0))) == pytest.approx(0.5)


def test_findings_whose_pairs_did_not_run_say_so():
    found = paper_findings([PairRecord.from_dict(record())], "a label")
    assert [f.id for f in found] == [1, 2, 3, 4, 5]
    assert all(f.condition == "a label" for f in found)
    assert [f.reproduced for f in found[:4]] == [Reproduced.NOT_RUN] * 4
    assert json.loads(json.dumps([f.to_dict() for f in found]))[0]["reproduced"] == "not run"
