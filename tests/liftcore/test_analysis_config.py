"""The typed analysis configuration (issue 22): frozen, checked when built, read back from its JSON
form (and from the dict the service used to build), and completed by a calibrated twin."""

import dataclasses
import pickle

import pytest

from liftcore.analysis_config import (
    AnalysisConfig,
    AnalysisConfigError,
    EstimatorChoice,
    SizingGate,
    TwinFMUConfig,
    as_config,
)
from liftcore.calibration.twin_file import Twin

EDGES = (0.3, 0.8, 1.3, 1.8)


def test_frozen_and_checked_when_built():
    config = AnalysisConfig("test-bench", EDGES)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.preset = "mid-rise"  # type: ignore[misc]  # the point: it is frozen
    with pytest.raises(AnalysisConfigError, match="bin_edges must be at least two increasing"):
        AnalysisConfig("test-bench", (0.3, 0.3, 1.0))
    with pytest.raises(AnalysisConfigError, match="load_level must be one of auto, project, keep, not 'always'"):
        config.replace(load_level="always")
    with pytest.raises(AnalysisConfigError, match="threshold_n must be > 0"):
        config.replace(threshold_n=0.0)


def test_json_form_round_trips_and_crosses_processes():
    config = AnalysisConfig("mid-rise", EDGES, overrides={"motor": {"resistance": 0.6}},
                            estimator=EstimatorChoice("x9", "y6", "estimated"), load_level="keep", threshold_n=7.5,
                            mu={"cabin-left": (0.1, 0.12)}, channel_gains={"v_q": 1.01},
                            twin_fmu=TwinFMUConfig("/x/twin.fmu", version=3, sha256="ab" * 32),
                            sizing_gate=SizingGate(2.0, 2.0, {"up": {"edges": list(EDGES), "centre": [None, 1.0, 2.0],
                                                                     "spread": [None, 0.5, 0.6]}}),
                            installation_id=4, twin_version=2, twin_version_id=9)
    assert AnalysisConfig.from_dict(config.to_dict()) == config
    assert pickle.loads(pickle.dumps(config)) == config  # the request to the analysis child is pickled
    assert config.twin_fmu is not None and config.twin_fmu.label() == "fmu v3 abababababab"


def test_reads_the_older_dict_form_and_names_what_is_wrong():
    old = {"preset": "test-bench", "bin_edges": list(EDGES), "alarms": {"threshold_n": 5.0},
           "estimator": {"model": "x5np", "sensors": "y6", "cw_friction": "twin", "load_level": "project"}}
    config = as_config(old)
    assert config.threshold_n == 5.0 and config.load_level == "project" and config.estimator == EstimatorChoice()
    assert as_config(config) is config
    with pytest.raises(AnalysisConfigError, match="has no 'bin_edges'"):
        AnalysisConfig.from_dict({"preset": "test-bench"})
    with pytest.raises(AnalysisConfigError, match="estimator must be a mapping, not str"):
        AnalysisConfig.from_dict({**old, "estimator": "x5np"})
    with pytest.raises(AnalysisConfigError, match="cannot be read"):
        AnalysisConfig.from_dict({**old, "overrides": {"motor": {"resistance": "high"}}})
    with pytest.raises(AnalysisConfigError, match="cannot be read: 'min_change_n'"):
        AnalysisConfig.from_dict({**old, "sizing_gate": {"z": 2.0}})
    with pytest.raises(AnalysisConfigError, match="sizing_gate.z must be > 0"):
        AnalysisConfig.from_dict({**old, "sizing_gate": {"z": 0.0, "min_change_n": 1.0}})
    with pytest.raises(AnalysisConfigError, match=r"sizing_gate.baselines\['up'\] has no spread"):
        AnalysisConfig.from_dict({**old, "sizing_gate": {"z": 2.0, "min_change_n": 1.0,
                                                         "baselines": {"up": {"edges": [0, 1], "centre": [0.0]}}}})


def test_a_calibrated_twin_sets_its_own_keys_and_nothing_else():
    twin = Twin("test-bench", {"motor": {"resistance": 0.6}}, {"cabin-left": (0.11, 0.12)},
                channel_gains={"v_q": 0.99})
    base = AnalysisConfig("mid-rise", EDGES, load_level="keep", threshold_n=6.0, installation_id=1)
    config = twin.configure(base)
    assert (config.preset, dict(config.overrides), dict(config.mu), dict(config.channel_gains)) == (
        "test-bench", {"motor": {"resistance": 0.6}}, {"cabin-left": (0.11, 0.12)}, {"v_q": 0.99})
    assert (config.load_level, config.threshold_n, config.installation_id, config.bin_edges) == ("keep", 6.0, 1, EDGES)
    assert twin.analysis_config(EDGES, load_level="keep") == config.replace(threshold_n=10.0, installation_id=None)
