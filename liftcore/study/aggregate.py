"""The same study run on several drawn lifts, aggregated per pair: the median of every figure, the
spread over the lifts, a pair flagged when flagged on a majority of them."""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from liftcore.study.condition import StudyCondition
from liftcore.study.findings import bias_share
from liftcore.study.records import PairRecord, Verdict


def lift_conditions(condition: StudyCondition, seeds: Sequence[int]) -> list[StudyCondition]:
    """One condition per drawn lift: ``condition`` with its mismatch drawn from each seed."""
    if not condition.mismatch.active:
        raise ValueError("several lifts need a model mismatch (--mismatch nominal or a scale > 0): "
                         "with the exact model every lift is the same")
    seeds = [int(k) for k in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"mismatch seeds must be distinct and at least one, got {seeds}")
    return [StudyCondition(condition.preset, condition.frame, dataclasses.replace(condition.mismatch, seed=k))
            for k in seeds]


def aggregate_label(condition: StudyCondition, seeds: Sequence[int]) -> str:
    name = condition.mismatch.label.rsplit(", seed", 1)[0]
    return (f"{condition.preset}, {condition.frame} machine frame, mismatch: {name}, median of {len(seeds)} "
            f"lifts (seeds {', '.join(str(k) for k in seeds)})")


def _majority(flags: Sequence[bool | None]) -> bool:
    return sum(bool(f) for f in flags) > len(flags) / 2


def _median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float)))


def majority_verdict(verdicts: Sequence[Verdict]) -> tuple[Verdict, dict[str, int]]:
    """``not observable (covariance)`` if the covariance flags a majority, else ``not detectable
    (PBH)`` if PBH does, else (flagged on a majority, by either) the more frequent of the two."""
    n = len(verdicts)
    votes = {v.value: sum(1 for x in verdicts if x is v)
             for v in (Verdict.OBSERVABLE, Verdict.NOT_OBSERVABLE_COVARIANCE, Verdict.NOT_DETECTABLE_PBH)}
    cov, pbh = votes[Verdict.NOT_OBSERVABLE_COVARIANCE.value], votes[Verdict.NOT_DETECTABLE_PBH.value]
    if cov > n / 2:
        verdict = Verdict.NOT_OBSERVABLE_COVARIANCE
    elif pbh > n / 2:
        verdict = Verdict.NOT_DETECTABLE_PBH
    elif n - votes[Verdict.OBSERVABLE.value] > n / 2:
        verdict = Verdict.NOT_OBSERVABLE_COVARIANCE if cov >= pbh else Verdict.NOT_DETECTABLE_PBH
    else:
        verdict = Verdict.OBSERVABLE
    return verdict, votes


def aggregate_pair(seeds: Sequence[int], recs: Sequence[PairRecord]) -> PairRecord:
    """One pair's records on several lifts (in ``seeds`` order) as one record; see :func:`aggregate`."""
    first, n = recs[0], len(recs)
    if any((r.model, r.sensors) != (first.model, first.sensors) for r in recs):
        raise ValueError("the lifts' studies do not hold the same pairs in the same order")
    if first.excluded:
        return dataclasses.replace(first)
    per_input: dict[str, Any] = {key: {u: _median([getattr(r, key)[u] for r in recs]) for u in getattr(first, key)}
                                 for key in ("rmse", "rmse_relative", "covariance_growth", "covariance_information")}
    # the first lift did not exclude the pair, so every lift evaluated it: each record has these figures
    weakest_states, trip_bias, trip_rmse, flagged = [], [], [], []
    for r in recs:
        assert (r.pbh_weakest_states is not None and r.trip_bias is not None and r.trip_rmse is not None
                and r.covariance_flagged is not None)
        weakest_states.append(r.pbh_weakest_states)
        trip_bias.append(r.trip_bias)
        trip_rmse.append(r.trip_rmse)
        flagged.append(r.covariance_flagged)
    weakest = [tuple(w) for w in weakest_states]
    most_weak = max(set(weakest), key=weakest.count)
    undet: dict[tuple, dict] = {}
    for r in recs:
        for mode in r.pbh_undetectable or []:
            undet.setdefault(tuple(mode["states"]), {**mode, "lifts": 0})["lifts"] += 1
    verdict, votes = majority_verdict([r.verdict for r in recs])
    return PairRecord(
        model=first.model, groups=first.groups, sensors=first.sensors, sensor_groups=first.sensor_groups,
        n_states=first.n_states, channels=first.channels, input_channels=first.input_channels,
        **per_input,
        rmse_spread={u: {"min": float(min(r.rmse[u] for r in recs)), "max": float(max(r.rmse[u] for r in recs)),
                         "lifts": [float(r.rmse[u]) for r in recs]} for u in first.rmse},
        pbh_cond=_median([r.pbh_cond for r in recs]), epsilon=_median([r.epsilon for r in recs]),
        nis_mean=_median([r.nis_mean for r in recs]),
        pbh_observable=_majority([r.pbh_observable for r in recs]),
        pbh_detectable=not _majority([not r.pbh_detectable for r in recs]),
        pbh_weakest_states=list(most_weak),
        pbh_weakest_eigenvalue=next(r.pbh_weakest_eigenvalue for r, w in zip(recs, weakest) if w == most_weak),
        pbh_undetectable=[m for m in undet.values() if m["lifts"] > n / 2],
        trip_bias={u: [x for b in trip_bias for x in b[u]] for u in trip_bias[0]},
        trip_rmse={u: [x for e in trip_rmse for x in e[u]] for u in trip_rmse[0]},
        bias_share={u: _median([bias_share(r, u) for r in recs]) for u in trip_bias[0]},
        covariance_flagged=[u for u in first.rmse if _majority([u in f for f in flagged])],
        verdict=verdict, verdict_votes=votes,
        lifts=[{"seed": k, "verdict": r.verdict.value, "rmse": r.rmse, "rmse_relative": r.rmse_relative,
                "pbh_cond": r.pbh_cond, "epsilon": r.epsilon, "covariance_growth": r.covariance_growth,
                "covariance_information": r.covariance_information, "nis_mean": r.nis_mean}
               for k, r in zip(seeds, recs)],
        seconds=float(sum(r.seconds or 0.0 for r in recs)))


def aggregate(lifts: Sequence[tuple[int, Sequence[PairRecord]]]) -> list[PairRecord]:
    """One record per pair from the same pairs run on several drawn lifts (``(seed, records)``).

    Figures (RMSE, relative RMSE, PBH condition, covariance indicators, epsilon, NIS) are the median
    over the lifts, with ``rmse_spread`` (min, max and every lift's value) per unknown input. A pair is
    flagged when it is flagged on a majority of the lifts (:func:`majority_verdict`).
    ``trip_bias``/``trip_rmse`` hold every trip of every lift; ``lifts`` keeps each lift's own figures
    and verdict.
    """
    seeds = [k for k, _ in lifts]
    return [aggregate_pair(seeds, [rs[i] for _, rs in lifts]) for i in range(len(lifts[0][1]))]


def aggregate_records(lifts: Sequence[tuple[int, Sequence[dict]]]) -> list[dict]:
    """:func:`aggregate` on records in their JSON form (pair files, results.json)."""
    return [r.to_dict() for r in aggregate([(k, [PairRecord.from_dict(r) for r in rs]) for k, rs in lifts])]
