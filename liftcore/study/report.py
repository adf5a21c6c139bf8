"""Self-contained HTML report of the selection study (no scripts, no external assets)."""

from __future__ import annotations

import html
import math

from liftcore.estimation.family import CATALOGUE
from liftcore.physics.sensors import SENSOR_SETS


def _color(value: float | None, lo: float, hi: float, reverse: bool = False) -> str:
    """A green (good) to red (bad) colour on a log scale between lo and hi."""
    if value is None or not math.isfinite(value) or value <= 0:
        return "#ffffff" if value is None else "#7f0000"
    x = (math.log10(value) - math.log10(lo)) / max(math.log10(hi) - math.log10(lo), 1e-12)
    x = min(1.0, max(0.0, 1.0 - x if reverse else x))
    r, g = int(255 * min(1.0, 2 * x)), int(255 * min(1.0, 2 * (1 - x)))
    return f"#{r:02x}{g:02x}60"


def _tol(d: dict) -> str:
    rel = "nominal" in d or d["target"].endswith("gain")
    return format(100 * d["tolerance"], ".3g") + " %" if rel else format(d["tolerance"], ".3g")


def _dev(d: dict) -> str:
    rel = "nominal" in d or d["target"].endswith("gain")
    return format(100 * d["deviation"], "+.3g") + " %" if rel else format(d["deviation"], "+.3g")


def _heatmap(title: str, results: dict, value, fmt, lo: float, hi: float, note: str = "", spread=None) -> str:
    """``spread(record) -> (min, max)`` over the lifts of an aggregated study, shown under the median."""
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
            tip = r["verdict"]
            extra = ""
            if spread is not None and r.get("lifts"):
                lo_v, hi_v = spread(r)
                votes = ", ".join(f"{n} {k}" for k, n in r["verdict_votes"].items() if n)
                tip += f" (lifts: {votes})"
                if lo_v is not None:
                    extra = f"<br><small>{fmt(lo_v)}-{fmt(hi_v)}</small>"
            cells.append(f"<td style='background:{_color(v, lo, hi)}' title='{html.escape(tip)}'>"
                         f"{fmt(v)}{mark}{extra}</td>")
        body.append(f"<tr><th>{m}<br><small>{CATALOGUE[m]}</small></th>{''.join(cells)}</tr>")
    return (f"<h2>{html.escape(title)}</h2><p>{note}</p><table><tr><th></th>{head}</tr>"
            + "".join(body) + "</table>")


def study_report(results: dict) -> str:
    def rmse(r):
        u = "f_fric_c" if "f_fric_c" in r["rmse"] else ("tau" if "tau" in r["rmse"] else None)
        return r["rmse_relative"].get(u) if u else None

    def rmse_spread(r):
        u = "f_fric_c" if "f_fric_c" in r["rmse"] else ("tau" if "tau" in r["rmse"] else None)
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

    def g(x):
        return "" if x is None else (f"{x:.2g}" if math.isfinite(x) else "inf")

    recs = "".join(
        f"<li><b>{html.escape(x['model'])} ({x['groups']}) with {x['sensors']}</b>: "
        f"{html.escape('; '.join(x['reasons']))}</li>" for x in results["recommendation"][:8])
    trips = "".join(f"<li>{html.escape(str(t))}</li>" for t in results["trips"])
    findings = results.get("findings")
    if findings:
        notes = ("<table class='f'><tr><th>#</th><th>The paper (section 4.2)</th><th>Reproduced here</th>"
                 "<th>Measured</th></tr>" + "".join(
                     f"<tr><td>{f['id']}</td><td>{html.escape(f['paper'])}</td>"
                     f"<td class='r-{html.escape(f['reproduced'].replace(' ', '-'))}'><b>{html.escape(f['reproduced'])}</b></td>"
                     f"<td>{html.escape(f['statement'])}</td></tr>" for f in findings) + "</table>")
    else:  # results written before findings were structured
        notes = "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in results.get("notes", [])) + "</ul>"
    cond = results.get("condition") or {"label": results["preset"], "mismatch": {"draws": []}}
    draws = cond["mismatch"].get("draws") or []
    if draws:
        rows = "".join(
            f"<tr><td>{html.escape(d['group'])}</td><td>{html.escape(d['target'])}</td>"
            f"<td>{'+-' + format(100 * d['tolerance'], '.3g') + ' %' if 'nominal' in d or d['target'].endswith('gain') else '+-' + format(d['tolerance'], '.3g')}</td>"
            f"<td>{(format(100 * d['deviation'], '+.3g') + ' %') if 'nominal' in d or d['target'].endswith('gain') else format(d['deviation'], '+.3g')}</td>"
            f"<td>{html.escape(d['reason'])}</td></tr>" for d in draws)
        mismatch_html = ("<p>The synthetic trips come from a lift whose parameters and sensor calibration "
                         "differ from the estimator's (and the digital twin's) model by these seeded draws "
                         "(uniform within the tolerance):</p><table class='f'><tr><th>group</th><th>quantity</th>"
                         "<th>tolerance</th><th>this lift</th><th>why this tolerance</th></tr>" + rows + "</table>")
    elif cond.get("lifts"):
        lifts = cond["lifts"]
        seeds = [c["mismatch"]["seed"] for c in lifts]
        first = lifts[0]["mismatch"]["draws"]
        rows = "".join(
            f"<tr><td>{html.escape(d['group'])}</td><td>{html.escape(d['target'])}</td>"
            f"<td>+-{_tol(d)}</td>" + "".join(f"<td>{_dev(c['mismatch']['draws'][i])}</td>" for c in lifts)
            + "</tr>" for i, d in enumerate(first))
        mismatch_html = (
            f"<p>A real lift never matches its model, and one drawn lift is an anecdote: the study ran on "
            f"{len(lifts)} lifts, each drawn around the model within the tolerances below (seeds "
            f"{', '.join(map(str, seeds))}). Every figure of the heatmaps and the findings is the <b>median over "
            f"the lifts</b> (min-max under it); a pair is flagged (*) if flagged on a majority of them. "
            f"Each lift's own findings and first choice are tabulated further down.</p>"
            "<table class='f'><tr><th>group</th><th>quantity</th><th>tolerance</th>"
            + "".join(f"<th>lift {k}</th>" for k in seeds) + "</tr>" + rows + "</table>")
    else:
        mismatch_html = ("<p>No model mismatch: the synthetic trips come from the very parameters the "
                         "estimator uses, and the sensors have noise only (no calibration errors). A real "
                         "lift never matches its model: <code>--mismatch nominal --mismatch-seeds N</code> runs "
                         "the study on N drawn lifts and reports the median; it is not the default because at "
                         "three lifts its findings and first choice still change with the seeds (README, "
                         "Study conditions).</p>")
    lifts_html = ""
    if results.get("lifts"):
        per = results["lifts"]
        head = "".join(f"<th>lift {x['seed']}</th>" for x in per)
        frows = "".join(
            f"<tr><td>{f['id']}</td><td class='r-{html.escape(f['reproduced'].replace(' ', '-'))}'><b>"
            f"{html.escape(f['reproduced'])}</b></td>" + "".join(
                f"<td class='r-{html.escape(x['findings'][i]['reproduced'].replace(' ', '-'))}'><b>"
                f"{html.escape(x['findings'][i]['reproduced'])}</b><br><small>"
                f"{html.escape(x['findings'][i]['figures'])}</small></td>" for x in per) + "</tr>"
            for i, f in enumerate(findings or []))
        tops = "".join(f"<td>{html.escape(x['recommendation'][0]['model'])} + {html.escape(x['recommendation'][0]['sensors'])}"
                       f"</td>" if x["recommendation"] else "<td>-</td>" for x in per)
        agg_top = results["recommendation"][0] if results["recommendation"] else None
        lifts_html = (
            "<h2>Per-lift spread: the findings and the first choice of each drawn lift</h2>"
            "<p>The same criteria applied to each lift's own pairs. Where the lifts disagree, the aggregate "
            "rests on the median; compare the spread under each heatmap cell.</p>"
            f"<table class='f'><tr><th>#</th><th>median of the lifts</th>{head}</tr>{frows}"
            f"<tr><td>first choice</td><td>{html.escape(agg_top['model'] + ' + ' + agg_top['sensors']) if agg_top else '-'}"
            f"</td>{tops}</tr></table>")
    return f"""<!doctype html><html><head><meta charset='utf-8'><title>liftmon model-sensor study</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:3px 5px;text-align:center;min-width:38px}} td.ex{{background:#fff}}
small{{color:#555;font-weight:normal}} table.f td{{text-align:left;max-width:700px}}
td.r-yes{{background:#b7e4b0}} td.r-partly{{background:#f5e6a8}} td.r-no{{background:#f2b8b0}}</style></head><body>
<h1>Model-sensor selection study ({html.escape(results['preset'])})</h1>
<h2>Condition</h2><p><b>{html.escape(cond['label'])}</b>.</p>{mismatch_html}
<p>Every applicable pair of estimation model (rows, with its groups of Table 2) and sensor set (columns,
Table 3), tuned by the automatic Q procedure, run on {len(results['trips'])} synthetic trips of the twin.
Blank cells: excluded by the rule that a sensor of a phenomenon the model neglects is not offered.
A * marks a pair judged not observable (PBH rank or covariance). Study time {results['seconds']:.0f} s.</p>
<h2>Recommendation for continuous monitoring (no rope-tension sensor)</h2><ol>{recs}</ol>
{_heatmap('PBH worst condition number (Figure 6, left)', results, lambda r: r['pbh_cond'], g, 1e2, 1e14,
          'Along the training trajectory, states and outputs scaled by their magnitudes.', pbh_spread)}
{_heatmap('RMSE of the estimated unknown input, relative to its RMS (Figure 6, right)', results, rmse, g, 1e-3, 1.0,
          'Cabin friction where it is estimated, else the machine torque; RMS over all trips while moving.', rmse_spread)}
{_heatmap('Covariance: smallest variance of the augmented state over its initial variance', results, info, g, 1e-6, 1.0,
          'Near 1: the sensors never informed the unknown input (the view the paper left out for space).')}
<h2>The paper's findings against this study</h2>{notes}
{lifts_html}
<h2>Trips</h2><ul>{trips}</ul></body></html>"""


def comparison_report(comparison: dict) -> str:
    """The paper's findings across study conditions, one column per condition (self-contained)."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in comparison["conditions"])
    rows = "".join(
        f"<tr><td>{f['id']}</td><td>{html.escape(f['paper'])}</td>" + "".join(
            f"<td class='r-{html.escape(c['reproduced'].replace(' ', '-'))}'><b>{html.escape(c['reproduced'])}</b>"
            f"<br><small>{html.escape(c['figures'])}</small></td>" for c in f["conditions"]) + "</tr>"
        for f in comparison["findings"])
    return f"""<!doctype html><html><head><meta charset='utf-8'><title>liftmon study conditions</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:4px 6px;text-align:left;vertical-align:top;max-width:420px}}
td.r-yes{{background:#b7e4b0}} td.r-partly{{background:#f5e6a8}} td.r-no{{background:#f2b8b0}}</style></head><body>
<h1>The paper's section 4.2 findings across study conditions</h1>
<p>Each column is one study (its own results.json); figures are cabin-friction RMSE over the study's trips.</p>
<table><tr><th>#</th><th>The paper</th>{head}</tr>{rows}</table></body></html>"""
