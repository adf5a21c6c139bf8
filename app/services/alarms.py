"""Alarms: one per rail defect, raised by the trip job (inside its results transaction) when
contiguous rail-height bins' deviation persists over the recent trips; acknowledged and resolved by
people.

Per direction, the alarm rules (k of n, CUSUM) run per bin over the rail-height profiles of the
recent trips (``liftcore.monitoring.alarm_rules.evaluate_alarms``); the bins where any rule fires are grouped into
defects, one per peak of the recent trips' mean profile (``liftcore.monitoring.rail_defects.find_defects``); an up and a
down defect at the same place with the same sign are one defect, and so is what lies within the rail
mapping's resolution of a larger one (``merge_directions``, ``merge_nearby``: a joint's lobes and
ghosts). Each defect is one alarm: raised once, then updated by later trips (height, size,
misalignment) while it is open or acknowledged. The misalignment in mm is the median of the own twin
fits of that defect (stored with their rail profiles by ``liftcore.analysis``) of the recent trips
that showed it.

Alarms raised before defects were located on the rail (``height_basis == "car"``: one per car bin)
are taken over by the first rail defect whose rail heights their car heights' shoe levels could
have seen; the others of a defect are resolved as superseded.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings

import numpy as np
from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from app import schemas
from app.core.errors import Invalid, NotFound
from app.models import Alarm, Installation, Trip, TripProfile, utcnow
from app.services import audit, baselines, installations, maintenance, notifications
from app.services.tenants import Principal
from liftcore.monitoring import alarm_rules, binning, rail_defects
from liftcore.monitoring import baseline as lb

CUSUM_WINDOW = 50  # trips the CUSUM looks back over (the k-of-n rule needs only n)
ACTIVE = ("open", "acknowledged")


def cabin_geometry(inst: Installation, session: Session | None = None) -> tuple[tuple[float, float], rail_defects.RailLayout]:
    """The cabin's shoe-level offsets and rail joints of an installation's parameters (kept for the
    trip job in ``session``'s trip cache when given)."""
    cache = baselines.trip_cache(session) if session is not None else {}
    key = ("geometry", inst.id)
    if key not in cache:
        params = baselines.lift_params(inst, session)
        s = params.cabin.shoe_half_spacing
        g = params.cabin_rails
        cache[key] = ((-s, s), rail_defects.RailLayout(g.bottom, g.segment_length, int(g.n_segments),
                                                             float(g.bracket_half_span)))
    return cache[key]


@dataclasses.dataclass
class Firing:
    """What one direction's rules found at one defect: the rules, the change in baseline spreads
    (baseline mode), and the recent trips whose deviation exceeded the rule's level there."""

    rule: str
    spreads: float | None
    trip_ids: list[int]
    visits: int | None = None  # baseline mode: the recent visits of its bins the change rests on


@functools.cache
def _recent_profiles_statement():
    """Built once, with bound parameters (building it cost as much as running it)."""
    return (select(TripProfile.trip_id, TripProfile.deviation, TripProfile.bin_edges, TripProfile.defects,
                   Trip.load_kg)
            .join(Trip, Trip.id == TripProfile.trip_id)
            .where(TripProfile.installation_id == bindparam("installation_id"),
                   TripProfile.direction == bindparam("direction"), TripProfile.height_basis == bindparam("basis"))
            .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(bindparam("limit")))


@functools.cache
def _trip_fits_statement():
    """Some trips' own defect fits (their rail profiles' ``defects``) in one direction, and nothing else of them."""
    return (select(TripProfile.trip_id, TripProfile.defects)
            .where(TripProfile.trip_id.in_(bindparam("trip_ids", expanding=True)),
                   TripProfile.direction == bindparam("direction"), TripProfile.height_basis == "rail"))


def _profiles(s: Session, inst: Installation, direction: str, basis: str, limit: int):
    rows = list(s.execute(_recent_profiles_statement(), {"installation_id": inst.id, "direction": direction,
                                                         "basis": basis, "limit": limit}))
    if not rows:
        return [], None, None
    edges = np.asarray(rows[0].bin_edges, dtype=float)
    # Profiles computed on other bins (the installation's bins were changed) cannot be compared.
    rows = [r for r in reversed(rows) if len(r.bin_edges) == edges.size]
    d = np.array([r.deviation for r in rows], dtype=float)  # None (a bin not travelled) -> NaN
    return rows, edges, d


def _direction_defects(s: Session, inst: Installation, direction: str, layout: rail_defects.RailLayout,
                       cfg: dict, trip_id: int | None = None) -> list[tuple[rail_defects.Defect, Firing]]:
    """The defects of one direction whose bins fire an alarm rule.

    Absolute mode runs the rules on the rail-height profiles in N. Baseline mode runs them on the
    car-height profiles, in spreads of the installation's learned baseline: z = (deviation -
    expected) / spread. It learns on car height because that profile is linear in the data (each bin
    an average of the estimate), so its trip-to-trip scatter is the estimator's and the lift's; the
    rail-height mapping assumes the rail is healthy almost everywhere, which holds for a *change* but
    not for a real lift's whole normal profile (its own mu_eq, its joints). So only the change, the
    recent trips' mean of (deviation - expected), is mapped onto the rail to find where it is."""
    config = schemas.AlarmConfig(**cfg)
    by_baseline = config.mode == "baseline"
    cusum_on = (config.cusum_limit_z if by_baseline else config.cusum_limit_n) is not None
    recent_rows = slice(-config.n, None)
    if by_baseline:
        rule = config.baseline_rule()
        mine, base = _baseline_input(s, inst, direction, trip_id)
        if not base.learned.any():
            return []  # still learning: nothing to compare with
        # a joint changes the rail both directions pass: the other's reading after this trip too
        other = binning.DIRECTIONS[1 - binning.DIRECTIONS.index(direction)]
        theirs, other_base = _baseline_input(s, inst, other, trip_id)
        other_evidence = lb.evidence(other_base, None if theirs is None else theirs.cells,
                                     None if theirs is None else theirs.load_fraction, rule, other,
                                     trip_id if theirs is not None else None)
        offsets, _ = cabin_geometry(inst, s)
        findings = lb.find_changes(base, None if mine is None else mine.cells,
                                   None if mine is None else mine.load_fraction, rule, offsets, layout, direction,
                                   trip_id if mine is not None else None, other=other_evidence)
        if not findings:
            return []
        shown = sorted({t for f in findings for t in f.trips})
        fits = [(t, rail_defects.Defect.from_dict(f)) for t, fits_ in s.execute(
            _trip_fits_statement(), {"direction": direction, "trip_ids": shown}) for f in (fits_ or ())] if shown else []
        out = []
        for f in findings:
            # a CUSUM of slow growth may fire with no visit over the level: the newest trip's fit then
            ids = list(f.trips) or ([trip_id] if mine is not None and trip_id is not None else [])
            out.append((_with_trip_fits(f.defect, fits, ids, layout),
                        Firing("+".join(f.rules), f.spreads, list(f.trips), f.visits)))
        return out
    window = max(config.n, CUSUM_WINDOW if cusum_on else 0)
    rows, edges, d = _profiles(s, inst, direction, "rail", window)
    if not rows:
        return []
    active = alarm_rules.evaluate_alarms(d, edges, threshold=config.threshold_n, k=config.k, n=config.n,
                                 cusum_slack=config.cusum_slack_n, cusum_limit=config.cusum_limit_n)
    if not active:
        return []
    firing = np.zeros(edges.size - 1, dtype=bool)
    rules: dict[int, set[str]] = {}
    for a in active:
        firing[a.bin_index] = True
        rules.setdefault(a.bin_index, set()).add(a.rule)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a bin no recent trip visited: NaN
        recent = np.nanmean(d[recent_rows], axis=0)  # the profile the defects' peaks are read on
    recent = np.where(np.isfinite(recent), recent, np.nan_to_num(d[-1]))
    out = []
    recent_fits = [(r.trip_id, rail_defects.Defect.from_dict(x)) for r in rows[recent_rows] for x in (r.defects or ())]
    trip_ids = [r.trip_id for r in rows]
    for defect in rail_defects.find_defects(edges, recent, firing, layout, direction):
        lo = int(np.searchsorted(edges, defect.height_lo + 1e-9)) - 1
        hi = int(np.searchsorted(edges, defect.height_hi - 1e-9))
        fired = set().union(*(rules.get(i, set()) for i in range(lo, hi)))
        span = slice(max(lo, 0), max(hi, lo + 1))
        with np.errstate(invalid="ignore"):
            shown = np.nanmax(np.abs(d[recent_rows, span]), axis=1, initial=0.0) > config.threshold_n
        shown_ids = [t for t, hit in zip(trip_ids[recent_rows], shown) if hit]
        out.append((_with_trip_fits(defect, recent_fits, shown_ids or [trip_ids[-1]], layout),
                    Firing("+".join(sorted(fired)), None, shown_ids)))
    return out


def _with_trip_fits(defect: rail_defects.Defect, fits: list[tuple[int, rail_defects.Defect]], shown_ids: list[int],
                    layout: rail_defects.RailLayout) -> rail_defects.Defect:
    """The defect with the own fits of it of the recent trips that showed it: median height and
    misalignment (the sd combines the fits' median uncertainty with their spread), the rail side if
    they agree. Only those trips: the trips before a joint moved fit what the joint was (a lift's
    background misalignment, within a fraction of a mm), and would pull the median back to it."""
    shown = set(shown_ids)
    mine = [f for trip_id, f in fits if trip_id in shown
            and f.height_lo < defect.height_hi and defect.height_lo < f.height_hi
            and math.copysign(1.0, f.size_n) == math.copysign(1.0, defect.size_n)]
    if not mine:
        return defect
    h = float(np.median([f.height for f in mine]))
    mm = [f.misalignment_mm for f in mine if f.misalignment_mm is not None]
    sd = [f.misalignment_sd_mm for f in mine if f.misalignment_sd_mm is not None]
    sides = {f.rail_side for f in mine}
    notes = sorted({f.fit_note for f in mine if f.fit_note})
    est = float(np.median(mm)) if mm else None
    unc = None
    if mm:
        spread = float(np.std(mm, ddof=1)) if len(mm) > 1 else 0.0
        unc = math.hypot(float(np.median(sd)) if sd else 0.0, spread)
    return dataclasses.replace(defect, height=h, joint=layout.nearest_joint(h), segment=layout.segment(h),
                               misalignment_mm=est, misalignment_sd_mm=unc,
                               rail_side=sides.pop() if len(sides) == 1 else None,
                               fit_note=None if est is not None else (notes[0] if notes else None))


def _rule_text(rule: str, cfg: dict) -> str:
    config = schemas.AlarmConfig(**cfg)
    parts = []
    if config.mode == "baseline":
        if "k_of_n" in rule:
            parts.append(f"over {config.z_threshold:g} baseline spreads in at least {config.k} of the last {config.n} trips")
        if "cusum" in rule:
            parts.append(f"CUSUM over {config.cusum_limit_z:g} spreads")
        if "both_directions" in rule:
            parts.append("half-way to a rule in both directions at the same rail height")
        return " and ".join(parts)
    if "k_of_n" in rule:
        parts.append(f"|deviation| over {config.threshold_n:g} N in at least {config.k} of the last {config.n} trips")
    if "cusum" in rule:
        parts.append(f"CUSUM over limit {config.cusum_limit_n:g} N")
    return " and ".join(parts)


def _seen_range(a: Alarm, offsets: tuple[float, float]) -> tuple[float, float]:
    """The rail heights an alarm covers: its own on rail height; on car height, what its shoe levels saw."""
    if a.height_basis == "rail":
        return a.height_lo_m, a.height_hi_m
    return a.height_lo_m + min(offsets), a.height_hi_m + max(offsets)


def _covers(a: Alarm, defect: rail_defects.Defect, offsets: tuple[float, float], spacing: float) -> bool:
    """Whether the defect is the one an alarm is about: their rail heights overlap, or (an alarm on
    rail height) the defect's peak is within the rail mapping's resolution of the alarm's
    (``rail_defects.mapping_resolution``, ``rail_defects.merge_nearby``)."""
    lo, hi = _seen_range(a, offsets)
    if lo < defect.height_hi and defect.height_lo < hi:
        return True
    return a.height_basis == "rail" and a.height_m is not None and abs(a.height_m - defect.height) < spacing


def _baseline_input(s: Session, inst: Installation, direction: str,
                    trip_id: int | None) -> tuple[baselines.TripCells | None, lb.Baseline]:
    """The trip's cells in ``direction`` (None: it did not travel it) and the direction's baseline on
    their bins: the baseline keeps each bin's recent visits and CUSUM, so only this trip's own
    profile is read."""
    mine = baselines.trip_cells(s, inst, trip_id).get(direction) if trip_id is not None else None
    edges = mine.edges if mine is not None else baselines.installation_edges(inst)
    return mine, baselines.load(s, inst, direction, edges)


def evaluate(s: Session, inst: Installation, trip_id: int) -> list[Alarm]:
    """Raise or update one alarm per rail defect of the installation after trip ``trip_id``; in
    baseline mode, resolve the alarms whose change is gone from the last ``n`` trips (a repair)."""
    cfg = inst.alarm_config
    offsets, layout = cabin_geometry(inst, s)
    per_dir = {d: _direction_defects(s, inst, d, layout, cfg, trip_id) for d in binning.DIRECTIONS}
    spacing = rail_defects.mapping_resolution(offsets, float(inst.bins["width_m"]))
    merged = rail_defects.merge_directions([d for d, _ in per_dir["up"]], [d for d, _ in per_dir["down"]], layout, spacing)
    existing = list(s.scalars(select(Alarm).where(Alarm.installation_id == inst.id, Alarm.status.in_(ACTIVE))
                              .order_by(Alarm.raised_at, Alarm.id)))
    taken: set[int] = set()
    out = []
    for defect in merged:
        parts = [f for d in defect.directions for part, f in per_dir[d] if rail_defects.near(part, defect, spacing)]
        rule = "+".join(sorted({r for f in parts for r in f.rule.split("+")}))
        spreads = max((f.spreads for f in parts if f.spreads is not None), default=None)
        visits = sum(f.visits for f in parts if f.visits is not None) if any(f.visits is not None for f in parts) else None
        shown = sorted({t for f in parts for t in f.trip_ids})
        direction = "both" if len(defect.directions) > 1 else defect.directions[0]
        overlapping = [a for a in existing if a.id not in taken and _covers(a, defect, offsets, spacing)]
        rail_first = sorted(overlapping, key=lambda a: (a.height_basis != "rail", a.raised_at, a.id))
        message = f"{rail_defects.describe_defect(defect)}"
        if spreads is not None:
            message += f", {spreads:.1f} baseline spreads"
        if visits is not None:
            message += f" over {visits} recent passes of its bins"
        message += f": {_rule_text(rule, cfg)}"
        fields = dict(direction=direction, rule=rule, bin_index=defect.peak_bin, height_basis="rail",
                      height_m=defect.height, height_lo_m=defect.height_lo, height_hi_m=defect.height_hi,
                      deviation_n=defect.size_n, joint_m=defect.joint, segment=defect.segment,
                      rail_side=defect.rail_side, misalignment_mm=defect.misalignment_mm,
                      misalignment_sd_mm=defect.misalignment_sd_mm, deviation_spreads=spreads,
                      trip_ids=shown, message=message, last_trip_id=trip_id)
        if rail_first:
            alarm = rail_first[0]
            # The defect's other alarms are the same defect: per-bin alarms raised on car height
            # before, or two raised apart before their places were known to be one (a lobe within
            # a shoe spacing, up and down apart). And one holding the key the alarm takes now
            # (the unresolved-alarm index: direction, rule, peak bin) would fail the update. Resolved
            # first, flushed (emit_alarm does), so the index sees them resolved.
            key = ("rail", direction, rule, defect.peak_bin)
            holder = [a for a in existing if a.id not in taken and a is not alarm and a not in rail_first
                      and (a.height_basis, a.direction, a.rule, a.bin_index) == key]
            for other in rail_first[1:] + holder:
                other.status, other.resolved_at = "resolved", utcnow()
                why = "on rail height" if other.height_basis == "car" else "for the same defect"
                other.message = f"{other.message} [superseded by alarm {alarm.id} {why}]"
                taken.add(other.id)
                notifications.emit_alarm(s, other, "resolved")
            note = maintenance.repair_note(s, alarm.id)
            if note:
                fields["message"] = f"{fields['message']} [{note}]"
            for k, v in fields.items():
                setattr(alarm, k, v)
            taken.add(alarm.id)
            maintenance.record(s, inst, alarm, trip_id)
            notifications.emit_alarm_if_grown(s, alarm)
        else:
            alarm = Alarm(tenant_id=inst.tenant_id, installation_id=inst.id, status="open",
                          raised_by_trip_id=trip_id, **fields)
            s.add(alarm)
            s.flush()
            maintenance.record(s, inst, alarm, trip_id)
            notifications.emit_alarm(s, alarm, "raised")
        maintenance.notify_due(s, inst, alarm)
        out.append(alarm)
    if cfg.get("mode", "baseline") == "baseline":
        _verify_repairs(s, inst, cfg, trip_id)
        for alarm in existing:
            if (alarm.id not in taken and alarm.status in ACTIVE and alarm.height_basis == "rail"
                    and _gone(s, inst, alarm, cfg, trip_id)):
                alarm.status, alarm.resolved_at = "resolved", utcnow()
                alarm.message = f"{alarm.message} [resolved: back within the baseline in the last {cfg['n']} trips]"
                notifications.emit_alarm(s, alarm, "resolved")
    s.flush()
    return out


def _seen_bins(edges: np.ndarray, offsets: tuple[float, float], alarm: Alarm) -> np.ndarray:
    """The car-height bins whose shoe levels see the alarm's rail heights."""
    centres = binning.bin_centres(edges)
    seen = np.zeros(edges.size - 1, dtype=bool)
    for off in offsets:
        seen |= (centres + off >= alarm.height_lo_m) & (centres + off <= alarm.height_hi_m)
    return seen


def _verify_repairs(s: Session, inst: Installation, cfg: dict, trip_id: int) -> None:
    """Judge each maintenance action awaiting its verdict on the trips that started after it: per such
    trip that passed the defect's bins (either direction), whether every visit there is within the
    rule's level of the baseline, which is this lift's normal: what the what-if of the repair expects
    (the twin with that joint realigned). ``maintenance.judge`` turns them into a verdict. Confirmed:
    the alarm is resolved as "repair confirmed" and the bins the action touched relearn (the realigned
    joint's; every bin after lubrication or new liners). Not effective: the alarm stays open, says so."""
    pending = maintenance.verifying(s, inst)
    if not pending:
        return
    config = schemas.AlarmConfig(**cfg)
    offsets, _ = cabin_geometry(inst, s)
    inputs = {d: _baseline_input(s, inst, d, trip_id) for d in binning.DIRECTIONS}
    windows = {}
    for d, (mine, base) in inputs.items():
        z = change = None
        if mine is not None:
            z, change = base.bin_z(mine.cells, mine.load_fraction)
        windows[d] = base.recent_window(max(config.n, maintenance.VERIFY_MAX_TRIPS), z, change, trip_id)
    for action, alarm in pending:
        if alarm.status not in ACTIVE:
            action.status, action.decided_at = "recorded", utcnow()
            action.verdict = f"alarm {alarm.id} was resolved before the trips after the action gave a verdict"
            continue
        worst: dict[int, float] = {}  # trip -> its largest |z| over the defect's bins, either direction
        for d, (mine, base) in inputs.items():
            zs, _, trips = windows[d]
            seen = _seen_bins(base.edges, offsets, alarm)
            for row, col in zip(*np.nonzero((trips >= 0) & seen[None, :] & np.isfinite(zs))):
                t = int(trips[row, col])
                worst[t] = max(worst.get(t, 0.0), abs(float(zs[row, col])))
        after = {t: at for t, at in s.execute(select(Trip.id, Trip.started_at).where(Trip.id.in_(list(worst))))
                 if at >= action.performed_at} if worst else {}
        order = sorted(after, key=lambda t: (after[t], t))[:maintenance.VERIFY_MAX_TRIPS]
        quiet = [worst[t] <= config.z_threshold for t in order]
        action.trips_judged = len(quiet)
        verdict = maintenance.judge(quiet)
        if verdict is None:
            continue
        action.status, action.decided_at = verdict, utcnow()
        what = f"{action.kind.replace('_', ' ')} #{action.id} of {action.performed_at:%Y-%m-%d %H:%M}"
        if verdict == "confirmed":
            action.verdict = (f"repair confirmed: {quiet.count(True)} of {len(quiet)} trips after it within "
                              f"{config.z_threshold:g} baseline spreads at the defect")
            alarm.status, alarm.resolved_at = "resolved", utcnow()
            alarm.message = f"{alarm.message} [repair confirmed: {what}, {len(quiet)} trips]"
            notifications.emit_alarm(s, alarm, "resolved")
            if action.kind == "realign":
                baselines.forget_bins(s, inst, {d: _seen_bins(inputs[d][1].edges, offsets, alarm)
                                                for d in binning.DIRECTIONS})
            else:
                baselines.reset(s, inst)
        else:
            action.verdict = (f"repair not effective: {quiet.count(False)} of {len(quiet)} trips after it still "
                              f"over {config.z_threshold:g} baseline spreads at the defect")
            alarm.message = f"{alarm.message} [{maintenance.repair_note(s, alarm.id)}]"
            notifications.emit_alarm(s, alarm, "updated")


def _gone(s: Session, inst: Installation, alarm: Alarm, cfg: dict, trip_id: int) -> bool:
    """In each direction the alarm covers, the last n visits of the car bins whose shoe levels see the
    alarm's rail heights (this trip's included) are all within the rule's level, and some bin there
    has had n visits (a repaired joint): the change is gone."""
    config = schemas.AlarmConfig(**cfg)
    offsets, _ = cabin_geometry(inst, s)
    directions = binning.DIRECTIONS if alarm.direction == "both" else (alarm.direction,)
    for direction in directions:
        mine, base = _baseline_input(s, inst, direction, trip_id)
        edges = base.edges
        z = change = None
        if mine is not None:
            z, change = base.bin_z(mine.cells, mine.load_fraction)
        window, _, _ = base.recent_window(config.n, z, change, trip_id)
        visits = window[:, _seen_bins(edges, offsets, alarm)]
        if not np.any(np.isfinite(visits).all(axis=0)) or np.nanmax(np.abs(visits)) > config.z_threshold:
            return False
    return True


def list_(s: Session, who: Principal, installation_id: int | None = None, status: str | None = None,
          limit: int = 100) -> list[Alarm]:
    q = select(Alarm).where(Alarm.tenant_id == who.tenant_id)
    if installation_id is not None:
        installations.get(s, who, installation_id)
        q = q.where(Alarm.installation_id == installation_id)
    elif who.installation_id is not None:
        q = q.where(Alarm.installation_id == who.installation_id)
    if status is not None:
        q = q.where(Alarm.status == status)
    return list(s.scalars(q.order_by(Alarm.raised_at.desc(), Alarm.id.desc()).limit(limit)))


def get(s: Session, who: Principal, alarm_id: int) -> Alarm:
    a = s.scalar(select(Alarm).where(Alarm.id == alarm_id, Alarm.tenant_id == who.tenant_id))
    if a is None or not who.can_see_installation(a.installation_id):
        raise NotFound(f"alarm {alarm_id} not found")
    return a


def transition(s: Session, who: Principal, alarm_id: int, action: str) -> Alarm:
    a = get(s, who, alarm_id)
    now = utcnow()
    if action == "acknowledge":
        if a.status != "open":
            raise Invalid(f"alarm {alarm_id} is {a.status}; only open alarms can be acknowledged")
        a.status, a.acknowledged_at = "acknowledged", now
    elif action == "resolve":
        if a.status == "resolved":
            raise Invalid(f"alarm {alarm_id} is already resolved")
        a.status, a.resolved_at = "resolved", now
        notifications.emit_alarm(s, a, "resolved")
    else:  # pragma: no cover - routes only pass the two
        raise Invalid(f"unknown alarm action {action!r}")
    audit.record(s, who, action, "alarm", a.id, {"status": a.status})  # the API's and the dashboard's alike
    s.flush()
    return a


MIGRATED_NOTE = "mapped after an upgrade: the size in mm was not fitted (needs the twin); re-run the trip's job for it"


def map_unmapped_profiles(s: Session) -> int:
    """Give every car-height profile stored before rail-height profiles existed (a database upgraded
    from revision 0001) its rail-height row, as the trip job maps a new trip's, with the trip's
    defects at the installation's threshold; their size in mm needs the twin and the raw trip, so it
    is left out (re-run a trip's job for it). ``liftmon migrate`` and ``serve`` run this after the
    migrations: the migration itself imports no live code (issue 22), and this is derived data.
    Idempotent; returns the number of rows added (the caller commits)."""
    import logging

    log = logging.getLogger("app.migrate")
    car = [p for p in s.scalars(select(TripProfile).where(TripProfile.height_basis == "car").order_by(TripProfile.id))
           if p.direction in binning.DIRECTIONS]
    mapped = {(t, d) for t, d in s.execute(select(TripProfile.trip_id, TripProfile.direction)
                                           .where(TripProfile.height_basis == "rail"))}
    added = 0
    for p in car:
        if (p.trip_id, p.direction) in mapped:
            continue
        inst = s.get(Installation, p.installation_id)
        if inst is None:
            continue
        try:
            offsets, layout = cabin_geometry(inst)
            dev = np.array([np.nan if x is None else x for x in p.deviation], dtype=float)
            threshold = float((inst.alarm_config or {}).get("threshold_n") or 10.0)
            profile, defects = rail_defects.locate_on_rail(np.asarray(p.bin_edges, float), dev, offsets, layout,
                                                           p.direction, threshold)
        except (KeyError, TypeError, ValueError) as exc:  # no shoe geometry, bins of varying width, ...
            log.warning("trip profile %s: not mapped onto rail height (%s)", p.id, exc)
            continue
        r = profile.to_dict()
        s.add(TripProfile(
            tenant_id=p.tenant_id, installation_id=p.installation_id, trip_id=p.trip_id, direction=p.direction,
            height_basis="rail", started_at=p.started_at, bin_edges=r["bin_edges"],
            counts=[int(math.ceil(c - 1e-9)) for c in r["coverage"]], estimated=None, twin=None,
            deviation=r["deviation"], measured=None,
            defects=[dataclasses.replace(d, fit_note=MIGRATED_NOTE).to_dict() for d in defects],
            meta={**(p.meta or {}), "shoe_offsets": r["shoe_offsets"], "fit_rms": r["fit_rms"],
                  "mapped_after_upgrade": True}))
        added += 1
    if added:
        s.flush()
        log.info("%d stored trip profile(s) mapped onto rail height", added)
    return added
