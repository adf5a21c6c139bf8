"""Defects on the rail: contiguous alarming rail bins, one defect per peak, and one defect per
joint (merged within the rail mapping's resolution, and across the two directions). Pure numpy."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from liftcore.monitoring.binning import DIRECTIONS, as_1d, bin_centres
from liftcore.monitoring.rail_mapping import RailProfile, check_offsets, map_to_rail

# ---------------------------------------------------------------------------------------------------
# Defects: contiguous alarming rail bins, one defect per peak.

#: multiply a deviation (estimated - twin, along +z) by this to get the change of the friction that
#: resists the motion: positive = more friction, in either direction of travel
RESISTANCE_SIGN = {"up": -1.0, "down": 1.0}
#: a run of alarming bins is split between two peaks where |r| falls below this fraction of the
#: smaller peak: two joints' kinks may touch (bench: joints 0.625 m apart, kinks ±0.31 m)
VALLEY_FRACTION = 0.5


@dataclass(frozen=True)
class RailLayout:
    """Where a rail's joints are: segments of ``segment_length`` from ``bottom`` (as RailGeometry), and
    how far along the rail a moved joint changes the friction either side of it (``reach``, m: the
    brackets' half span, over which the rail bends into the step; 0 when not known)."""

    bottom: float
    segment_length: float
    n_segments: int
    reach: float = 0.0

    @property
    def joints(self) -> tuple[float, ...]:
        return tuple(self.bottom + self.segment_length * k for k in range(1, self.n_segments))

    def segment(self, h: float) -> int:
        """1-based index of the segment at height h, counted from the bottom (clamped to the rail)."""
        return int(min(max(math.floor((h - self.bottom) / self.segment_length), 0), self.n_segments - 1)) + 1

    def nearest_joint(self, h: float) -> float | None:
        j = self.joints
        return None if not j else float(min(j, key=lambda x: abs(x - h)))


@dataclass(frozen=True)
class Defect:
    """One place on the rail where the deviation persists or exceeds the threshold.

    ``height`` is the best estimate of where it is on the rail (the peak of the rail-height profile,
    refined between bins; or the twin fit's height when a fit was made); ``size_n`` the change of the
    resisting friction one shoe level feels there (N, positive = more friction); ``misalignment_mm``
    (with ``misalignment_sd_mm``) the joint misalignment whose twin response fits the deviation, None
    when not fitted or not measurable (``fit_note`` says why); ``rail_side`` the rail when the fit can
    tell the two cabin rails apart, else None. ``template`` is the fitted twin response to 1 mm there
    (N per car-height bin from bin ``template_bin``, on the trip's own bins and direction): a later
    step can size the defect again on a change the trip's raw deviation does not separate (its
    deviation from the installation's learned baseline, ``liftcore.monitoring.template_fit.size_on``).
    """

    height: float
    height_lo: float
    height_hi: float
    peak_bin: int
    size_n: float
    joint: float | None
    segment: int
    directions: tuple[str, ...]
    rail_side: str | None = None
    misalignment_mm: float | None = None
    misalignment_sd_mm: float | None = None
    peak_height: float | None = None
    fit_note: str | None = None
    template_bin: int | None = None
    template: tuple[float, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["directions"] = list(self.directions)
        if self.template is not None:
            d["template"] = list(self.template)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Defect:
        try:
            kw = {k: d[k] for k in ("height", "height_lo", "height_hi", "peak_bin", "size_n", "joint", "segment")}
            kw["directions"] = tuple(d["directions"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"defect: missing {exc}") from None
        for k in ("rail_side", "misalignment_mm", "misalignment_sd_mm", "peak_height", "fit_note", "template_bin"):
            kw[k] = d.get(k)
        kw["template"] = tuple(float(v) for v in d["template"]) if d.get("template") else None
        return cls(**kw)


def _peak_height(centres: np.ndarray, mag: np.ndarray, i: int) -> float:
    """Peak position between bins: the vertex of the parabola through bins i-1, i, i+1."""
    if i - 1 < 0 or i + 1 >= mag.size or not np.all(np.isfinite(mag[i - 1:i + 2])):
        return float(centres[i])
    a, b, c = mag[i - 1], mag[i], mag[i + 1]
    den = a - 2.0 * b + c
    if den >= 0:
        return float(centres[i])
    w = centres[1] - centres[0]
    return float(centres[i] + 0.5 * (a - c) / den * w)


def _split_runs(mag: np.ndarray, alarming: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive index ranges of contiguous alarming bins, split at deep valleys between peaks."""
    runs, i, n = [], 0, mag.size
    while i < n:
        if not alarming[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and alarming[j + 1]:
            j += 1
        runs.append((i, j))
        i = j + 1
    out = []
    for lo, hi in runs:
        start = lo
        k = lo + 1
        while k < hi:
            left, right = np.nanmax(mag[start:k + 1]), np.nanmax(mag[k:hi + 1])
            is_min = mag[k] <= mag[k - 1] and mag[k] <= mag[k + 1]
            if is_min and mag[k] < VALLEY_FRACTION * min(left, right):
                out.append((start, k - 1 if mag[k - 1] >= mag[k + 1] else k))
                start = out[-1][1] + 1
            k += 1
        out.append((start, hi))
    return out


def find_defects(rail_edges, deviation, alarming, layout: RailLayout, direction: str) -> list[Defect]:
    """Group alarming rail bins into defects (one per peak) of one direction's rail profile.

    ``deviation`` is the rail-height profile (N, estimated - twin along +z), ``alarming`` a bool per
    bin (the threshold exceeded on this trip, or an alarm rule fired over recent trips).
    """
    if direction not in RESISTANCE_SIGN:
        raise ValueError(f"find_defects: unknown direction {direction!r}")
    edges = as_1d("rail_edges", rail_edges)
    dev = as_1d("deviation", deviation, edges.size - 1)
    alarm = np.asarray(alarming, dtype=bool)
    if alarm.shape != dev.shape:
        raise ValueError(f"find_defects: alarming has {alarm.size} bins, deviation {dev.size}")
    resist = RESISTANCE_SIGN[direction] * dev
    mag = np.abs(np.nan_to_num(resist))
    centres = bin_centres(edges)
    out = []
    for lo, hi in _split_runs(mag, alarm & np.isfinite(dev)):
        i = lo + int(np.argmax(mag[lo:hi + 1]))
        h = _peak_height(centres, mag, i)
        out.append(Defect(height=h, height_lo=float(edges[lo]), height_hi=float(edges[hi + 1]), peak_bin=i,
                          size_n=float(resist[i]), joint=layout.nearest_joint(h), segment=layout.segment(h),
                          directions=(direction,), peak_height=h))
    return out


def _combine(values: list[float | None], sds: list[float | None]) -> tuple[float | None, float | None]:
    """Inverse-variance mean of the estimates that have an uncertainty (else the plain mean)."""
    pairs = [(v, s) for v, s in zip(values, sds) if v is not None]
    if not pairs:
        return None, None
    with_sd = [(v, s) for v, s in pairs if s is not None and s > 0]
    if len(with_sd) == len(pairs):
        w = np.array([1.0 / s ** 2 for _, s in with_sd])
        v = np.array([v for v, _ in with_sd])
        return float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
    return float(np.mean([v for v, _ in pairs])), None


def _same_sign(a: Defect, b: Defect) -> bool:
    return math.copysign(1.0, a.size_n) == math.copysign(1.0, b.size_n)


def near(a: Defect, b: Defect, resolution: float) -> bool:
    """Height ranges that overlap, or peaks closer than ``resolution`` (m)."""
    return (a.height_lo < b.height_hi and b.height_lo < a.height_hi) or abs(a.height - b.height) < resolution


def _absorb(main: Defect, other: Defect, layout: RailLayout) -> Defect:
    """``main`` (the larger change) with ``other``'s directions: ``other`` is part of the same
    defect. The height range stays main's: where the change is, not where its ghost fell."""
    directions = tuple(d for d in DIRECTIONS if d in main.directions or d in other.directions)
    return dataclasses.replace(main, directions=directions, joint=layout.nearest_joint(main.height),
                               segment=layout.segment(main.height))


def mapping_resolution(shoe_offsets, bins) -> float:
    """How close two changes on the rail can be and still be told apart by the rail mapping (m):
    the spacing of the shoe levels plus one car bin (``bins``: the car bins' edges, or their width).
    A change the mapping puts on the wrong shoe level lands one spacing away, give or take the bin
    its peak is read on (see :func:`merge_nearby`)."""
    b = np.atleast_1d(np.asarray(bins, dtype=float))
    width = float(b[1] - b[0]) if b.size > 1 else float(b[0])
    o = check_offsets(shoe_offsets)
    return float(np.max(o) - np.min(o)) + width


def merge_nearby(defects: list[Defect], resolution: float, layout: RailLayout) -> list[Defect]:
    """One defect per place within one list: defects whose ranges overlap or whose peaks are closer
    than ``resolution`` (m) are one, at the larger one's height and size, whatever their signs.

    The resolution to use is :func:`mapping_resolution`: the spacing of the shoe levels and a bin.
    Each rail height is seen by both shoe levels, at two car heights one spacing apart, and mapping
    the car-height profile back onto the rail splits it between them; where the estimate lags (a
    change ends up a little later in the trip than the joint) that split is not exact and leaves a
    smaller lobe of the same sign within a spacing of the real one, and near an end of the travel,
    where one shoe level alone sees the joint, the lobe can be a whole spacing away (the other shoe
    level's reading of the same car heights): the "ghost" of the same joint, of either sign (the
    mapping fits the car-height profile's shape, overshoot included: mid-rise, a +62 N joint at 20 m
    and a -33 N ghost at 22.9 m, the top rail bin, seen only from the last car bin of the travel).
    Two real defects that close (joints are a rail segment apart, several resolutions) cannot be
    told apart by the mapping anyway."""
    out: list[Defect] = []
    for d in sorted(defects, key=lambda d: -abs(d.size_n)):  # the largest first: it names the place
        for k, kept in enumerate(out):
            if near(kept, d, resolution):
                out[k] = _absorb(kept, d, layout)
                break
        else:
            out.append(d)
    return sorted(out, key=lambda d: d.height)


def merge_directions(up: list[Defect], down: list[Defect], layout: RailLayout,
                     resolution: float = 0.0) -> list[Defect]:
    """One defect per place: an up and a down defect whose height ranges overlap (or whose peaks are
    closer than ``resolution``, m: see :func:`merge_nearby`) and whose resisting friction changes
    have the same sign are one defect (``directions == ("up", "down")``), its height, size and
    misalignment the mean of both (the misalignment inverse-variance weighted); what is left within
    ``resolution`` of a larger defect is part of it. Ordered by height."""
    if resolution > 0:
        up, down = merge_nearby(up, resolution, layout), merge_nearby(down, resolution, layout)
    used, out = set(), []
    for a in up:
        match = None
        for k, b in enumerate(down):
            if k in used or not _same_sign(a, b):
                continue
            if near(a, b, resolution):
                if match is None or abs(b.height - a.height) < abs(down[match].height - a.height):
                    match = k
        if match is None:
            out.append(a)
            continue
        used.add(match)
        b = down[match]
        h = 0.5 * (a.height + b.height)
        mm, sd = _combine([a.misalignment_mm, b.misalignment_mm], [a.misalignment_sd_mm, b.misalignment_sd_mm])
        sides = {a.rail_side, b.rail_side} - {None}
        notes = "; ".join(sorted({n for n in (a.fit_note, b.fit_note) if n}))
        out.append(Defect(height=h, height_lo=min(a.height_lo, b.height_lo), height_hi=max(a.height_hi, b.height_hi),
                          peak_bin=a.peak_bin if abs(a.size_n) >= abs(b.size_n) else b.peak_bin,
                          size_n=0.5 * (a.size_n + b.size_n), joint=layout.nearest_joint(h), segment=layout.segment(h),
                          directions=("up", "down"), rail_side=sides.pop() if len(sides) == 1 else None,
                          misalignment_mm=mm, misalignment_sd_mm=sd,
                          peak_height=0.5 * ((a.peak_height or a.height) + (b.peak_height or b.height)),
                          fit_note=notes or None))
    out += [b for k, b in enumerate(down) if k not in used]
    if resolution > 0:
        out = merge_nearby(out, resolution, layout)
    return sorted(out, key=lambda d: d.height)


def describe_defect(d: Defect) -> str:
    """One line for people: where, which joint, how big (N and mm)."""
    where = f"rail defect at {d.height:.2f} m"
    if d.joint is not None:
        where += f" (joint at {d.joint:.2f} m, {d.height - d.joint:+.2f} m; segment {d.segment})"
    else:
        where += f" (segment {d.segment})"
    if d.rail_side:
        where += f" on {d.rail_side}"
    size = f"{d.size_n:+.1f} N of friction per shoe level"
    if d.misalignment_mm is not None:
        sd = f" ± {d.misalignment_sd_mm:.2f}" if d.misalignment_sd_mm is not None else ""
        size += f", ≈ {d.misalignment_mm:.2f}{sd} mm joint misalignment"
    elif d.fit_note:
        size += f" ({d.fit_note})"
    return f"{where}: {size}; {'/'.join(d.directions)}"


def locate_on_rail(car_edges, deviation, shoe_offsets, layout: RailLayout, direction: str,
                   threshold_n: float) -> tuple[RailProfile, list[Defect]]:
    """One direction's car-height deviation mapped onto rail height, and its defects: the rail bins
    whose |deviation| exceeds ``threshold_n`` (N), one defect per peak. Sizes in mm are not fitted
    here (that needs the twin: :func:`liftcore.monitoring.defect_size.fit_defects`)."""
    if not (threshold_n > 0 and math.isfinite(threshold_n)):
        raise ValueError(f"locate_on_rail: threshold_n must be a positive number of N, got {threshold_n!r}")
    rail = map_to_rail(car_edges, deviation, shoe_offsets)
    alarming = np.abs(np.nan_to_num(rail.deviation)) > threshold_n
    return rail, find_defects(rail.bin_edges, rail.deviation, alarming, layout, direction)
