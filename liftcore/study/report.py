"""Self-contained HTML reports of the selection study (no scripts, no external assets), rendered from
the Jinja2 templates in ``templates/`` with autoescape: every value from results.json is escaped.

This module prepares what the templates show (colours, number formats, the heatmaps' cells); the
markup is in the templates.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Callable

import jinja2

from liftcore.estimation.family import CATALOGUE
from liftcore.physics.sensors import SENSOR_SETS


@lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.PackageLoader("liftcore.study", "templates"),
                              autoescape=True, trim_blocks=True, lstrip_blocks=True,
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=False)


def _color(value: float | None, lo: float, hi: float, reverse: bool = False) -> str:
    """A green (good) to red (bad) colour on a log scale between lo and hi."""
    if value is None or not math.isfinite(value) or value <= 0:
        return "#ffffff" if value is None else "#7f0000"
    x = (math.log10(value) - math.log10(lo)) / max(math.log10(hi) - math.log10(lo), 1e-12)
    x = min(1.0, max(0.0, 1.0 - x if reverse else x))
    r, g = int(255 * min(1.0, 2 * x)), int(255 * min(1.0, 2 * (1 - x)))
    return f"#{r:02x}{g:02x}60"


def _relative(d: dict) -> bool:
    return "nominal" in d or d["target"].endswith("gain")


def _tol(d: dict) -> str:
    return format(100 * d["tolerance"], ".3g") + " %" if _relative(d) else format(d["tolerance"], ".3g")


def _dev(d: dict) -> str:
    return format(100 * d["deviation"], "+.3g") + " %" if _relative(d) else format(d["deviation"], "+.3g")


def _g(x: float | None) -> str:
    return "" if x is None else (f"{x:.2g}" if math.isfinite(x) else "inf")


def _judged_unknown(r: dict) -> str | None:
    """The unknown input a heatmap shows: cabin friction where estimated, else the machine torque."""
    return "f_fric_c" if "f_fric_c" in r["rmse"] else ("tau" if "tau" in r["rmse"] else None)


def _heatmap(title: str, results: dict, value: Callable[[dict], float | None], lo: float, hi: float,
             note: str = "", spread: Callable[[dict], tuple] | None = None) -> dict:
    """``spread(record) -> (min, max)`` over the lifts of an aggregated study, shown under the median."""
    pairs = {(r["model"], r["sensors"]): r for r in results["pairs"]}
    sensors = [s for s in SENSOR_SETS if s in results["sensors"]]
    rows = []
    for m in (m for m in CATALOGUE if m in results["models"]):
        cells = []
        for s in sensors:
            r = pairs.get((m, s))
            if r is None or r["verdict"] == "excluded":
                cells.append({"excluded": True, "reason": r["reason"] if r else ""})
                continue
            v = value(r)
            tip, shown = r["verdict"], None
            if spread is not None and r.get("lifts"):
                lo_v, hi_v = spread(r)
                tip += " (lifts: " + ", ".join(f"{n} {k}" for k, n in r["verdict_votes"].items() if n) + ")"
                if lo_v is not None:
                    shown = f"{_g(lo_v)}-{_g(hi_v)}"
            cells.append({"excluded": False, "background": _color(v, lo, hi), "tip": tip, "text": _g(v),
                          "mark": "" if r["verdict"] == "observable" else " *", "spread": shown})
        rows.append({"model": m, "description": CATALOGUE[m], "cells": cells})
    return {"title": title, "note": note, "rows": rows,
            "sensors": [(s, "+".join(SENSOR_SETS[s])) for s in sensors]}


def study_report(results: dict) -> str:
    """The report of one study from its results (results.json's content)."""
    def rmse(r):
        u = _judged_unknown(r)
        return r["rmse_relative"].get(u) if u else None

    def rmse_spread(r):
        u = _judged_unknown(r)
        if u is None or not r.get("lifts"):
            return None, None
        vals = [x["rmse_relative"][u] for x in r["lifts"]]
        return min(vals), max(vals)

    def pbh_spread(r):
        vals = [x["pbh_cond"] for x in r.get("lifts") or []]
        return (min(vals), max(vals)) if vals else (None, None)

    def info(r):
        vals = list(r["covariance_information"].values())
        return max(vals) if vals else None

    cond = results.get("condition") or {"label": results["preset"], "mismatch": {"draws": []}}
    draws = cond["mismatch"].get("draws") or []
    lifts = cond.get("lifts") or []
    heatmaps = [
        _heatmap("PBH worst condition number (Figure 6, left)", results, lambda r: r["pbh_cond"], 1e2, 1e14,
                 "Along the training trajectory, states and outputs scaled by their magnitudes.", pbh_spread),
        _heatmap("RMSE of the estimated unknown input, relative to its RMS (Figure 6, right)", results, rmse,
                 1e-3, 1.0, "Cabin friction where it is estimated, else the machine torque; RMS over all trips "
                 "while moving.", rmse_spread),
        _heatmap("Covariance: smallest variance of the augmented state over its initial variance", results, info,
                 1e-6, 1.0, "Near 1: the sensors never informed the unknown input (the view the paper left out "
                 "for space)."),
    ]
    return _environment().get_template("study_report.html.j2").render(
        preset=results["preset"], condition_label=cond["label"], seconds=results["seconds"],
        trips=[str(t) for t in results["trips"]], recommendation=results["recommendation"][:8],
        draws=[{**d, "tolerance": _tol(d), "deviation": _dev(d)} for d in draws],
        lift_seeds=[c["mismatch"]["seed"] for c in lifts],
        lift_draws=[{"group": d["group"], "target": d["target"], "tolerance": _tol(d),
                     "deviations": [_dev(c["mismatch"]["draws"][i]) for c in lifts]}
                    for i, d in enumerate(lifts[0]["mismatch"]["draws"])] if lifts and not draws else [],
        heatmaps=heatmaps, findings=results.get("findings") or [], notes=results.get("notes", []),
        per_lift=results.get("lifts") or [])


def comparison_report(comparison: dict) -> str:
    """The paper's findings across study conditions (:func:`liftcore.study.findings.compare_studies`),
    one column per condition."""
    return _environment().get_template("comparison_report.html.j2").render(
        conditions=comparison["conditions"], findings=comparison["findings"])
