"""The pair recommended for continuous monitoring: cheapest sensors first, then accuracy, then
fewer states."""

from __future__ import annotations

import math
from typing import Sequence

from liftcore.physics.sensors import SENSOR_SETS
from liftcore.study.records import PairRecord, Recommendation, Verdict

#: Sensor cost for continuous monitoring: the drive's own signals are free, cabin sensors cost,
#: the support load cell more, the rope-tension cell is not an option in service (it may clash
#: with the sheave and is expensive): the paper's reasons in section 4.2.
SENSOR_COST = {"F": 0, "G": 0, "H": 0, "C": 2, "D": 1, "E": 1, "A": 3, "B": math.inf}


def pair_cost(sensor_set: str) -> float:
    return sum(SENSOR_COST[g] for g in SENSOR_SETS[sensor_set])


def recommend(records: Sequence[PairRecord], tolerance: float = 0.05) -> list[Recommendation]:
    """Pairs for continuous monitoring, best first, each with its reasons.

    Candidates: observable, no rope-tension sensor. Order: sensor cost; then cabin-friction RMSE,
    with pairs within ``tolerance`` of each other taken as equal and the smaller model (fewer
    states, the paper's argument for dropping the pulley states) preferred among them.
    """
    cands = [r for r in records if r.verdict is Verdict.OBSERVABLE and math.isfinite(pair_cost(r.sensors))
             and "f_fric_c" in r.rmse]
    if not cands:
        return []
    best_cost = min(pair_cost(r.sensors) for r in cands)
    ranked = sorted(cands, key=lambda r: (pair_cost(r.sensors), r.rmse["f_fric_c"]))
    out, i = [], 0
    while i < len(ranked):  # group near-equal RMSE at equal cost, then prefer fewer states
        j = i + 1
        while (j < len(ranked) and pair_cost(ranked[j].sensors) == pair_cost(ranked[i].sensors)
               and ranked[j].rmse["f_fric_c"] <= ranked[i].rmse["f_fric_c"] * (1 + tolerance)):
            j += 1
        out += sorted(ranked[i:j], key=lambda r: (r.n_states, r.rmse["f_fric_c"]))
        i = j
    result = []
    for rank, r in enumerate(out, 1):
        cost = pair_cost(r.sensors)
        reasons = [f"sensor cost {cost:g} ({'drive signals only' if cost == 0 else 'extra sensors'})",
                   f"cabin-friction RMSE {r.rmse['f_fric_c']:.3g} N ({100 * r.rmse_relative['f_fric_c']:.1f} % of its RMS)",
                   f"{r.n_states} states", f"PBH worst condition {r.pbh_cond:.3g}"]
        if cost == best_cost and rank == 1:
            reasons.append("cheapest sensors, and the most accurate (or as accurate with fewer states) among them")
        result.append(Recommendation(rank, r.model, r.groups, r.sensors, reasons))
    return result
