"""Each installation's learned deviation baseline per direction (``liftcore.baseline``), on the
car-height bins of its profiles (see ``app.services.alarms`` for why): read by the alarm rules, updated by every trip job after the alarms
were evaluated (so a trip is judged against the baseline *before* it), reset or relearned by an admin.
"""

from __future__ import annotations

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app import schemas
from app.models import DeviationBaseline, Installation, Trip, TripProfile, utcnow
from app.services import installations
from app.services.tenants import Principal
from liftcore import baseline as lb
from liftcore import kpi


def rule_of(inst: Installation) -> lb.BaselineRule:
    return schemas.AlarmConfig(**inst.alarm_config).baseline_rule()


def rated_load(inst: Installation) -> float:
    from liftcore.physics.params import preset

    return float(preset(inst.preset).with_overrides(inst.overrides or {}).motion.rated_load)


def load_fraction(inst: Installation, load_kg: float | None, rated: float | None = None) -> float | None:
    """The trip's load as a fraction of rated (the baseline's load axis); None when not known."""
    if load_kg is None:
        return None
    return float(load_kg) / (rated or rated_load(inst))


def _row(s: Session, inst: Installation, direction: str) -> DeviationBaseline | None:
    return s.scalar(select(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id,
                                                    DeviationBaseline.direction == direction))


def _load_row(s: Session, inst: Installation, direction: str, edges) -> tuple[DeviationBaseline | None, lb.Baseline]:
    # The alarm rules and the update read the same baseline in one transaction: read and decode it once.
    cache = s.info.setdefault("liftmon_baselines", {})
    key = (inst.id, direction)
    if key in cache:
        row, b = cache[key]
    else:
        row = _row(s, inst, direction)
        b = lb.Baseline.from_dict(row.state) if row is not None else None
        cache[key] = (row, b)
    edges = np.asarray(edges, dtype=float)
    if b is not None and b.edges.shape == edges.shape and np.allclose(b.edges, edges):
        return row, b
    return row, lb.empty(edges)


def load(s: Session, inst: Installation, direction: str, edges) -> lb.Baseline:
    """The direction's baseline on ``edges``; an empty one (learning) when there is none yet or the
    installation's bins changed since."""
    return _load_row(s, inst, direction, edges)[1]


def _deviation(values) -> np.ndarray:
    return np.array([np.nan if x is None else x for x in values], dtype=float)


def _store(s: Session, inst: Installation, direction: str, b: lb.Baseline, trips: int,
           trip_id: int | None, row: DeviationBaseline | None = None) -> None:
    if row is None:
        row = DeviationBaseline(tenant_id=inst.tenant_id, installation_id=inst.id, direction=direction)
        s.add(row)
    row.state, row.trips, row.last_trip_id, row.updated_at = b.to_dict(), trips, trip_id, utcnow()
    s.info.setdefault("liftmon_baselines", {})[(inst.id, direction)] = (row, b)


def update_after_trip(s: Session, inst: Installation, trip_id: int) -> None:
    """Fold the trip's car-height deviation into each direction's baseline."""
    rule = rule_of(inst)
    with s.no_autoflush:  # two reads, one write per direction: nothing to flush in between
        x = load_fraction(inst, s.scalar(select(Trip.load_kg).where(Trip.id == trip_id)))
        rows = list(s.execute(select(TripProfile.direction, TripProfile.bin_edges, TripProfile.deviation)
                              .where(TripProfile.trip_id == trip_id, TripProfile.height_basis == "car")))
        for direction, edges, deviation in rows:
            current, b = _load_row(s, inst, direction, edges)
            if current is not None and current.last_trip_id == trip_id:
                continue  # the same trip analysed again (a retried job): learned once
            trips = (current.trips if current is not None and b.count.any() else 0) + 1
            _store(s, inst, direction, lb.update(b, _deviation(deviation), rule, x), trips, trip_id, current)
    s.flush()
    s.info.pop("liftmon_baselines", None)  # the cache serves one trip's evaluation and update only


def reset(s: Session, who: Principal, installation_id: int) -> Installation:
    """Forget the baselines: the installation learns again from its next trips."""
    inst = installations.get(s, who, installation_id)
    s.execute(delete(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id))
    s.info.pop("liftmon_baselines", None)
    return inst


def relearn(s: Session, who: Principal, installation_id: int, trips: int | None = None) -> Installation:
    """Learn each direction's baseline now from its latest stored trips (after a calibration, or once
    a known defect was repaired and its trips are healthy again)."""
    inst = reset(s, who, installation_id)
    rule = rule_of(inst)
    n = int(trips or rule.learn_trips)
    for direction in kpi.DIRECTIONS:
        rows = list(s.execute(select(TripProfile.trip_id, TripProfile.bin_edges, TripProfile.deviation, Trip.load_kg)
                              .join(Trip, Trip.id == TripProfile.trip_id)
                              .where(TripProfile.installation_id == inst.id, TripProfile.direction == direction,
                                     TripProfile.height_basis == "car")
                              .order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(n)))
        if not rows:
            continue
        edges = rows[0].bin_edges
        rows = [r for r in reversed(rows) if len(r.bin_edges) == len(edges)]
        b = lb.empty(edges)
        rated = rated_load(inst)
        for r in rows:
            b = lb.update(b, _deviation(r.deviation), rule, load_fraction(inst, r.load_kg, rated))
        _store(s, inst, direction, b, len(rows), rows[-1].trip_id)
    s.flush()
    return inst


def learning(s: Session, inst: Installation) -> bool:
    """Whether the installation is still learning (no baseline yet, or a travelled bin not learned)."""
    states = list(s.scalars(select(DeviationBaseline.state).where(DeviationBaseline.installation_id == inst.id)))
    return not states or any(st.get("learning", True) for st in states)


def show(s: Session, who: Principal, installation_id: int) -> schemas.BaselinePublic:
    inst = installations.get(s, who, installation_id)
    rule = rule_of(inst)
    out = []
    for row in s.scalars(select(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id)
                         .order_by(DeviationBaseline.direction)):
        st = row.state
        out.append(schemas.BaselineDirection(
            direction=row.direction, learning=st["learning"], learned_bins=st["learned_bins"],
            travelled_bins=st["travelled_bins"], trips=row.trips, learn_trips=rule.learn_trips,
            bin_edges=st["edges"], centre=st["centre"], spread=st["spread"], updated_at=row.updated_at))
    return schemas.BaselinePublic(installation_id=inst.id, mode=inst.alarm_config.get("mode", "baseline"),
                                  learning=not out or any(d.learning for d in out), directions=out)
