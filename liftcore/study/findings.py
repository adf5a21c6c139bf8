"""The paper's section 4.2 conclusions judged against a study's own figures, one unit per finding,
and the table of the findings across study conditions."""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np

from liftcore.estimation.family import CATALOGUE
from liftcore.physics.params import preset_names
from liftcore.study.condition import StudyCondition, as_condition
from liftcore.study.evaluate import GROWTH_LIMIT, INFORMATION_LIMIT
from liftcore.study.recommend import recommend
from liftcore.study.records import Finding, PairRecord, Reproduced, Verdict

YES, PARTLY, NO, NOT_RUN = Reproduced.YES, Reproduced.PARTLY, Reproduced.NO, Reproduced.NOT_RUN

#: The paper's section 4.2 conclusions, in the order of the issue.
PAPER_FINDINGS = {
    1: "Joint estimation of cabin and counterweight friction (x1-x4) is accurate only with the rope "
       "tension (B); the support-force sets (A) look observable by PBH yet give large errors.",
    2: "Adding the cabin position Z_c to the encoder phi (y3, y5, y10, y12, y15, y17) gives larger "
       "errors than the same sets without Z_c.",
    3: "The sets without motor currents and voltages (y16, y18) are not observable: the augmented "
       "state's covariance keeps growing.",
    4: "The pulley-vibration states (group d) slightly worsen the estimate.",
    5: "The recommendation for continuous monitoring without a tension sensor is groups a,b,e,f,g "
       "(x5 without the pulley states, x5np) with y6.",
}
#: Criteria (ratios of cabin-friction RMSE) used to call a finding reproduced.
LARGE_ERROR_RATIO = 3.0  # "large error": at least this many times the error with the rope tension
LARGE_ERROR_RELATIVE = 0.10  # ... and at least this fraction of the friction's RMS
EQUAL_TOLERANCE = 0.05  # RMSEs within 5 % are "equal" (as in the recommendation)

#: (with Z_c, without Z_c): the same set but for the cabin position.
ZC_PAIRS = (("y3", "y4"), ("y5", "y6"), ("y10", "y11"), ("y12", "y13"), ("y15", "y16"), ("y17", "y18"))
#: (with the pulley-vibration states, without): models that differ only by group d.
D_PAIRS = (("x5", "x5np"), ("x6", "x7"), ("x2", "x3"), ("x12", "x13"))
#: sensor sets without Z_c on which group d is compared (Z_c sets are dominated by finding 2)
D_SETS = ("y4", "y6", "y11", "y13", "y16", "y18")


def bias_share(r: PairRecord, u: str = "f_fric_c") -> float:
    """RMS over trips of the mean error, over the RMSE: near 1 the error is a per-trip bias (a model
    error that the direction or load sets), near 0 it is noise or fast transients."""
    if r.bias_share is not None:  # an aggregated record: the median over its lifts
        return r.bias_share.get(u, math.nan)
    b = [x for x in (r.trip_bias or {}).get(u, []) if math.isfinite(x)]
    return float(np.sqrt(np.mean(np.square(b))) / r.rmse[u]) if b and r.rmse[u] > 0 else math.nan


class Pairs:
    """A study's records looked up by (model, sensor set); excluded pairs read as absent."""

    def __init__(self, records: Sequence[PairRecord], label: str):
        self.records = list(records)
        self.label = label
        self._by = {(r.model, r.sensors): r for r in records}

    def get(self, model: str, sensors: str) -> PairRecord | None:
        r = self._by.get((model, sensors))
        return None if r is None or r.excluded else r

    def fric(self, model: str, sensors: str, u: str = "f_fric_c") -> float | None:
        r = self.get(model, sensors)
        return None if r is None else r.rmse.get(u)

    def finding(self, i: int, reproduced: Reproduced, figures: dict, statement: str) -> Finding:
        return Finding(i, PAPER_FINDINGS[i], reproduced, self.label, figures, f"({i}) {statement}")


def joint_estimation(pairs: Pairs) -> Finding:
    """1. Joint estimation of both frictions needs the rope tension (B); the support force (A) looks
    observable but is inaccurate."""
    rows: list[dict[str, Any]] = []
    for m in ("x1", "x2", "x3", "x4"):
        for a, b, d in (("y1", "y2", "y6"), ("y8", "y9", "y13")):
            ra, rb, rd = pairs.get(m, a), pairs.get(m, b), pairs.get(m, d)
            if ra is None or rb is None or rd is None:
                continue
            u = "f_fric_c"  # judged on the cabin friction, the monitored quantity; cw recorded too
            rows.append({
                "model": m, "A": a, "B": b, "drive": d,
                "rmse_A": ra.rmse[u], "rmse_B": rb.rmse[u], "rmse_drive": rd.rmse[u],
                "relative_A": ra.rmse_relative[u], "relative_B": rb.rmse_relative[u],
                "rmse_cw_A": ra.rmse["f_fric_cw"], "rmse_cw_B": rb.rmse["f_fric_cw"],
                "rmse_cw_drive": rd.rmse["f_fric_cw"],
                "verdict_A": ra.verdict.value, "verdict_B": rb.verdict.value, "verdict_drive": rd.verdict.value,
                "pbh_cond_A": ra.pbh_cond, "pbh_detectable_A": ra.pbh_detectable,
                "bias_share_A": bias_share(ra), "nis_A": ra.nis_mean, "nis_B": rb.nis_mean})
    if not rows:
        return pairs.finding(1, NOT_RUN, {}, "Joint estimation: the x1-x4 pairs with y1/y2/y6 were not run.")
    # the drive-only sets must fail everywhere; the A-versus-B claim is judged where the rope
    # tension does make joint estimation accurate (x2-x4 fail with every set of group C: their
    # Z_c reading with phi, finding 2, spoils both)
    drive_bad = all(x["verdict_drive"] != Verdict.OBSERVABLE or x["rmse_drive"] > LARGE_ERROR_RATIO * x["rmse_B"]
                    for x in rows)
    works = [x for x in rows if x["relative_B"] < LARGE_ERROR_RELATIVE]
    a_bad = [x for x in works if x["rmse_A"] > LARGE_ERROR_RATIO * x["rmse_B"]
             and x["relative_A"] > LARGE_ERROR_RELATIVE]
    a_pbh = sum(1 for x in works if x["pbh_detectable_A"])
    rep = (YES if drive_bad and works and len(a_bad) == len(works) else
           PARTLY if drive_bad and works else NO)
    x = works[0] if works else rows[0]
    return pairs.finding(1, rep, {"rows": rows, "b_accurate": len(works), "a_inaccurate": len(a_bad),
                                  "a_pbh_detectable": a_pbh},
        f"Joint estimation of both frictions, {x['model']}, cabin (counterweight) friction RMSE: rope "
        f"tension ({x['B']}) {x['rmse_B']:.3g} N ({x['rmse_cw_B']:.3g} N), {100 * x['relative_B']:.1f} % of "
        f"the cabin friction's RMS, {x['verdict_B']}; support force ({x['A']}) {x['rmse_A']:.3g} N "
        f"({x['rmse_cw_A']:.3g} N), {100 * x['relative_A']:.1f} %, {x['verdict_A']}, PBH condition "
        f"{x['pbh_cond_A']:.3g}, NIS/channel {x['nis_A']:.3g}, {100 * x['bias_share_A']:.0f} % of its "
        f"error a per-trip bias; drive only ({x['drive']}) {x['rmse_drive']:.3g} N ({x['rmse_cw_drive']:.3g} N), "
        f"{x['verdict_drive']}. "
        f"Drive-only sets {'fail in every' if drive_bad else 'do not fail in every'} one of {len(rows)} "
        f"comparisons (x1-x4); the rope tension makes joint estimation accurate (< "
        f"{100 * LARGE_ERROR_RELATIVE:g} % of the RMS) in {len(works)}; there the support-force sets are "
        f"inaccurate (> {LARGE_ERROR_RATIO:g}x the rope-tension error and > {100 * LARGE_ERROR_RELATIVE:g} % "
        f"of the RMS) in {len(a_bad)} of {len(works)}, while PBH calls {a_pbh} of them detectable. "
        f"Reproduced: {rep}.")


def cabin_position(pairs: Pairs) -> Finding:
    """2. Adding the cabin position Z_c to the encoder worsens the estimate."""
    rows: list[dict[str, Any]] = []
    for m in CATALOGUE:
        for w, wo in ZC_PAIRS:
            x, y = pairs.fric(m, w), pairs.fric(m, wo)
            if None not in (x, y):
                rows.append({"model": m, "with": w, "without": wo, "rmse_with": x, "rmse_without": y})
    if not rows:
        return pairs.finding(2, NOT_RUN, {}, "Z_c with phi: no (with, without) set pairs were run.")
    worse = sum(1 for x in rows if x["rmse_with"] > x["rmse_without"] * (1 + EQUAL_TOLERANCE))
    ratio = float(np.median([x["rmse_with"] / x["rmse_without"] for x in rows]))
    rep = YES if worse == len(rows) else PARTLY if worse > len(rows) / 2 else NO
    shown = [x for x in rows if x["model"] in ("x5np", "x5")] or rows
    return pairs.finding(2, rep, {"rows": rows, "worse": worse, "median_ratio": ratio},
        f"Adding the cabin position Z_c to the encoder: worse in {worse} of {len(rows)} set pairs over "
        f"all models (median ratio {ratio:.3g}); e.g. " + ", ".join(
            f"{x['model']} {x['with']} {x['rmse_with']:.3g} N vs {x['without']} {x['rmse_without']:.3g} N"
            for x in shown[:6]) + f". Reproduced: {rep}.")


def without_drive_signals(pairs: Pairs) -> Finding:
    """3. The sets without currents and voltages (y16, y18) are flagged by covariance growth."""
    rows: list[dict[str, Any]] = []
    for m in ("x5np", "x5"):
        ref = pairs.get(m, "y6")
        for st in ("y16", "y18"):
            r = pairs.get(m, st)
            if r is None:
                continue
            rows.append({"model": m, "sensors": st, "verdict": r.verdict.value, "rmse": r.rmse["f_fric_c"],
                         "rmse_y6": ref.rmse["f_fric_c"] if ref else None,
                         "growth": r.covariance_growth.get("f_fric_c"),
                         "information": r.covariance_information.get("f_fric_c"),
                         "pbh_detectable": r.pbh_detectable,
                         "pbh_weakest_states": r.pbh_weakest_states,
                         "pbh_weakest_eigenvalue": r.pbh_weakest_eigenvalue,
                         "pbh_undetectable": r.pbh_undetectable or [],
                         "epsilon": r.epsilon, "nis": r.nis_mean})
    if not rows:
        return pairs.finding(3, NOT_RUN, {}, "y16/y18: the x5np/x5 pairs were not run.")
    by_cov = sum(1 for x in rows if x["verdict"] == Verdict.NOT_OBSERVABLE_COVARIANCE)
    flagged = sum(1 for x in rows if x["verdict"] != Verdict.OBSERVABLE)
    rep = YES if by_cov == len(rows) else PARTLY if flagged == len(rows) else NO
    return pairs.finding(3, rep, {"rows": rows, "flagged_by_covariance": by_cov, "flagged": flagged},
        "Sets without currents and voltages: " + "; ".join(
            f"{x['model']}+{x['sensors']} {x['verdict']}, RMSE {x['rmse']:.3g} N"
            + (f" (y6 {x['rmse_y6']:.3g} N)" if x['rmse_y6'] is not None else "")
            + f", covariance growth {x['growth']:.3g} (limit {GROWTH_LIMIT:g}), information "
              f"{x['information']:.3g} (limit {INFORMATION_LIMIT:g})"
            + (", PBH: undetectable mode of " + " and ".join(
                f"{'/'.join(u['states'])} at s={u['eigenvalue'][0]:.2g}" for u in x["pbh_undetectable"])
               if x["pbh_undetectable"] else "")
            for x in rows)
        + f". Flagged by covariance in {by_cov} of {len(rows)}, flagged at all in {flagged}. Reproduced: {rep}.")


def pulley_states(pairs: Pairs) -> Finding:
    """4. The pulley-vibration states (group d) slightly worsen the estimate."""
    rows: list[dict[str, Any]] = []
    for wd, wod in D_PAIRS:
        for st in D_SETS:
            x, y = pairs.fric(wd, st), pairs.fric(wod, st)
            if None not in (x, y):
                rows.append({"with": wd, "without": wod, "sensors": st, "rmse_with": x, "rmse_without": y})
    if not rows:
        return pairs.finding(4, NOT_RUN, {}, "Pulley states: no model pairs differing by group d were run.")
    worse = sum(1 for x in rows if x["rmse_with"] > x["rmse_without"] * (1 + EQUAL_TOLERANCE))
    better = sum(1 for x in rows if x["rmse_with"] < x["rmse_without"] * (1 - EQUAL_TOLERANCE))
    primary = next((x for x in rows if (x["with"], x["sensors"]) == ("x5", "y6")), rows[0])
    ratio = primary["rmse_with"] / primary["rmse_without"]
    rep = (YES if ratio > 1 + EQUAL_TOLERANCE and worse > len(rows) / 2 else
           PARTLY if ratio >= 1 - EQUAL_TOLERANCE and better <= len(rows) / 2 else NO)
    return pairs.finding(4, rep, {"rows": rows, "worse": worse, "better": better, "equal": len(rows) - worse - better,
                                  "primary_ratio": ratio},
        f"Pulley-vibration states: {primary['with']}+{primary['sensors']} {primary['rmse_with']:.3g} N vs "
        f"{primary['without']}+{primary['sensors']} {primary['rmse_without']:.3g} N (ratio {ratio:.3g}); over "
        f"{len(rows)} model pairs differing only by group d, with d worse in {worse}, better in {better}, "
        f"equal (within {100 * EQUAL_TOLERANCE:g} %) in {len(rows) - worse - better}. Reproduced: {rep}.")


def recommendation(pairs: Pairs) -> Finding:
    """5. The recommendation: groups a,b,e,f,g (x5np) with y6."""
    rec = recommend(pairs.records)
    if not rec:
        return pairs.finding(5, NOT_RUN, {}, "Recommendation: no observable candidate pairs were run.")
    top = rec[0]
    paper = next((x for x in rec if x.groups == "abefg" and x.sensors == "y6"), None)
    top_r, paper_r = pairs.fric(top.model, top.sensors), (pairs.fric(paper.model, "y6") if paper else None)
    assert top_r is not None  # a candidate has its cabin-friction RMSE (recommend() checks), as has the paper's
    rep = (YES if (top.groups, top.sensors) == ("abefg", "y6") else
           PARTLY if paper is not None and paper_r is not None and paper_r <= top_r * (1 + EQUAL_TOLERANCE)
           else NO)
    return pairs.finding(5, rep, {"top": [x.to_dict() for x in rec[:4]],
                                  "paper_choice_rank": paper.rank if paper else None,
                                  "top_rmse": top_r, "paper_choice_rmse": paper_r},
        f"Recommendation: first {top.model} ({top.groups}) + {top.sensors} at {top_r:.3g} N; the "
        f"paper's a,b,e,f,g + y6 is " + (f"rank {paper.rank} at {paper_r:.3g} N" if paper else "not a candidate")
        + f". Reproduced: {rep}.")


#: One judge per finding of PAPER_FINDINGS, in its order.
JUDGES: dict[int, Callable[[Pairs], Finding]] = {
    1: joint_estimation, 2: cabin_position, 3: without_drive_signals, 4: pulley_states, 5: recommendation}


def condition_label(condition: StudyCondition | str | None) -> str:
    """A StudyCondition's label; a preset name's exact condition; a label (from a results.json) as is."""
    if condition is None:
        return "unknown"
    if isinstance(condition, str) and condition not in preset_names():
        return condition
    return as_condition(condition).label


def paper_findings(records: Sequence[PairRecord], condition: StudyCondition | str | None = None) -> list[Finding]:
    """The paper's section 4.2 conclusions checked against this study, each with its figures.

    ``condition``: a StudyCondition, a preset name, or a condition's label from a results.json.
    ``reproduced`` is ``not run`` for a finding whose pairs were not in the study.
    """
    pairs = Pairs(records, condition_label(condition))
    return [JUDGES[i](pairs) for i in PAPER_FINDINGS]


def key_figure(f: Finding) -> str:
    """One line of a finding's figures, for the table across conditions."""
    fig = f.figures
    if f.reproduced is NOT_RUN:
        return ""
    if f.id == 1:
        x = fig["rows"][0]
        return (f"{x['model']}: A {x['rmse_A']:.3g} N, B {x['rmse_B']:.3g} N, drive {x['rmse_drive']:.3g} N; "
                f"A inaccurate in {fig['a_inaccurate']} of {fig.get('b_accurate', len(fig['rows']))} where B works")
    if f.id == 2:
        return f"worse in {fig['worse']}/{len(fig['rows'])}, median ratio {fig['median_ratio']:.3g}"
    if f.id == 3:
        return "; ".join(f"{x['model']}+{x['sensors']}: {x['verdict']}, growth {x['growth']:.3g}, "
                         f"{x['rmse']:.3g} N" for x in fig["rows"] if x["model"] == "x5np") or "; ".join(
            f"{x['model']}+{x['sensors']}: {x['verdict']}" for x in fig["rows"])
    if f.id == 4:
        p = next((x for x in fig["rows"] if (x["with"], x["sensors"]) == ("x5", "y6")), fig["rows"][0])
        return (f"{p['with']}+{p['sensors']} {p['rmse_with']:.3g} N vs {p['without']} {p['rmse_without']:.3g} N; "
                f"d worse {fig['worse']}, better {fig['better']}, equal {fig['equal']}")
    if f.id == 5:
        t = fig["top"][0]
        return (f"top {t['model']}+{t['sensors']} {fig['top_rmse']:.3g} N; abefg+y6 rank "
                f"{fig['paper_choice_rank']} {fig['paper_choice_rmse']:.3g} N" if fig["paper_choice_rmse"] is not None
                else f"top {t['model']}+{t['sensors']} {fig['top_rmse']:.3g} N; abefg+y6 not a candidate")
    return ""


def compare_studies(studies: Sequence[dict]) -> dict:
    """The paper's findings across study conditions: for each finding and condition, whether it is
    reproduced and its key figures. The findings are re-derived from each study's pairs (its
    ``results.json``), so studies run with older code are judged by the same criteria."""
    conditions = [s.get("condition", {}).get("label", s["preset"]) for s in studies]
    derived = [paper_findings([PairRecord.from_dict(r) for r in s["pairs"]], label)
               for s, label in zip(studies, conditions)]
    table = []
    for i in PAPER_FINDINGS:
        cells = []
        for found in derived:
            f = next((x for x in found if x.id == i), None)
            cells.append({"reproduced": f.reproduced.value if f else NOT_RUN.value,
                          "figures": key_figure(f) if f else ""})
        table.append({"id": i, "paper": PAPER_FINDINGS[i], "conditions": cells})
    return {"conditions": conditions, "findings": table,
            "seconds": [s.get("seconds") for s in studies],
            "recommendation": [s["recommendation"][:3] for s in studies]}
