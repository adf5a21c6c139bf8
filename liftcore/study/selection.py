"""The model-sensor selection study (the paper's section 4.2, Figure 6), on our own twin: one name
for the study's public pieces, which live in

- :mod:`~liftcore.study.condition`: what the synthetic trips come from (:class:`StudyCondition`:
  the exact model, or a real lift drawn around it within documented tolerances,
  :mod:`liftcore.physics.mismatch`, on the preset's machine frame or a stiff one) and the trips;
- :mod:`~liftcore.study.evaluate`: one (model, sensor set) pair: tuning, PBH, RMSE, covariance
  indicators, verdict (:func:`evaluate_pair`);
- :mod:`~liftcore.study.aggregate`: the same pairs on several drawn lifts, per pair the median;
- :mod:`~liftcore.study.recommend`: the pair for continuous monitoring;
- :mod:`~liftcore.study.findings`: the paper's five conclusions judged against the study's own
  figures, one unit each (:func:`paper_findings`), and across conditions (:func:`compare_studies`);
- :mod:`~liftcore.study.run`: running and resuming a study (:func:`run_study`);
- :mod:`~liftcore.study.records`: the typed records (pair, verdict, finding, recommendation);
- :mod:`~liftcore.study.report`: the HTML reports.
"""

from liftcore.study.aggregate import aggregate, aggregate_label, aggregate_records, lift_conditions
from liftcore.study.condition import RATE_HZ, StudyCondition, StudyTrip, as_condition, default_trips
from liftcore.study.evaluate import GROWTH_LIMIT, INFORMATION_LIMIT, evaluate_pair
from liftcore.study.findings import (
    D_PAIRS,
    D_SETS,
    EQUAL_TOLERANCE,
    LARGE_ERROR_RATIO,
    LARGE_ERROR_RELATIVE,
    PAPER_FINDINGS,
    ZC_PAIRS,
    compare_studies,
    key_figure,
    paper_findings,
)
from liftcore.study.findings import bias_share as _bias_share_of_record
from liftcore.study.recommend import SENSOR_COST, pair_cost, recommend
from liftcore.study.records import Finding, PairRecord, Recommendation, Reproduced, Verdict
from liftcore.study.run import run_study


def _bias_share(r: "PairRecord | dict", u: str = "f_fric_c") -> float:
    """:func:`liftcore.study.findings.bias_share` of a record or of its JSON form."""
    return _bias_share_of_record(r if isinstance(r, PairRecord) else PairRecord.from_dict(r), u)


__all__ = [
    "D_PAIRS", "D_SETS", "EQUAL_TOLERANCE", "GROWTH_LIMIT", "INFORMATION_LIMIT", "LARGE_ERROR_RATIO",
    "LARGE_ERROR_RELATIVE", "PAPER_FINDINGS", "RATE_HZ", "SENSOR_COST", "ZC_PAIRS", "Finding", "PairRecord",
    "Recommendation", "Reproduced", "StudyCondition", "StudyTrip", "Verdict", "aggregate", "aggregate_label",
    "aggregate_records", "as_condition", "compare_studies", "default_trips", "evaluate_pair", "key_figure",
    "lift_conditions", "pair_cost", "paper_findings", "recommend", "run_study",
]
