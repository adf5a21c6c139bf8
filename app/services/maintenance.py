"""Maintenance: each rail defect's growth and due date, and the fleet's plan of visits.

Every trip that shows an alarm's defect sizes it (its own twin fit, stored with its rail profile); the
trip job records that size on the alarm (:class:`app.models.DefectObservation`) inside its results
transaction and refits the alarm's growth forecast (``liftcore.monitoring.forecast``) on the whole series,
in days of the trips' own start times, against the installation's maintenance limit
(``AlarmConfig.maintenance_limit_mm``). The alarm then carries its growth model, rate, due date and the
date's interval; the plan (:func:`plan`) is a query over those, ordered by due date.

The "alarm.due" webhook event is emitted once per alarm: in the transaction that first finds its due
date within the installation's ``plan_horizon_days`` (``due_notified_at`` records it; the outbox makes
the emission exactly as durable as the forecast it reports).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import schemas
from app.models import Alarm, DefectObservation, Installation, MaintenanceAction, Trip, TripProfile, utcnow
from app.services import baselines, installations, notifications
from app.services.tenants import Principal
from liftcore.monitoring import coverage, rail_defects, template_fit
from liftcore.monitoring import forecast as growth

DAY_S = 86400.0
ACTIVE = ("open", "acknowledged")


def _trip_sizes(s: Session, inst: Installation, alarm: Alarm, trip_ids: list[int]) -> list[DefectObservation]:
    """The trips' own sizes of the alarm's defect: per trip, its rail-profile fits (either direction) that
    overlap the alarm's rail heights with the same sign and have a size, each refitted on the trip's
    deviation as at the baseline's mean load where a baseline is learned (:func:`_at_mean_load`,
    ``template_fit.size_on``; the raw fit else), combined by inverse variance."""
    if not trip_ids:
        return []
    rows = s.execute(select(TripProfile.trip_id, TripProfile.direction, TripProfile.defects, Trip.started_at,
                            Trip.load_kg)
                     .join(Trip, Trip.id == TripProfile.trip_id)
                     .where(TripProfile.trip_id.in_(trip_ids), TripProfile.height_basis == "rail",
                            TripProfile.installation_id == inst.id))
    sizes: dict[int, list[tuple[float, float | None]]] = {}
    when: dict[int, tuple[dt.datetime, float | None]] = {}
    sign = math.copysign(1.0, alarm.deviation_n)
    for trip_id, direction, fits, started_at, load_kg in rows:
        change = None
        for raw in fits or ():
            f = rail_defects.Defect.from_dict(raw)
            if (f.misalignment_mm is None or math.copysign(1.0, f.size_n) != sign
                    or not (f.height_lo < alarm.height_hi_m and alarm.height_lo_m < f.height_hi)):
                continue
            if change is None:
                change = _at_mean_load(s, inst, trip_id, direction)
            refit_ = template_fit.size_on(f.template_bin, f.template, change) if change is not None else None
            sizes.setdefault(trip_id, []).append(refit_ or (f.misalignment_mm, f.misalignment_sd_mm))
            when[trip_id] = (started_at, baselines.load_fraction(inst, load_kg))
    out = []
    for trip_id, vals in sizes.items():
        mm = np.array([v for v, _ in vals])
        sd = np.array([e if e is not None and e > 0 else np.nan for _, e in vals])
        if np.all(np.isfinite(sd)):
            w = 1.0 / sd ** 2
            value, unc = float(np.sum(w * mm) / np.sum(w)), float(1.0 / math.sqrt(np.sum(w)))
        else:
            value, unc = float(np.mean(mm)), None
        started_at, load = when[trip_id]
        out.append(DefectObservation(tenant_id=inst.tenant_id, alarm_id=alarm.id, trip_id=trip_id,
                                     observed_at=started_at, misalignment_mm=value, misalignment_sd_mm=unc,
                                     load_fraction=load))
    return out


def _at_mean_load(s: Session, inst: Installation, trip_id: int, direction: str) -> np.ndarray | None:
    """The trip's deviation per car-height bin in ``direction`` as at the baseline's mean load: less
    the learned load slope and the trip's level, with the lift's normal profile (its centre) kept, so
    a size read from it is the joint's whole misalignment (what the limit is about), not only its
    change since the baseline was learned. None without a learned baseline there."""
    mine = baselines.trip_cells(s, inst, trip_id).get(direction)
    if mine is None:
        return None
    base = baselines.load(s, inst, direction, mine.edges)
    if not base.learned.any():
        return None
    assert base.slope is not None  # Baseline.__post_init__ fills it
    x = 0.5 if mine.load_fraction is None or not math.isfinite(mine.load_fraction) else float(mine.load_fraction)
    level = float(base.level(mine.cells, mine.load_fraction))
    adjusted = np.asarray(mine.cells, dtype=float) - np.nan_to_num(base.slope) * (x - 0.5) - level
    return coverage.bin_values(adjusted, base.n_bins)


def record(s: Session, inst: Installation, alarm: Alarm, trip_id: int | None) -> None:
    """After a trip raised or updated ``alarm``: store the sizes of the trips that showed it (this one
    and, when it was just raised, the recent ones it rests on) and refit its forecast."""
    s.flush()  # the alarm's id
    wanted = sorted({int(t) for t in (alarm.trip_ids or [])} | ({int(trip_id)} if trip_id is not None else set()))
    seen = set(s.scalars(select(DefectObservation.trip_id).where(DefectObservation.alarm_id == alarm.id)))
    s.add_all(_trip_sizes(s, inst, alarm, [t for t in wanted if t not in seen]))
    s.flush()
    # the alarm's size: the recent trips' sizes as at the baseline's mean load (the raw fits' median it
    # was given by the rules carries the lift's own load-dependent profile with it)
    recent = refit(s, inst, alarm)[-schemas.AlarmConfig(**(inst.alarm_config or {})).n:]
    if recent:
        mm = [o.misalignment_mm for o in recent]
        sd = [o.misalignment_sd_mm for o in recent if o.misalignment_sd_mm is not None]
        alarm.misalignment_mm = float(np.median(mm))
        alarm.misalignment_sd_mm = math.hypot(float(np.median(sd)) if sd else 0.0,
                                              float(np.std(mm, ddof=1)) if len(mm) > 1 else 0.0)


def _days(t: dt.datetime, t0: dt.datetime) -> float:
    return (t - t0).total_seconds() / DAY_S


def refit(s: Session, inst: Installation, alarm: Alarm) -> list[DefectObservation]:
    """The alarm's forecast from its observations (cleared when it has none); returns them, oldest first."""
    config = schemas.AlarmConfig(**(inst.alarm_config or {}))
    obs = list(s.scalars(select(DefectObservation).where(DefectObservation.alarm_id == alarm.id)
                         .order_by(DefectObservation.observed_at, DefectObservation.id)))
    alarm.maintenance_limit_mm = config.maintenance_limit_mm
    if not obs:
        alarm.growth_model = alarm.growth_mm_per_day = alarm.due_at = alarm.due_lo_at = alarm.due_hi_at = None
        alarm.forecast_note = "no trip has sized this defect yet (its size is withheld or not fitted)"
        return obs
    t0 = obs[0].observed_at
    f = growth.forecast([_days(o.observed_at, t0) for o in obs], [o.misalignment_mm for o in obs],
                        config.maintenance_limit_mm, sd_mm=[o.misalignment_sd_mm if o.misalignment_sd_mm
                                                            is not None else np.nan for o in obs],
                        load=[o.load_fraction if o.load_fraction is not None else np.nan for o in obs])

    def at(days: float | None) -> dt.datetime | None:
        return None if days is None else t0 + dt.timedelta(days=days)

    alarm.growth_model = f.model
    alarm.growth_mm_per_day = f.rate_mm
    alarm.due_at, alarm.due_lo_at, alarm.due_hi_at = at(f.due), at(f.due_lo), at(f.due_hi)
    alarm.forecast_note = (f"{f.note} ({f.size_mm:.2f} ± {f.size_sd_mm:.2f} mm now, "
                           f"{f.n_observations} sized trips)")
    return obs


def update_installation(s: Session, who: Principal, installation_id: int,
                        body: schemas.InstallationUpdate) -> Installation:
    """``installations.update``, then the active alarms' forecasts refitted when the maintenance limit
    changed (their due dates are for the old one until then)."""
    before = schemas.AlarmConfig(**(installations.get(s, who, installation_id).alarm_config or {}))
    inst = installations.update(s, who, installation_id, body)
    if schemas.AlarmConfig(**(inst.alarm_config or {})).maintenance_limit_mm != before.maintenance_limit_mm:
        refit_active(s, inst)
    return inst


def refit_active(s: Session, inst: Installation) -> int:
    """Refit the forecasts of the installation's active alarms (its maintenance limit changed)."""
    alarms = list(s.scalars(select(Alarm).where(Alarm.installation_id == inst.id, Alarm.status.in_(ACTIVE))))
    for alarm in alarms:
        refit(s, inst, alarm)
        notify_due(s, inst, alarm)
    return len(alarms)


def notify_due(s: Session, inst: Installation, alarm: Alarm, now: dt.datetime | None = None) -> bool:
    """The "alarm.due" event, once per alarm, when its due date is within the installation's horizon
    (after the alarm's own raised/updated event, so a receiver sees them in that order)."""
    config = schemas.AlarmConfig(**(inst.alarm_config or {}))
    now = now or utcnow()
    if (alarm.due_at is None or alarm.due_notified_at is not None or alarm.status not in ACTIVE
            or alarm.due_at > now + dt.timedelta(days=config.plan_horizon_days)):
        return False
    alarm.due_notified_at = now
    notifications.emit_alarm(s, alarm, "due")
    return True


# -- the plan -------------------------------------------------------------------------------------------

HORIZON_UNITS = {"d": 1.0, "w": 7.0, "h": 1.0 / 24}


def parse_horizon(text: str) -> dt.timedelta:
    """``30d``, ``2w``, ``12h`` or a number of days."""
    raw = text.strip().lower()
    unit = raw[-1:] if raw[-1:] in HORIZON_UNITS else "d"
    number = raw[:-1] if raw[-1:] in HORIZON_UNITS else raw
    try:
        value = float(number)
    except ValueError:
        raise ValueError(f"horizon {text!r}: give a number of days, weeks or hours, e.g. 30d, 2w, 12h") from None
    if not (math.isfinite(value) and 0 < value * HORIZON_UNITS[unit] <= 3650):
        raise ValueError(f"horizon {text!r}: must be more than 0 and at most 3650 days")
    return dt.timedelta(days=value * HORIZON_UNITS[unit])


@dataclasses.dataclass
class PlanVisit:
    installation: Installation
    due_at: dt.datetime
    alarms: list[Alarm]


def plan(s: Session, who: Principal, horizon: dt.timedelta, now: dt.datetime | None = None) -> list[PlanVisit]:
    """The tenant's installations with a defect due within ``horizon`` of now (overdue included), earliest
    due first; each with its active alarms that have a due date, earliest first."""
    now = now or utcnow()
    rows = s.execute(select(Alarm, Installation).join(Installation, Installation.id == Alarm.installation_id)
                     .where(Alarm.tenant_id == who.tenant_id, Installation.tenant_id == who.tenant_id,
                            Alarm.status.in_(ACTIVE),
                            Alarm.due_at.is_not(None), Alarm.due_at <= now + horizon)
                     .order_by(Alarm.due_at, Alarm.id))
    visits: dict[int, PlanVisit] = {}
    for alarm, inst in rows:
        assert alarm.due_at is not None  # the query's condition
        v = visits.setdefault(inst.id, PlanVisit(inst, alarm.due_at, []))
        v.alarms.append(alarm)
    return sorted(visits.values(), key=lambda v: (v.due_at, v.installation.id))


def rail_text(alarm: Alarm) -> str:
    return alarm.rail_side or "undetermined"


def counterweight_mirror(inst: Installation, height_m: float) -> float:
    """Where the counterweight's guides are while the car's are at ``height_m``: the two bodies' heights
    add up to the travel's lowest plus highest landing (the twin's geometry, ``H_sum``, either roping)."""
    m = baselines.lift_params(inst).motion
    return float(m.lowest + m.highest - height_m)


def plan_public(visits: list[PlanVisit], horizon: dt.timedelta, now: dt.datetime | None = None) -> schemas.Plan:
    now = now or utcnow()
    out = []
    for v in visits:
        defects = []
        for a in v.alarms:
            cw = counterweight_mirror(v.installation, a.height_m)
            assert a.due_at is not None  # plan() selects alarms with a due date
            rail = rail_text(a)
            where = f"{a.height_m:.2f} m" + (f" (joint at {a.joint_m:.2f} m)" if a.joint_m is not None else "")
            side = "" if a.rail_side is None else f" on the {a.rail_side} rail"
            defects.append(schemas.PlanDefect(
                alarm_id=a.id, height_m=a.height_m, joint_m=a.joint_m, rail=rail, misalignment_mm=a.misalignment_mm,
                misalignment_sd_mm=a.misalignment_sd_mm, growth_model=a.growth_model,
                growth_mm_per_day=a.growth_mm_per_day, due_at=a.due_at, due_lo_at=a.due_lo_at, due_hi_at=a.due_hi_at,
                overdue=a.due_at <= now, counterweight_height_m=round(cw, 2),
                action=f"realign the cabin rail joint at {where}{side}" + ("" if a.rail_side else "; check both rails")
                       + f"; if the cabin rails are straight there, check the counterweight rails at {cw:.2f} m",
                whatif_action=f"realign:{a.joint_m if a.joint_m is not None else a.height_m:.3f}"
                              + (f":{a.rail_side}" if a.rail_side else "")))
        out.append(schemas.PlanVisit(installation_id=v.installation.id, installation=v.installation.name,
                                     due_at=v.due_at, defects=defects))
    return schemas.Plan(generated_at=now, horizon_days=horizon.total_seconds() / DAY_S, visits=out)


PLAN_CSV_COLUMNS = ("installation_id", "installation", "alarm_id", "due_at", "due_lo_at", "due_hi_at", "overdue",
                    "height_m", "joint_m", "rail", "misalignment_mm", "misalignment_sd_mm", "growth_model",
                    "growth_mm_per_day", "counterweight_height_m", "action")


def plan_csv(p: schemas.Plan) -> str:
    """One row per defect, in the plan's order."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(PLAN_CSV_COLUMNS)
    for v in p.visits:
        for d in v.defects:
            row = {"installation_id": v.installation_id, "installation": v.installation, **d.model_dump()}
            w.writerow(["" if row[c] is None else (row[c].isoformat() if isinstance(row[c], dt.datetime) else row[c])
                        for c in PLAN_CSV_COLUMNS])
    return buf.getvalue()


def plan_ical(p: schemas.Plan, host: str = "liftmon") -> bytes:
    """One all-day VEVENT per installation to visit, on its earliest due date (overdue: on the plan's
    day), listing its defects; the UID is stable per installation and due defects, so a calendar that
    subscribes updates the event instead of adding one per download."""
    import icalendar

    cal = icalendar.Calendar()
    cal.add("prodid", "-//liftmon//maintenance plan//EN")
    cal.add("version", "2.0")
    cal.add("x-wr-calname", "liftmon maintenance plan")
    for v in p.visits:
        day = max(v.due_at, p.generated_at).date()
        event = icalendar.Event()
        ids = "-".join(str(d.alarm_id) for d in v.defects)
        event.add("uid", f"plan-{v.installation_id}-{ids}@{host}")
        event.add("dtstamp", p.generated_at)
        event.add("dtstart", day)
        event.add("dtend", day + dt.timedelta(days=1))
        worst = max((d.misalignment_mm or 0.0) for d in v.defects)
        event.add("summary", f"Realign rail joint{'s' if len(v.defects) > 1 else ''}: {v.installation}"
                             f" ({len(v.defects)} defect{'s' if len(v.defects) > 1 else ''}, up to {worst:.2f} mm)")
        lines = []
        for d in v.defects:
            due = "overdue since" if d.overdue else "due"
            size = f"{d.misalignment_mm:.2f} mm" if d.misalignment_mm is not None else "size withheld"
            lines.append(f"- {d.action}: {size}, {d.growth_model or 'unknown'} growth, {due} {d.due_at:%Y-%m-%d}")
        event.add("description", "\n".join(lines))
        event.add("categories", ["liftmon", "maintenance"])
        cal.add_component(event)
    return cal.to_ical()


def sizes(s: Session, alarm: Alarm) -> list[DefectObservation]:
    """The alarm's growth series, oldest first (the caller has checked the alarm is the tenant's)."""
    return list(s.scalars(select(DefectObservation).where(DefectObservation.alarm_id == alarm.id,
                                                          DefectObservation.tenant_id == alarm.tenant_id)
                          .order_by(DefectObservation.observed_at, DefectObservation.id)))


# -- maintenance actions and their verification -----------------------------------------------------------

#: post-action trips over the defect's bins a verdict waits for: all quiet at this many confirms the repair,
#: this many loud means it did not take; mixed, it waits for ``VERIFY_MAX_TRIPS`` and lets the majority say
VERIFY_TRIPS = 3
VERIFY_MAX_TRIPS = 5


def _alarm_at(s: Session, inst: Installation, height: float) -> Alarm | None:
    """The installation's active rail alarm whose defect is at ``height`` (within a bracket's half-span,
    the reach of one joint's response), the nearest one."""
    reach = float(baselines.lift_params(inst, s).cabin_rails.bracket_half_span)
    near = [a for a in s.scalars(select(Alarm).where(Alarm.installation_id == inst.id, Alarm.status.in_(ACTIVE),
                                                     Alarm.height_basis == "rail"))
            if a.height_lo_m - reach <= height <= a.height_hi_m + reach]
    return min(near, key=lambda a: abs(a.height_m - height)) if near else None


def record_action(s: Session, who: Principal, installation_id: int,
                  body: schemas.MaintenanceActionCreate) -> MaintenanceAction:
    """Record what a technician did; an action on an alarm's defect is verified by the trips after it."""
    from app.core.errors import Invalid
    from app.services import audit

    inst = installations.get(s, who, installation_id)
    alarm = None
    if body.alarm_id is not None:
        alarm = s.scalar(select(Alarm).where(Alarm.id == body.alarm_id, Alarm.tenant_id == who.tenant_id,
                                             Alarm.installation_id == inst.id))
        if alarm is None:
            raise Invalid(f"alarm_id: installation {inst.id} has no alarm {body.alarm_id}",
                          [{"channel": "alarm_id", "row": None, "message": "no such alarm on this installation"}])
        if alarm.status not in ACTIVE:
            raise Invalid(f"alarm_id: alarm {alarm.id} is {alarm.status}: there is nothing left to verify",
                          [{"channel": "alarm_id", "row": None, "message": f"alarm is {alarm.status}"}])
    elif body.kind == "realign" and body.height_m is not None:
        alarm = _alarm_at(s, inst, body.height_m)
    height = body.height_m
    if body.kind == "realign" and height is None and alarm is not None:
        height = alarm.joint_m if alarm.joint_m is not None else alarm.height_m
    rail = body.rail or (alarm.rail_side if alarm is not None and body.kind == "realign" else None)
    pending = None if alarm is None else s.scalar(select(MaintenanceAction.id).where(
        MaintenanceAction.alarm_id == alarm.id, MaintenanceAction.status == "verifying").limit(1))
    if alarm is not None and pending is not None:
        raise Invalid(f"alarm {alarm.id} already has a repair being verified (action {pending}); wait for its verdict",
                      [{"channel": "alarm_id", "row": None, "message": "a repair of it is being verified"}])
    action = MaintenanceAction(tenant_id=inst.tenant_id, installation_id=inst.id,
                               alarm_id=alarm.id if alarm is not None else None, kind=body.kind, height_m=height,
                               rail=rail, note=body.note, performed_at=body.performed_at or utcnow(),
                               recorded_by=who.key_id, status="verifying" if alarm is not None else "recorded",
                               trips_judged=0)
    s.add(action)
    if alarm is None and body.kind != "realign":
        baselines.reset(s, inst)  # the whole rail's friction changed: every bin learns it anew
    s.flush()
    audit.record(s, who, "maintenance", "installation", inst.id,
                 {"action": action.id, "kind": action.kind, "height_m": height, "rail": rail, "alarm_id": action.alarm_id})
    return action


def list_actions(s: Session, who: Principal, installation_id: int, limit: int = 100) -> list[MaintenanceAction]:
    inst = installations.get(s, who, installation_id)
    return list(s.scalars(select(MaintenanceAction).where(MaintenanceAction.installation_id == inst.id,
                                                          MaintenanceAction.tenant_id == who.tenant_id)
                          .order_by(MaintenanceAction.performed_at.desc(), MaintenanceAction.id.desc()).limit(limit)))


def verifying(s: Session, inst: Installation) -> list[tuple[MaintenanceAction, Alarm]]:
    """The installation's actions awaiting their verdict, with their (active) alarms."""
    rows = s.execute(select(MaintenanceAction, Alarm).join(Alarm, Alarm.id == MaintenanceAction.alarm_id)
                     .where(MaintenanceAction.installation_id == inst.id, MaintenanceAction.status == "verifying"))
    return [(a, alarm) for a, alarm in rows]


def repair_note(s: Session, alarm_id: int) -> str | None:
    """What the alarm's message keeps saying once a repair of it was found not effective."""
    a = s.scalar(select(MaintenanceAction).where(MaintenanceAction.alarm_id == alarm_id,
                                                 MaintenanceAction.status == "not_effective")
                 .order_by(MaintenanceAction.decided_at.desc(), MaintenanceAction.id.desc()).limit(1))
    return None if a is None else f"repair not effective: {a.kind.replace('_', ' ')} #{a.id} of {a.performed_at:%Y-%m-%d %H:%M}"


def judge(quiet: list[bool]) -> str | None:
    """The verdict on an action from its post-action trips over the defect (True: within the baseline
    there): "confirmed", "not_effective" or None (wait)."""
    n, loud = len(quiet), quiet.count(False)
    if n >= VERIFY_TRIPS and loud == 0:
        return "confirmed"
    if loud >= VERIFY_TRIPS or (n >= VERIFY_MAX_TRIPS and loud > n // 2):
        return "not_effective"
    if n >= VERIFY_MAX_TRIPS:
        return "confirmed"
    return None


def growth_curve(s: Session, inst: Installation, alarm: Alarm, points: int = 60) -> dict | None:
    """For the installation page's figure: the alarm's sizes per trip and its forecast drawn from its
    first sized trip to past its due date (or as far ahead again as the series is long), with the limit."""
    obs = sizes(s, alarm)
    if not obs:
        return None
    config = schemas.AlarmConfig(**(inst.alarm_config or {}))
    t0 = obs[0].observed_at
    days = [_days(o.observed_at, t0) for o in obs]
    fits = growth.fit_growth(days, [o.misalignment_mm for o in obs],
                             [o.misalignment_sd_mm if o.misalignment_sd_mm is not None else np.nan for o in obs],
                             [o.load_fraction if o.load_fraction is not None else np.nan for o in obs])
    fit = fits[0]
    end = max(days[-1] * 2 - days[0], days[-1] + 1.0)
    if alarm.due_at is not None:
        end = max(end, min(_days(alarm.due_at, t0) * 1.1, days[-1] + 365.0))
    grid = np.linspace(days[0], end, points)
    return {"alarm_id": alarm.id, "height_m": alarm.height_m, "limit_mm": config.maintenance_limit_mm,
            "t": [o.observed_at for o in obs], "mm": [o.misalignment_mm for o in obs],
            "sd": [o.misalignment_sd_mm for o in obs], "model": fit.model,
            "curve_t": [t0 + dt.timedelta(days=float(d)) for d in grid],
            "curve_mm": [float(v) for v in fit.size_at(grid)],
            "due_at": alarm.due_at, "due_lo_at": alarm.due_lo_at, "due_hi_at": alarm.due_hi_at}
