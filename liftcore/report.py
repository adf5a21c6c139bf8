"""Self-contained HTML report of the selection study (no scripts, no external assets)."""

from __future__ import annotations

import html
import math

from .models import CATALOGUE
from .sensors import SENSOR_SETS


def _color(value: float | None, lo: float, hi: float, reverse: bool = False) -> str:
    """A green (good) to red (bad) colour on a log scale between lo and hi."""
    if value is None or not math.isfinite(value) or value <= 0:
        return "#ffffff" if value is None else "#7f0000"
    x = (math.log10(value) - math.log10(lo)) / max(math.log10(hi) - math.log10(lo), 1e-12)
    x = min(1.0, max(0.0, 1.0 - x if reverse else x))
    r, g = int(255 * min(1.0, 2 * x)), int(255 * min(1.0, 2 * (1 - x)))
    return f"#{r:02x}{g:02x}60"


def _heatmap(title: str, results: dict, value, fmt, lo: float, hi: float, note: str = "") -> str:
    pairs = {(r["model"], r["sensors"]): r for r in results["pairs"]}
    models = [m for m in CATALOGUE if m in results["models"]]
    sensors = [s for s in SENSOR_SETS if s in results["sensors"]]
    head = "".join(f"<th title='{'+'.join(SENSOR_SETS[s])}'>{s}</th>" for s in sensors)
    body = []
    for m in models:
        cells = []
        for s in sensors:
            r = pairs.get((m, s))
            if r is None or r["verdict"] == "excluded":
                cells.append(f"<td class='ex' title='{html.escape(r['reason']) if r else ''}'></td>")
                continue
            v = value(r)
            mark = "" if r["verdict"] == "observable" else " *"
            cells.append(f"<td style='background:{_color(v, lo, hi)}' title='{html.escape(r['verdict'])}'>"
                         f"{fmt(v)}{mark}</td>")
        body.append(f"<tr><th>{m}<br><small>{CATALOGUE[m]}</small></th>{''.join(cells)}</tr>")
    return (f"<h2>{html.escape(title)}</h2><p>{note}</p><table><tr><th></th>{head}</tr>"
            + "".join(body) + "</table>")


def study_report(results: dict) -> str:
    def rmse(r):
        u = "f_fric_c" if "f_fric_c" in r["rmse"] else ("tau" if "tau" in r["rmse"] else None)
        return r["rmse_relative"].get(u) if u else None

    def info(r):
        vals = list(r["covariance_information"].values())
        return max(vals) if vals else None

    def g(x):
        return "" if x is None else (f"{x:.2g}" if math.isfinite(x) else "inf")

    recs = "".join(
        f"<li><b>{html.escape(x['model'])} ({x['groups']}) with {x['sensors']}</b>: "
        f"{html.escape('; '.join(x['reasons']))}</li>" for x in results["recommendation"][:8])
    trips = "".join(f"<li>{html.escape(str(t))}</li>" for t in results["trips"])
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in results.get("notes", []))
    return f"""<!doctype html><html><head><meta charset='utf-8'><title>liftmon model-sensor study</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:3px 5px;text-align:center;min-width:38px}} td.ex{{background:#fff}}
small{{color:#555;font-weight:normal}}</style></head><body>
<h1>Model-sensor selection study ({html.escape(results['preset'])})</h1>
<p>Every applicable pair of estimation model (rows, with its groups of Table 2) and sensor set (columns,
Table 3), tuned by the automatic Q procedure, run on {len(results['trips'])} synthetic trips of the twin.
Blank cells: excluded by the rule that a sensor of a phenomenon the model neglects is not offered.
A * marks a pair judged not observable (PBH rank or covariance). Study time {results['seconds']:.0f} s.</p>
<h2>Recommendation for continuous monitoring (no rope-tension sensor)</h2><ol>{recs}</ol>
{_heatmap('PBH worst condition number (Figure 6, left)', results, lambda r: r['pbh_cond'], g, 1e2, 1e14,
          'Along the training trajectory, states and outputs scaled by their magnitudes.')}
{_heatmap('RMSE of the estimated unknown input, relative to its RMS (Figure 6, right)', results, rmse, g, 1e-3, 1.0,
          'Cabin friction where it is estimated, else the machine torque; RMS over all trips while moving.')}
{_heatmap('Covariance: smallest variance of the augmented state over its initial variance', results, info, g, 1e-6, 1.0,
          'Near 1: the sensors never informed the unknown input (the view the paper left out for space).')}
<h2>The paper's findings against this study</h2><ul>{notes}</ul>
<h2>Trips</h2><ul>{trips}</ul></body></html>"""
