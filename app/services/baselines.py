"""Each installation's learned deviation baseline per direction (``liftcore.monitoring.baseline``), on the
car-height bins of its profiles (see ``app.services.alarms`` for why), each bin learned per way the
car passes it (``liftcore.monitoring.coverage``): read by the alarm rules, updated by every trip job
after the alarms were evaluated (so a trip is judged against the baseline *before* it), reset or
relearned by an admin.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Collection

import numpy as np
from sqlalchemy import bindparam, delete, select
from sqlalchemy.orm import Session

from app import schemas
from app.models import DeviationBaseline, Installation, Trip, TripProfile, utcnow
from app.services import parameters
from liftcore.analysis_config import SizingGate
from liftcore.monitoring import baseline as lb
from liftcore.monitoring import binning, coverage

#: the motion classes each bin is learned in (``liftcore.monitoring.coverage``)
N_CLASSES = len(coverage.MOTION_CLASSES)

#: ``Session.info`` key of what one trip's alarm evaluation and baseline update share (see
#: :func:`trip_cache`): the decoded baselines, the recent car profiles, the installation's geometry
TRIP_CACHE = "liftmon_trip"


def trip_cache(s: Session) -> dict:
    """What the alarm rules and the baseline update of one trip job read: each is read and decoded
    once per trip (a trip job's share of the cost is its SQL statements and JSON decoding, not the
    arithmetic), and forgotten when the update is done (:func:`forget`)."""
    return s.info.setdefault(TRIP_CACHE, {})


def forget(s: Session) -> None:
    s.info.pop(TRIP_CACHE, None)


def rule_of(inst: Installation) -> lb.BaselineRule:
    return schemas.AlarmConfig(**inst.alarm_config).baseline_rule()


def rated_load(inst: Installation, s: Session | None = None) -> float:
    return float(lift_params(inst, s).motion.rated_load)


def load_fraction(inst: Installation, load_kg: float | None, rated: float | None = None) -> float | None:
    """The trip's load as a fraction of rated (the baseline's load axis); None when not known."""
    if load_kg is None:
        return None
    return float(load_kg) / (rated or rated_load(inst))


def _load_row(s: Session, inst: Installation, direction: str, edges) -> tuple[DeviationBaseline | None, lb.Baseline]:
    # The alarm rules and the update read the same baselines in one transaction: both directions in
    # one statement, each decoded once.
    cache = trip_cache(s)
    key = ("baseline", inst.id, direction)
    if key not in cache:
        found = {row.direction: row for row in
                 s.scalars(select(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id))}
        for d in binning.DIRECTIONS:
            row = found.get(d)
            cache[("baseline", inst.id, d)] = (row, lb.Baseline.from_dict(row.state, N_CLASSES)
                                               if row is not None else None)
    row, b = cache[key]
    edges = np.asarray(edges, dtype=float)
    if b is not None and b.edges.shape == edges.shape and np.array_equal(b.edges, edges):
        return row, b  # bins are stored as given, so the same installation bins compare equal
    return row, lb.empty(edges, N_CLASSES)


def load(s: Session, inst: Installation, direction: str, edges) -> lb.Baseline:
    """The direction's baseline on ``edges``; an empty one (learning) when there is none yet or the
    installation's bins changed since."""
    return _load_row(s, inst, direction, edges)[1]


def installation_edges(inst: Installation) -> np.ndarray:
    """The car-height bin edges the installation's trips are analysed on (its ``bins``)."""
    b = inst.bins
    return binning.height_bins(b["z_min"], b["z_max"], b["width_m"])


def motion_limits(inst: Installation, s: Session | None = None) -> coverage.MotionLimits:
    """The installation's rated speed and acceleration: what a bin's motion is measured against."""
    return coverage.MotionLimits.of(lift_params(inst, s))


#: the stored baseline's keys the analysis' sizing gate reads (``liftcore.analysis_config.SizingGate``)
_GATE_KEYS = ("edges", "centre", "spread", "slope", "count")


def sizing_gate(s: Session, inst: Installation) -> SizingGate | None:
    """Which of a new trip's defects the analysis sizes (``liftcore.analysis_config.SizingGate``): the
    ones that depart from this installation's learned baselines by more than the CUSUM's slack (the
    least a trip's z counts for in any rule; half the k-of-n threshold when there is no CUSUM) and the
    rule's smallest change. None (every defect sized) for an installation alarmed on absolute
    thresholds or with no baseline yet."""
    config = schemas.AlarmConfig(**inst.alarm_config)
    if config.mode != "baseline":
        return None
    rows = s.scalars(select(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id)).all()
    if not rows:
        return None
    rule = config.baseline_rule()
    z = 0.5 * rule.z_threshold if rule.cusum_slack is None else min(rule.cusum_slack, 0.5 * rule.z_threshold)
    return SizingGate(z=float(z), min_change_n=float(rule.min_change_n),
                      baselines={row.direction: {k: row.state[k] for k in _GATE_KEYS if k in row.state}
                                 for row in rows})


def cells_of(inst: Installation, row, limits: coverage.MotionLimits | None = None) -> np.ndarray:
    """A stored car profile's deviation on the baseline's cells (``coverage.cells_to_judge``): each bin
    in the way the trip passed it, the start and stop bins left out; all NaN for a direction too
    short to judge. A row stored before the profiles recorded speed and acceleration counts its
    bins as passed at speed."""
    motion = coverage.bin_motion(np.array(row.counts, dtype=float), _array(row.speed), _array(row.acceleration),
                                 limits or motion_limits(inst), np.asarray(row.bin_edges, dtype=float))
    return coverage.cells_to_judge(np.array(row.deviation, dtype=float), motion, N_CLASSES)


def _array(values) -> np.ndarray | None:
    return None if values is None else np.array(values, dtype=float)  # None entries -> NaN


@dataclasses.dataclass(frozen=True)
class TripCells:
    """One direction of one trip as the baseline and the alarm rules take it."""

    edges: np.ndarray
    cells: np.ndarray
    load_fraction: float | None


def trip_cells(s: Session, inst: Installation, trip_id: int) -> dict[str, TripCells]:
    """Per direction the trip travelled, its deviation on the baseline's cells and its load: read
    once per trip job (the alarm rules, then the baseline update)."""
    cache = trip_cache(s)
    key = ("cells", inst.id, trip_id)
    if key not in cache:
        limits, rated = motion_limits(inst, s), rated_load(inst, s)
        cache[key] = {r.direction: TripCells(np.asarray(r.bin_edges, dtype=float), cells_of(inst, r, limits),
                                             load_fraction(inst, r.load_kg, rated))
                      for r in s.execute(_trip_car_profiles_statement(), {"trip_id": trip_id})}
    return cache[key]


@functools.cache
def _trip_car_profiles_statement():
    return (select(TripProfile.direction, TripProfile.bin_edges, TripProfile.deviation, TripProfile.counts,
                   TripProfile.speed, TripProfile.acceleration, Trip.load_kg)
            .join(Trip, Trip.id == TripProfile.trip_id)
            .where(TripProfile.trip_id == bindparam("trip_id"), TripProfile.height_basis == "car"))


def lift_params(inst: Installation, s: Session | None = None):
    """The installation's parameters (preset + overrides), built once per process
    (:func:`app.services.parameters.lift_params`)."""
    return parameters.lift_params(inst.preset, inst.overrides)


def _store(s: Session, inst: Installation, direction: str, b: lb.Baseline, trips: int,
           trip_id: int | None, row: DeviationBaseline | None = None) -> None:
    if row is None:
        row = DeviationBaseline(tenant_id=inst.tenant_id, installation_id=inst.id, direction=direction)
        s.add(row)
    row.state, row.trips, row.last_trip_id, row.updated_at = b.to_dict(), trips, trip_id, utcnow()
    trip_cache(s)[("baseline", inst.id, direction)] = (row, b)


def update_after_trip(s: Session, inst: Installation, trip_id: int) -> None:
    """Fold the trip's car-height deviation into each direction's baseline."""
    rule = rule_of(inst)
    with s.no_autoflush:  # reads, then one write per direction: nothing to flush in between
        for direction, tc in trip_cells(s, inst, trip_id).items():
            current, b = _load_row(s, inst, direction, tc.edges)
            if current is not None and current.last_trip_id == trip_id:
                continue  # the same trip analysed again (a retried job): learned once
            trips = (current.trips if current is not None and b.count.any() else 0) + 1
            _store(s, inst, direction, lb.update(b, tc.cells, rule, tc.load_fraction, trip_id), trips, trip_id,
                   current)
    s.flush()
    forget(s)  # the cache serves one trip's evaluation and update only


def forget_bins(s: Session, inst: Installation, bins: dict[str, np.ndarray]) -> None:
    """Unlearn some bins of each direction's baseline (``bins``: direction -> per-bin mask): after a
    repair there they learn the lift's new normal from the next trips; the rest keeps its learning."""
    for direction, mask in bins.items():
        row, b = _load_row(s, inst, direction, installation_edges(inst))
        if row is None or b.n_bins != np.asarray(mask).size:
            continue
        b = lb.forget_bins(b, mask)
        # the row's last trip stays: the trip being judged is still folded in once, after this
        row.state, row.updated_at = b.to_dict(), utcnow()
        trip_cache(s)[("baseline", inst.id, direction)] = (row, b)


def forget_learned(s: Session, inst: Installation) -> None:
    """Delete the installation's baselines (it learns again from its next trips)."""
    s.execute(delete(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id))
    forget(s)


def reset(s: Session, inst: Installation) -> Installation:
    """Forget the baselines: the installation learns again from its next trips."""
    forget_learned(s, inst)
    return inst


def relearn(s: Session, inst: Installation, trips: int | None = None) -> Installation:
    """Learn each direction's baseline now from its latest stored trips (after a calibration, or once
    a known defect was repaired and its trips are healthy again)."""
    reset(s, inst)
    _learn_from_stored(s, inst, int(trips or rule_of(inst).learn_trips))
    return inst


def without_trips(s: Session, inst: Installation, trip_ids) -> None:
    """The baseline learned again without ``trip_ids`` (a calibration's commissioning trips: test
    weights, not service), from the stored trips a baseline keeps in view, when it had folded any
    of them; else left as it is."""
    ids = {int(t) for t in trip_ids}
    if s.scalar(select(DeviationBaseline.id).where(DeviationBaseline.installation_id == inst.id).limit(1)) is None:
        return
    window = rule_of(inst).learn_trips * lb.RELEARN_TRIPS_FACTOR
    folded = set(s.scalars(select(TripProfile.trip_id).where(
        TripProfile.installation_id == inst.id, TripProfile.height_basis == "car", TripProfile.trip_id.in_(ids))))
    if not folded:
        return
    forget_learned(s, inst)
    _learn_from_stored(s, inst, window, exclude=ids)


def _learn_from_stored(s: Session, inst: Installation, n: int, exclude: Collection[int] = frozenset()) -> None:
    rule = rule_of(inst)
    limits, rated = motion_limits(inst, s), rated_load(inst, s)
    for direction in binning.DIRECTIONS:
        q = (select(TripProfile.trip_id, TripProfile.bin_edges, TripProfile.deviation, TripProfile.counts,
                    TripProfile.speed, TripProfile.acceleration, Trip.load_kg)
             .join(Trip, Trip.id == TripProfile.trip_id)
             .where(TripProfile.installation_id == inst.id, TripProfile.direction == direction,
                    TripProfile.height_basis == "car"))
        if exclude:
            q = q.where(TripProfile.trip_id.not_in(list(exclude)))
        rows = list(s.execute(q.order_by(TripProfile.started_at.desc(), TripProfile.id.desc()).limit(n)))
        if not rows:
            continue
        edges = rows[0].bin_edges
        rows = [r for r in reversed(rows) if len(r.bin_edges) == len(edges)]
        b = lb.empty(edges, N_CLASSES)
        for r in rows:
            b = lb.update(b, cells_of(inst, r, limits), rule, load_fraction(inst, r.load_kg, rated), r.trip_id)
        _store(s, inst, direction, b, len(rows), rows[-1].trip_id)
    s.flush()


def learning(s: Session, inst: Installation) -> bool:
    """Whether the installation is still learning (no baseline yet, or a travelled bin not learned)."""
    states = list(s.scalars(select(DeviationBaseline.state).where(DeviationBaseline.installation_id == inst.id)))
    return not states or any(st.get("learning", True) for st in states)


def learning_status(s: Session, insts) -> dict[int, schemas.LearningStatus]:
    """Each installation's learning status, from one statement for all of them (only each stored
    baseline's ``learning`` flag and trip count are read, not its state arrays)."""
    insts = list(insts)
    per: dict[int, dict[str, tuple[bool, int]]] = {i.id: {} for i in insts}
    if insts:
        flag = DeviationBaseline.state["learning"].as_boolean()
        for iid, direction, learning_, trips in s.execute(
                select(DeviationBaseline.installation_id, DeviationBaseline.direction, flag, DeviationBaseline.trips)
                .where(DeviationBaseline.installation_id.in_(list(per)))):
            per[iid][direction] = (bool(learning_) if learning_ is not None else True, int(trips or 0))
    out = {}
    for inst in insts:
        rule = rule_of(inst)
        rows = per[inst.id]
        learned = min((rows.get(d, (True, 0))[1] for d in binning.DIRECTIONS), default=0)
        still = inst.alarm_config.get("mode", "baseline") == "baseline" and (
            not rows or any(flag_ for flag_, _ in rows.values()))
        out[inst.id] = schemas.LearningStatus(learning=still, trips_learned=learned, trips_needed=rule.learn_trips)
    return out


def show(s: Session, inst: Installation) -> schemas.BaselinePublic:
    rule = rule_of(inst)
    out = []
    for row in s.scalars(select(DeviationBaseline).where(DeviationBaseline.installation_id == inst.id)
                         .order_by(DeviationBaseline.direction)):
        st = row.state
        nb = len(st["edges"]) - 1
        by_motion = {}
        for k, name in enumerate(coverage.MOTION_CLASSES[:len(st["centre"]) // nb]):
            centre, spread = st["centre"][k * nb:(k + 1) * nb], st["spread"][k * nb:(k + 1) * nb]
            by_motion[name] = schemas.BaselineCells(centre=centre, spread=spread,
                                                    learned_bins=sum(c is not None for c in centre))
        cruise = by_motion[coverage.MOTION_CLASSES[coverage.CRUISE]]
        out.append(schemas.BaselineDirection(
            direction=row.direction, learning=st["learning"], learned_bins=st["learned_bins"],
            travelled_bins=st["travelled_bins"], trips=row.trips, learn_trips=rule.learn_trips,
            bin_edges=st["edges"], centre=cruise.centre, spread=cruise.spread, by_motion=by_motion,
            updated_at=row.updated_at))
    return schemas.BaselinePublic(installation_id=inst.id, mode=inst.alarm_config.get("mode", "baseline"),
                                  learning=not out or any(d.learning for d in out), directions=out)
