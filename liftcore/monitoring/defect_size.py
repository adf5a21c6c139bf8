"""How big a rail defect is: the twin's own response to a joint misalignment, fitted to the deviation.

For each defect that :func:`liftcore.monitoring.rail_defects.find_defects` found on a trip, the twin is run again with
the trip's inputs (speed reference, load, start height) and a :class:`JointMisalignment` of
``TEMPLATE_MM`` at the defect's height; its friction minus the healthy twin's is the *template*:
what 1 mm there does to this trip's friction, shoe levels, car dynamics and speed profile included.
Binned like the deviation (same heights, same direction mask), the template is fitted to the
car-height deviation by least squares: size a (mm per template mm) jointly for every defect of the
direction, then each defect's height refined by shifting its template along the car height (a
joint a little higher is, over the constant-speed part of a trip, the same response a little
later). The uncertainty is the least-squares one, from the residual over the fitted bins (inflated
for their correlation), combined with the linearisation's error found by the check below.

Linear in size? For a rail head standing in towards the car the shoe pads are compressed further:
the response is linear in size (mid-rise: 75.0 N at 1 mm, 150.0 N at 2 mm). A rail standing away
unloads the pads until they lift off, and the friction change saturates (mid-rise: 18 N beyond
-0.25 mm): no size can be read from it. So every fit is checked: the twin is run once more with
the fitted sizes and at twice them, and the responses compared with the linear prediction and with
each other; beyond ``NONLINEAR_LIMIT`` the size is withheld (``misalignment_mm`` None, ``fit_note`` says why).

Which rail: the cabin is guided by two rails; with the car centred between them a misalignment on
either gives the same friction (the equations are mirror-symmetric). The fit is made with a template
on each rail; the side is named only when one fits clearly better (``SIDE_MARGIN``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from liftcore.monitoring import binning, rail_defects
from liftcore.monitoring.template_fit import TEMPLATE_MM, lstsq_ar1
from liftcore.physics import twin as _twin
from liftcore.physics.params import LiftParams
from liftcore.physics.rails import JointMisalignment, RailSet
from liftcore.physics.twin import TwinResult

CABIN_RAILS = ("cabin-left", "cabin-right")
MIRROR = {"cabin-left": "cabin-right", "cabin-right": "cabin-left"}
NONLINEAR_LIMIT = 0.15  # relative misfit between the twin at the fitted size and the linear prediction
SIDE_MARGIN = 0.2  # one rail's residual must be this much (relative) below the other's to name it
SHIFT_STEPS = 41  # height refinement: shifts tried over +-2 bins
SUPPORT_FRACTION = 0.02  # the fit uses the car bins where some template exceeds this share of its peak
SETTLE_S = 0.25  # a fault's response is simulated this long after the last shoe leaves it ...
SETTLE_FRACTION = 1e-6  # ... and further when its last sample is still above this share of its peak


def cabin_shoe_offsets(params: LiftParams) -> tuple[float, float]:
    """Heights of the cabin's shoe levels above its guide reference point (bottom, top)."""
    s = params.cabin.shoe_half_spacing
    return (-s, s)


def rail_layout(params: LiftParams) -> rail_defects.RailLayout:
    g = params.cabin_rails
    return rail_defects.RailLayout(g.bottom, g.segment_length, int(g.n_segments), float(g.bracket_half_span))


def mirror_symmetric(healthy: TwinResult) -> bool:
    """Whether the two cabin rails are each other's mirror image on this trip, so that a joint on
    either gives the same friction: the load centred between them (``load_offset`` x = 0), both
    rails' mu_eq alike and neither with a fault. The equations are symmetric then (a test checks the
    presets and drawn lifts: the two responses agree to 1e-11 N), and one template serves both."""
    rails = healthy.rails if healthy.rails is not None else RailSet.for_lift(healthy.params)
    left, right = CABIN_RAILS
    return (float(healthy.load_offset[0]) == 0.0 and rails.segment_mu(left) == rails.segment_mu(right)
            and not any(f.rail in CABIN_RAILS for f in rails.faults))


def misalignment_response(healthy: TwinResult, faults: list[JointMisalignment]) -> np.ndarray:
    """The twin's cabin friction with ``faults`` added to its rails, minus the healthy run's (per sample).

    Only the samples where a fault can act are simulated (:func:`_windows`): from just before a cabin
    shoe reaches its extent until :data:`SETTLE_S` after the last one leaves it, restarted from the
    healthy run's recorded state (:func:`liftcore.physics.twin.rerun`); faults whose windows overlap
    are run together, so their interaction stays in. Outside the windows the response is zero: before
    them the rails are the healthy ones, after them it has decayed (mid-rise, 1 mm: 2e-7 N 0.2 s after
    the shoes leave the joint, against 75 N at its peak; a window whose end has not decayed to
    :data:`SETTLE_FRACTION` of its peak is run on to the end of the trip).

    A twin that cannot be re-run with faults (an installation's own FMU: ``rails`` is None) is stood
    in for by the native twin of the same parameters, on both sides of the difference, so the
    response is the native model's and never a difference between two models."""
    base = healthy
    if healthy.rails is None:
        start = float(healthy.outputs["z_cabin"][0])
        base = _twin.run(healthy.params, healthy.w_ref, healthy.rate_hz, start, load_kg=healthy.load_kg,
                         load_offset=healthy.load_offset, rails=RailSet.for_lift(healthy.params))
    assert base.rails is not None  # the native twin's run, healthy's own or the stand-in
    healthy_f = base.outputs["f_fric_cabin"]
    response = np.zeros_like(healthy_f)
    for start, stop, group in _windows(base, faults):
        rails = dataclasses.replace(base.rails, faults=tuple(base.rails.faults) + tuple(group))
        part = _faulty_friction(base, start, stop, rails) - healthy_f[start:stop]
        peak = float(np.max(np.abs(part))) if part.size else 0.0
        if stop < healthy_f.size and abs(float(part[-1])) > SETTLE_FRACTION * peak:
            stop = healthy_f.size
            part = _faulty_friction(base, start, stop, rails) - healthy_f[start:stop]
        response[start:stop] = part
    return response


def _faulty_friction(base: TwinResult, start: int, stop: int, rails: RailSet) -> np.ndarray:
    """The cabin friction of samples ``start .. stop - 1`` on ``rails``. A window from the first sample
    starts where the car stood at rest on the faulty rails (its own equilibrium, as a whole run's):
    the trip's first ``stop`` samples are run afresh (the run is causal)."""
    if start > 0:
        return _twin.rerun(base, start, stop, rails)["f_fric_cabin"]
    run = _twin.run(base.params, base.w_ref[:stop], base.rate_hz, float(base.state("z_c")[0]), load_kg=base.load_kg,
                    load_offset=base.load_offset, rails=rails, method=base.info["method"])
    return run.outputs["f_fric_cabin"]


def _windows(base: TwinResult, faults: list[JointMisalignment]) -> list[tuple[int, int, list[JointMisalignment]]]:
    """Sample windows ``(start, stop, faults)`` in which ``faults`` can act on the cabin, overlapping
    ones merged. A fault on a counterweight rail (its shoes follow another height) gets the whole trip."""
    assert base.rails is not None
    n = base.w_ref.size
    z = base.state("z_c")
    settle = int(math.ceil(SETTLE_S * base.rate_hz))
    spans = []
    for fault in faults:
        if fault.rail not in CABIN_RAILS:
            spans.append((0, n, fault))
            continue
        lo, hi = base.rails.extent(fault)
        inside = np.zeros(n, bool)
        for off in cabin_shoe_offsets(base.params):
            inside |= (z + off >= lo) & (z + off <= hi)
        idx = np.flatnonzero(inside)
        if idx.size:  # a fault no shoe reaches on this trip changes nothing on it
            # two samples early: a step's stages lie between its samples
            start = int(idx[0]) - 2
            spans.append((start if start > 0 else 0, min(int(idx[-1]) + settle, n), fault))
    spans.sort(key=lambda s: s[0])
    merged: list[tuple[int, int, list[JointMisalignment]]] = []
    for start, stop, fault in spans:
        if merged and start < merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], stop), merged[-1][2] + [fault])
        else:
            merged.append((start, stop, [fault]))
    return merged


def _on_rail(params: LiftParams, h: float) -> float:
    g = params.cabin_rails
    return float(min(max(h, g.bottom + 1e-6), g.top - 1e-6))


def _binned(z, series, edges, mask) -> np.ndarray:
    return np.nan_to_num(binning.binned_mean(z, series, edges, mask)[0])


def fit_defects(defects: list[rail_defects.Defect], *, healthy: TwinResult, z: np.ndarray, mask: np.ndarray,
                car_edges: np.ndarray, car_deviation: np.ndarray, layout: rail_defects.RailLayout,
                rails: tuple[str, ...] = CABIN_RAILS) -> list[rail_defects.Defect]:
    """The defects of one direction with their misalignment (mm ± sd), refined height and rail side.

    ``z``/``mask`` are the per-sample heights and the direction's samples the deviation was binned
    with; ``car_deviation`` the binned deviation (N, NaN = bin not visited) on ``car_edges``.
    """
    if not defects:
        return []
    params = healthy.params
    centres = binning.bin_centres(car_edges)
    w = float(car_edges[1] - car_edges[0])
    dev = np.asarray(car_deviation, dtype=float)
    visited = np.isfinite(dev)
    heights = [_on_rail(params, d.height) for d in defects]
    # one template per defect and rail: what TEMPLATE_MM there does to this trip's friction
    mirrored = mirror_symmetric(healthy)
    templates: dict[str, np.ndarray] = {}
    for rail in rails:
        if mirrored and MIRROR.get(rail) in templates:  # the other rail's response, exactly
            templates[rail] = templates[MIRROR[rail]]
            continue
        templates[rail] = np.column_stack([
            _binned(z, misalignment_response(healthy, [JointMisalignment(h, TEMPLATE_MM, rail)]), car_edges, mask)
            for h in heights])
    every = np.abs(np.column_stack(list(templates.values())))
    support = visited & np.any(every > SUPPORT_FRACTION * np.maximum(np.max(every, axis=0), 1e-12), axis=1)
    if support.sum() <= len(defects):
        return [dataclasses.replace(d, fit_note="too few visited bins to fit") for d in defects]
    y = dev[support]
    fits: dict[str, tuple[Any, ...]] = {}
    for rail, T in templates.items():
        if mirrored and MIRROR.get(rail) in fits:
            fits[rail] = fits[MIRROR[rail]]
            continue
        shifts = np.zeros(len(defects))
        T_fit = T.copy()
        # each defect's template slid along the car height, the others held: the least residual wins
        for k in range(len(defects)):
            best = (math.inf, 0.0)
            for s in np.linspace(-2.0 * w, 2.0 * w, SHIFT_STEPS):
                col = np.interp(centres - s, centres, T[:, k], left=0.0, right=0.0)
                trial = T_fit.copy()
                trial[:, k] = col
                rss = lstsq_ar1(trial[support], y)[2]
                if rss < best[0]:
                    best = (rss, s)
            shifts[k] = best[1]
            T_fit[:, k] = np.interp(centres - best[1], centres, T[:, k], left=0.0, right=0.0)
        a, cov, rss = lstsq_ar1(T_fit[support], y)
        fits[rail] = (a, cov, rss, shifts, T_fit)
    order = sorted(fits, key=lambda r: fits[r][2])
    best_rail = order[0]
    side = None
    if len(order) > 1 and fits[order[0]][2] < (1.0 - SIDE_MARGIN) * fits[order[1]][2]:
        side = best_rail
    a, cov, rss, shifts, T_fit = fits[best_rail]
    sizes = a * TEMPLATE_MM
    sds = np.sqrt(np.maximum(np.diag(cov), 0.0)) * TEMPLATE_MM
    # linearity: the twin at the fitted sizes against the linear prediction, per defect's support
    new_heights = [_on_rail(params, h + s) for h, s in zip(heights, shifts)]
    # and at twice the fitted sizes against twice the response at them (a saturated response passes
    # the first check, since it is only ever measured at the size where it saturates)
    nonlinear = np.zeros(len(defects))
    responses = []
    for factor in (1.0, 2.0):
        faults = [JointMisalignment(h, float(factor * m), best_rail) for h, m in zip(new_heights, sizes)
                  if abs(m) > 1e-3]
        responses.append(_binned(z, misalignment_response(healthy, faults), car_edges, mask) if faults else None)
    if responses[0] is not None:
        assert responses[1] is not None  # the same faults at twice the sizes: both responses or neither
        predicted = T_fit @ a
        for k in range(len(defects)):
            own = support & (np.abs(T_fit[:, k]) > SUPPORT_FRACTION * max(float(np.max(np.abs(T_fit[:, k]))), 1e-12))
            for got, want in ((responses[0], predicted), (responses[1], 2.0 * responses[0])):
                scale = float(np.linalg.norm(want[own]))
                if scale > 0:
                    nonlinear[k] = max(nonlinear[k], float(np.linalg.norm(got[own] - want[own])) / scale)
    out = []
    for k, d in enumerate(defects):
        h = new_heights[k]
        base: dict[str, Any] = dict(height=h, joint=layout.nearest_joint(h), segment=layout.segment(h), rail_side=side)
        if nonlinear[k] > NONLINEAR_LIMIT:
            note = (f"the twin's response is not linear at {sizes[k]:+.2f} mm (off by {nonlinear[k]:.0%}): "
                    + (f"the rail stands away from the car by at least {-sizes[k]:.2f} mm and the shoe pads "
                       "lift off, so the size is not measurable from friction" if sizes[k] < 0
                       else "size not measurable"))
            out.append(dataclasses.replace(d, **base, fit_note=note))
        else:
            # the linearisation's own error (twin at the fitted size against the linear prediction)
            # is a model error the residual does not show: it is added to the statistical one
            sd = math.hypot(float(sds[k]), nonlinear[k] * abs(float(sizes[k])))
            own = np.flatnonzero(support & (np.abs(T_fit[:, k]) > SUPPORT_FRACTION
                                            * max(float(np.max(np.abs(T_fit[:, k]))), 1e-12)))
            template = tuple(float(f"{v:.5g}") for v in T_fit[own[0]:own[-1] + 1, k]) if own.size else None
            out.append(dataclasses.replace(d, **base, misalignment_mm=float(sizes[k]), misalignment_sd_mm=sd,
                                           template_bin=int(own[0]) if own.size else None, template=template))
    return out
