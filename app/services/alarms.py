"""Alarms: raised by the trip job (inside its results transaction) when a height bin's deviation
persists over the recent trips of one direction; acknowledged and resolved by people."""

from __future__ import annotations

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import Invalid, NotFound
from app.models import Alarm, Installation, TripProfile, utcnow
from app.services import installations, notifications
from app.services.tenants import Principal
from liftcore import kpi

CUSUM_WINDOW = 50  # trips the CUSUM looks back over (the k-of-n rule needs only n)


def evaluate(s: Session, inst: Installation, direction: str, trip_id: int) -> list[Alarm]:
    cfg = inst.alarm_config
    window = max(int(cfg["n"]), CUSUM_WINDOW if cfg.get("cusum_limit_n") else 0)
    rows = list(s.execute(select(TripProfile.deviation, TripProfile.bin_edges)
                          .where(TripProfile.installation_id == inst.id, TripProfile.direction == direction)
                          .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(window)))
    if not rows:
        return []
    edges = np.asarray(rows[0].bin_edges, dtype=float)
    # Profiles computed on other bins (the installation's bins were changed) cannot be compared.
    devs = [r.deviation for r in reversed(rows) if len(r.bin_edges) == edges.size]
    d = np.array([[np.nan if x is None else x for x in dev] for dev in devs], dtype=float)
    active = kpi.evaluate_alarms(d, edges, threshold=cfg["threshold_n"], k=cfg["k"], n=cfg["n"],
                                 cusum_slack=cfg.get("cusum_slack_n"), cusum_limit=cfg.get("cusum_limit_n"))
    out = []
    for a in active:
        existing = s.scalar(select(Alarm).where(
            Alarm.installation_id == inst.id, Alarm.direction == direction, Alarm.rule == a.rule,
            Alarm.bin_index == a.bin_index, Alarm.status.in_(("open", "acknowledged"))))
        dev = a.deviation if np.isfinite(a.deviation) else 0.0
        if existing is not None:
            existing.last_trip_id, existing.deviation_n = trip_id, dev
            notifications.emit_alarm_if_grown(s, existing)
            out.append(existing)
            continue
        what = (f"|deviation| over {cfg['threshold_n']:g} N in {int(a.statistic)} of the last {cfg['n']} trips"
                if a.rule == "k_of_n" else f"CUSUM {a.statistic:.1f} N over limit {cfg['cusum_limit_n']:g} N")
        alarm = Alarm(tenant_id=inst.tenant_id, installation_id=inst.id, direction=direction, rule=a.rule,
                      bin_index=a.bin_index, height_m=a.height, height_lo_m=a.height_lo, height_hi_m=a.height_hi,
                      deviation_n=dev, status="open", raised_by_trip_id=trip_id, last_trip_id=trip_id,
                      message=f"{direction} at {a.height:.2f} m ({a.height_lo:.2f}-{a.height_hi:.2f} m): {what}; "
                              f"latest deviation {dev:+.1f} N")
        s.add(alarm)
        notifications.emit_alarm(s, alarm, "raised")
        out.append(alarm)
    s.flush()
    return out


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
    s.flush()
    return a
