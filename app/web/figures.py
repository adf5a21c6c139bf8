"""Plotly figures of the dashboard, as plain ``{"data", "layout"}`` dicts (rendered by plotly.js in the
page; no Python plotly on the request path). Times are UTC ISO strings marked ``meta.utc``; the page
shows them in the viewer's time zone with UTC on hover (frontend/static/app.js)."""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

UP, DOWN = "#1f5fa8", "#b04a00"  # blue / dark orange: distinct for colour-blind viewers, AA on white
COLOURS = {"up": UP, "down": DOWN}
FONT = {"family": "system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif", "size": 13, "color": "#1b1f24"}


def _clean(values: Iterable[Any]) -> list[float | None]:
    out: list[float | None] = []
    for v in values:
        if v is None:
            out.append(None)
        else:
            f = float(v)
            out.append(f if math.isfinite(f) else None)
    return out


def _iso(t) -> str:
    return t.isoformat().replace("+00:00", "Z")


def _layout(**kw) -> dict[str, Any]:
    base = {"font": FONT, "margin": {"l": 70, "r": 30, "t": 50, "b": 40}, "paper_bgcolor": "#ffffff",
            "plot_bgcolor": "#ffffff", "hovermode": "closest",
            # the legend below the axis titles, never over them
            "legend": {"orientation": "h", "x": 0, "y": 0, "yref": "container", "yanchor": "bottom"}}
    base.update(kw)
    return base


def _axis(title: str, **kw) -> dict[str, Any]:
    return {"title": {"text": title}, "gridcolor": "#e3e6ea", "zerolinecolor": "#9aa3ad", "linecolor": "#6b7580",
            "showline": True, "automargin": True, **kw}


#: calibration events on the KPI history: activations and roll-backs change the twin the KPIs rest on
EVENT_TEXT = {"created": "twin v{version} made ({source})", "activated": "twin v{version} activated",
              "rolled_back": "rolled back to twin v{version}"}


def history(rows, threshold_n: float | None, title: str, events=()) -> dict[str, Any]:
    """Max |deviation| (and RMS) per trip over time, one colour per direction, the alarm threshold,
    and the calibration events (``app.services.twins.events``) as vertical lines with a marker."""
    data = []
    for d in ("up", "down"):
        rs = [r for r in rows if r.direction == d]
        if not rs:
            continue
        t = [_iso(r.started_at) for r in rs]
        data.append({"type": "scatter", "mode": "lines+markers", "name": f"{d}: max |deviation|", "x": t,
                     "y": _clean(r.max_abs_deviation for r in rs), "line": {"color": COLOURS[d], "width": 2},
                     "marker": {"size": 5}, "meta": {"utc": True},
                     "customdata": _clean(r.max_deviation_height for r in rs),
                     "hovertemplate": "%{y:.2f} N at %{customdata:.2f} m"})
        data.append({"type": "scatter", "mode": "lines", "name": f"{d}: RMS deviation", "x": t,
                     "y": _clean(r.rms_deviation for r in rs),
                     "line": {"color": COLOURS[d], "width": 1.5, "dash": "dot"}, "meta": {"utc": True},
                     "hovertemplate": "%{y:.2f} N"})
    shapes = []
    marks = [e for e in events if not (e["kind"] == "created" and e["source"] == "preset")]
    for e in marks:
        changed = e["kind"] != "created"
        shapes.append({"type": "line", "yref": "paper", "y0": 0, "y1": 1, "x0": _iso(e["at"]), "x1": _iso(e["at"]),
                       "line": {"color": "#7a5195" if changed else "#9e9e9e", "width": 1.5,
                                "dash": "solid" if changed else "dot"}})
    if marks:
        data.append({"type": "scatter", "mode": "markers", "name": "calibration events",
                     "x": [_iso(e["at"]) for e in marks], "y": [0.0] * len(marks), "meta": {"utc": True},
                     "marker": {"symbol": "triangle-up", "size": 11, "color": "#7a5195"},
                     "text": [EVENT_TEXT[e["kind"]].format(**e) for e in marks], "hovertemplate": "%{text}"})
    if threshold_n:
        shapes.append({"type": "line", "xref": "paper", "x0": 0, "x1": 1, "y0": threshold_n, "y1": threshold_n,
                       "line": {"color": "#b3261e", "width": 1.5, "dash": "dash"}})
        data.append({"type": "scatter", "mode": "lines", "name": f"alarm threshold {threshold_n:g} N",
                     "x": [None], "y": [None], "line": {"color": "#b3261e", "dash": "dash"}, "hoverinfo": "skip"})
    return {"data": data, "layout": _layout(title={"text": title}, shapes=shapes, height=420,
                                            margin={"l": 70, "r": 30, "t": 50, "b": 90},
                                            xaxis=_axis("trip start (your local time)", type="date"),
                                            yaxis=_axis("deviation (N)", rangemode="tozero"))}


#: blue (less friction than the twin predicts) - white - red (more)
DIVERGING = [[0.0, "#2166ac"], [0.25, "#67a9cf"], [0.5, "#f7f7f7"], [0.75, "#ef8a62"], [1.0, "#b2182b"]]
#: friction opposes the motion: negative going up, positive going down (along z). The heatmap shows
#: the deviation signed so that positive is *more* friction than the twin predicts, in both directions.
EXCESS_SIGN = {"up": -1.0, "down": 1.0}


def heatmap(maps, joints: Iterable[float], title: str) -> dict[str, Any]:
    """Deviation by height (y) and trip time (x), one panel per direction, as excess friction
    (|estimated| - |twin|: the deviation with the sign of the motion); rail joints marked."""
    joints = list(joints)
    n = len(maps)
    data, shapes, annotations, layout = [], [], [], {}
    vmax = 0.0
    for m in maps:
        finite = m.z[np.isfinite(m.z)]
        if finite.size:
            vmax = max(vmax, float(np.percentile(np.abs(finite), 99)))
    vmax = vmax or 1.0
    gap = 0.12
    h = (1 - gap * (n - 1)) / max(n, 1)
    for k, m in enumerate(maps):
        ax = "" if k == 0 else str(k + 1)
        top = 1 - k * (h + gap)
        sign = EXCESS_SIGN.get(m.direction, 1.0)
        zz = np.round(sign * m.z, 3)
        # NaN -> null: an empty cell (numpy's stubs take where(c, x, None) for the one-argument form)
        z = np.where(np.isfinite(zz), zz, None).tolist()  # type: ignore[attr-defined]
        what = "trip" if m.trips_per_column == 1 else f"mean of {m.trips_per_column} trips from"
        data.append({"type": "heatmap", "name": f"{m.direction}: deviation", "x": [_iso(t) for t in m.times],
                     "y": m.centres, "z": z, "xaxis": f"x{ax}", "yaxis": f"y{ax}", "meta": {"utc": True},
                     "colorscale": DIVERGING, "zmid": 0, "zmin": -vmax, "zmax": vmax,
                     "showscale": k == 0, "hoverongaps": False,
                     "colorbar": {"title": {"text": "excess friction (N)", "side": "right"}, "len": 0.9, "x": 1.02},
                     "hovertemplate": f"{what} %{{x}}<br>height %{{y:.2f}} m<br>excess friction %{{z:.2f}} N"})
        layout[f"xaxis{ax}"] = _axis("trip start (your local time)" if k == n - 1 else "", type="date",
                                     anchor=f"y{ax}", showgrid=False)
        layout[f"yaxis{ax}"] = _axis(f"{m.direction}: height (m)", domain=[max(0.0, top - h), top],
                                     anchor=f"x{ax}", showgrid=False)
        for j in joints:
            shapes.append({"type": "line", "xref": f"x{ax} domain", "yref": f"y{ax}", "x0": 0, "x1": 1,
                           "y0": j, "y1": j, "line": {"color": "#3c4650", "width": 1, "dash": "dot"}})
            annotations.append({"xref": f"x{ax} domain", "yref": f"y{ax}", "x": 0, "y": j, "xanchor": "left",
                                "yanchor": "bottom", "text": f"joint {j:g} m", "showarrow": False,
                                "font": {"size": 11, "color": "#1b1f24"}, "bgcolor": "rgba(255,255,255,0.75)"})
        annotations.append({"xref": f"x{ax} domain", "yref": f"y{ax} domain", "x": 1, "y": 1.0,
                            "xanchor": "right", "yanchor": "bottom", "showarrow": False,
                            "text": f"{m.direction}: {m.n_trips} trips", "font": {"size": 12}})
    if joints:  # a legend entry saying what the dotted lines are
        data.append({"type": "scatter", "mode": "lines", "name": "rail joint", "x": [None], "y": [None],
                     "line": {"color": "#3c4650", "dash": "dot"}, "hoverinfo": "skip",
                     "xaxis": "x", "yaxis": "y"})
    return {"data": data, "layout": _layout(title={"text": title}, shapes=shapes, annotations=annotations,
                                            height=260 + 220 * n, showlegend=bool(joints), **layout)}


def trip_friction(profiles, joints: Iterable[float], title: str) -> dict[str, Any]:
    """The paper's Figure 7: cabin friction vs height (estimated, twin, measured) per direction, the
    deviation, and the twin's counterweight friction on the same car-height bins when stored."""
    data = []
    has_cw = any(getattr(p, "cw_twin", None) is not None for p in profiles)
    for p in profiles:
        e = p.bin_edges
        z = [0.5 * (a + b) for a, b in zip(e[:-1], e[1:])]
        c = COLOURS.get(p.direction, "#333")
        data.append({"type": "scatter", "mode": "lines", "name": f"{p.direction}: estimated (EKF)", "x": _clean(p.estimated),
                     "y": z, "line": {"color": c, "width": 2.5}, "hovertemplate": "%{x:.2f} N at %{y:.2f} m"})
        data.append({"type": "scatter", "mode": "lines", "name": f"{p.direction}: twin-predicted", "x": _clean(p.twin),
                     "y": z, "line": {"color": c, "width": 2, "dash": "dash"}, "hovertemplate": "%{x:.2f} N at %{y:.2f} m"})
        if p.measured is not None:
            data.append({"type": "scatter", "mode": "markers", "name": f"{p.direction}: measured", "x": _clean(p.measured),
                         "y": z, "marker": {"color": c, "symbol": "circle-open", "size": 7},
                         "hovertemplate": "%{x:.2f} N at %{y:.2f} m"})
        data.append({"type": "scatter", "mode": "lines+markers", "name": f"{p.direction}: deviation (estimated − twin)",
                     "x": _clean(p.deviation), "y": z, "xaxis": "x2", "yaxis": "y",
                     "line": {"color": c, "width": 2}, "marker": {"size": 4},
                     "hovertemplate": "%{x:.2f} N at %{y:.2f} m"})
        if getattr(p, "cw_twin", None) is not None:
            data.append({"type": "scatter", "mode": "lines", "name": f"{p.direction}: counterweight, twin friction",
                         "x": _clean(p.cw_twin), "y": z, "xaxis": "x3", "yaxis": "y",
                         "line": {"color": c, "width": 2, "dash": "dashdot"},
                         "hovertemplate": "%{x:.2f} N with the cabin at %{y:.2f} m"})
    shapes = [{"type": "line", "xref": "paper", "yref": "y", "x0": 0, "x1": 1, "y0": j, "y1": j,
               "line": {"color": "#3c4650", "width": 1, "dash": "dot"}} for j in joints]
    domains = ([0, 0.38], [0.45, 0.68], [0.76, 1]) if has_cw else ([0, 0.55], [0.62, 1], None)
    lay = _layout(title={"text": title}, shapes=shapes, height=560, margin={"l": 70, "r": 30, "t": 50, "b": 130},
                  xaxis=_axis("cabin friction (N)", domain=domains[0]),
                  xaxis2=_axis("deviation (N)", domain=domains[1], zeroline=True),
                  yaxis=_axis("cabin height (m)"),
                  annotations=[{"xref": "paper", "yref": "y", "x": 0, "y": j, "xanchor": "left", "yanchor": "bottom",
                                "text": f"joint {j:g} m", "showarrow": False, "font": {"size": 11}} for j in joints])
    if has_cw:
        # from zero with a margin: the twin's counterweight friction is often constant, and an
        # autorange about a constant zooms into its rounding error (or puts it on the axis' edge)
        cw = [v for p in profiles if getattr(p, "cw_twin", None) is not None for v in _clean(p.cw_twin) if v is not None]
        lo, hi = (min(0.0, min(cw)), max(0.0, max(cw))) if cw else (0.0, 1.0)
        pad = 0.15 * ((hi - lo) or 1.0)
        lay["xaxis3"] = _axis("counterweight friction, twin (N)", domain=domains[2], zeroline=True,
                              range=[lo - (pad if lo < 0 else 0), hi + (pad if hi > 0 else 0)])
    return {"data": data, "layout": lay}


SIGNAL_LABELS = {"f_rope_cabin": "rope tension at the cabin", "a_cabin": "cabin acceleration"}


def trip_signals(signals) -> dict[str, Any]:
    """The paper's Figure 8: the estimator's prediction of the commissioning channels (rope tension at
    the cabin, cabin acceleration) against their measurement over the trip, one panel each, with
    the error (RMS of estimated - measured, % of the measured RMS) over every sample."""
    signals = list(signals)
    n = len(signals)
    gap = 0.16
    h = (1 - gap * (n - 1)) / max(n, 1)
    data, lay = [], _layout(height=260 + 230 * n, margin={"l": 80, "r": 30, "t": 50, "b": 90},
                            title={"text": "Estimated vs measured: commissioning channels"})
    annotations = []
    for k, sig in enumerate(signals):
        label = SIGNAL_LABELS.get(sig.channel, sig.channel)
        ax = "" if k == 0 else str(k + 1)
        fmt = ".4g" if sig.unit == "N" else ".3f"
        # the measurement wide and light under the estimate: where they differ, the grey shows
        data.append({"type": "scatter", "mode": "lines", "name": f"{label}: measured", "x": sig.t,
                     "y": _clean(sig.measured), "xaxis": f"x{ax}", "yaxis": f"y{ax}",
                     "line": {"color": "#a7afb8", "width": 4},
                     "hovertemplate": f"measured %{{y:{fmt}}} {sig.unit} at %{{x:.2f}} s<extra></extra>"})
        data.append({"type": "scatter", "mode": "lines", "name": f"{label}: estimated (EKF)", "x": sig.t,
                     "y": _clean(sig.estimated), "xaxis": f"x{ax}", "yaxis": f"y{ax}",
                     "line": {"color": UP if k == 0 else DOWN, "width": 1.5},
                     "hovertemplate": f"estimated %{{y:{fmt}}} {sig.unit} at %{{x:.2f}} s<extra></extra>"})
        top = 1 - k * (h + gap)
        lay[f"xaxis{ax}"] = _axis("time since departure (s)", anchor=f"y{ax}")
        lay[f"yaxis{ax}"] = _axis(f"{label} ({sig.unit})", domain=[max(0.0, top - h), top], anchor=f"x{ax}")
        err = "–" if sig.error_pct is None else f"{sig.error_pct:.2f} %"
        annotations.append({"xref": f"x{ax} domain", "yref": f"y{ax} domain", "x": 1, "y": 1, "xanchor": "right",
                            "yanchor": "bottom", "showarrow": False, "font": {"size": 12},
                            "text": f"error {err} of the measured RMS ({sig.rms_error:.3g} {sig.unit} RMS)"})
    lay["annotations"] = annotations
    return {"data": data, "layout": lay}


def study_heatmap(results: dict, title: str, value, unit: str, saturate_above: float | None = None) -> dict[str, Any]:
    """A Figure 6 heatmap of a selection study: models (y) by sensor sets (x). With
    ``saturate_above`` (a percentile), the colours stop there so that a few failed pairs (hundreds of
    N) do not wash out the differences between the good ones (the hover keeps the true value)."""
    from liftcore.estimation.family import CATALOGUE
    from liftcore.physics.sensors import SENSOR_SETS

    pairs = {(r["model"], r["sensors"]): r for r in results["pairs"]}
    models = [m for m in CATALOGUE if m in results["models"]]
    sensors = [s for s in SENSOR_SETS if s in results["sensors"]]
    z, text = [], []
    for m in models:
        zr, tr = [], []
        for s_ in sensors:
            r = pairs.get((m, s_))
            v = value(r) if r and r.get("verdict") != "excluded" else None
            zr.append(None if v is None or not math.isfinite(v) else v)
            tr.append("excluded" if not r or r.get("verdict") == "excluded" else r.get("verdict", ""))
        z.append(zr)
        text.append(tr)
    scale: dict[str, Any] = {}
    finite = [v for row in z for v in row if v is not None]
    if saturate_above is not None and finite:
        top = float(np.percentile(finite, saturate_above))
        if top < max(finite):
            scale = {"zmin": min(finite), "zmax": top}
            unit_title = f"{unit} (≥ {top:.3g}: darkest)"
        else:
            unit_title = unit
    else:
        unit_title = unit
    data = [{"type": "heatmap", "x": sensors, "y": models, "z": z, "text": text, "colorscale": "Viridis",
             "reversescale": True, "colorbar": {"title": {"text": unit_title}}, "name": title, "hoverongaps": False,
             **scale,
             "hovertemplate": "%{y} with %{x}: %{z:.3g} " + unit + "<br>%{text}<extra></extra>"}]
    # at least the plot area's CSS min-height (360 px): a shorter figure leaves a blank band below it
    return {"data": data, "layout": _layout(title={"text": title}, height=max(360, 140 + 30 * len(models)),
                                            xaxis=_axis("sensor set", type="category"),
                                            yaxis=_axis("estimation model", type="category", autorange="reversed"))}


def sparkline_svg(values: list[float], threshold: float | None, width: int = 120, height: int = 28) -> str:
    """A small inline SVG polyline of the recent max |deviation| (N), the threshold dashed."""
    if len(values) < 2:
        return ""
    hi = max(max(values), threshold or 0.0) or 1.0
    pts = " ".join(f"{2 + (width - 4) * i / (len(values) - 1):.1f},{height - 2 - (height - 4) * v / hi:.1f}"
                   for i, v in enumerate(values))
    thr = ""
    if threshold:
        y = height - 2 - (height - 4) * threshold / hi
        thr = (f'<line x1="0" x2="{width}" y1="{y:.1f}" y2="{y:.1f}" stroke="#b3261e" stroke-width="1" '
               f'stroke-dasharray="3 2"/>')
    return (f'<svg class="spark" width="{width}" height="{height}" viewBox="0 0 {width} {height}" role="img" '
            f'aria-label="last {len(values)} trips, max deviation {values[-1]:.1f} N now, peak {max(values):.1f} N">'
            f'{thr}<polyline fill="none" stroke="{UP}" stroke-width="1.5" points="{pts}"/></svg>')


GROWTH_COLOURS = ("#1f5f99", "#b35c00", "#2e7d32", "#6a1b9a")


def defect_growth(series: list[dict], title: str) -> dict[str, Any]:
    """Each active defect's size per trip (mm, with its uncertainty), its growth model drawn ahead to
    its due date, the maintenance limit, and the due date's interval as a band."""
    data: list[dict[str, Any]] = []
    shapes: list[dict[str, Any]] = []
    limits = set()
    for k, g in enumerate(series):
        colour = GROWTH_COLOURS[k % len(GROWTH_COLOURS)]
        name = f"{g['height_m']:.2f} m"
        data.append({"type": "scatter", "mode": "markers", "name": f"{name}: size per trip", "x": [_iso(t) for t in g["t"]],
                     "y": _clean(g["mm"]), "marker": {"size": 6, "color": colour}, "meta": {"utc": True},
                     "error_y": {"type": "data", "array": _clean(v or 0.0 for v in g["sd"]), "visible": True,
                                 "color": colour, "thickness": 1},
                     "hovertemplate": "%{y:.2f} mm"})
        data.append({"type": "scatter", "mode": "lines", "name": f"{name}: {g['model']} growth",
                     "x": [_iso(t) for t in g["curve_t"]], "y": _clean(g["curve_mm"]), "meta": {"utc": True},
                     "line": {"color": colour, "width": 2, "dash": "dot"}, "hovertemplate": "%{y:.2f} mm"})
        if g["due_at"] is not None:
            lo, hi = g["due_lo_at"] or g["due_at"], g["due_hi_at"] or g["curve_t"][-1]
            shapes.append({"type": "rect", "yref": "paper", "y0": 0, "y1": 1, "x0": _iso(lo), "x1": _iso(hi),
                           "fillcolor": colour, "opacity": 0.12, "line": {"width": 0}})
            data.append({"type": "scatter", "mode": "markers", "name": f"{name}: due", "x": [_iso(g["due_at"])],
                         "y": [g["limit_mm"]], "meta": {"utc": True},
                         "marker": {"symbol": "x", "size": 12, "color": colour}, "hovertemplate": "due %{x}"})
        limits.add(g["limit_mm"])
    for lim in sorted(limits):
        shapes.append({"type": "line", "xref": "paper", "x0": 0, "x1": 1, "y0": lim, "y1": lim,
                       "line": {"color": "#b3261e", "width": 1.5, "dash": "dash"}})
        data.append({"type": "scatter", "mode": "lines", "name": f"maintenance limit {lim:g} mm", "x": [None],
                     "y": [None], "line": {"color": "#b3261e", "dash": "dash"}, "hoverinfo": "skip"})
    return {"data": data, "layout": _layout(title={"text": title}, shapes=shapes, height=380,
                                            margin={"l": 70, "r": 30, "t": 50, "b": 90},
                                            xaxis=_axis("trip start (your local time)", type="date"),
                                            yaxis=_axis("joint misalignment (mm)", rangemode="tozero"))}
