"""rail-height defects: profiles say their height basis, a rail-height profile per trip and direction,
one alarm per defect

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 02:30:00

Schema: ``trip_profiles.height_basis`` ('car' | 'rail', unique per trip, direction and basis),
``trip_profiles.defects``, ``estimated``/``twin`` nullable (rail rows have no friction levels);
``alarms.height_basis`` and the defect's joint, segment, rail side and misalignment (mm, sd).

Data: every stored profile is on car height. For each, the rail-height row is computed from its
stored deviation through the installation's shoe levels, exactly as the service does for a new trip
(``liftcore.monitoring.rail_defects.locate_on_rail``), with the trip's defects at the installation's threshold; their
size in mm needs the twin and the raw trip, so it is left out (re-run a trip's job to get it).
Existing alarms were one per car bin: the open or acknowledged ones of one installation, direction
and rule on contiguous bins become one alarm (the bin with the largest |deviation| kept, its range the
run's), still on car height; the service moves each onto the rail defect it belongs to on the next trip.
"""

from __future__ import annotations

import dataclasses
import logging

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

log = logging.getLogger("alembic.runtime.migration")

_profiles = sa.table(
    "trip_profiles", sa.column("id", sa.Integer), sa.column("tenant_id", sa.Integer),
    sa.column("installation_id", sa.Integer), sa.column("trip_id", sa.Integer), sa.column("direction", sa.String),
    sa.column("height_basis", sa.String), sa.column("started_at", sa.DateTime(timezone=True)),
    sa.column("bin_edges", sa.JSON), sa.column("counts", sa.JSON), sa.column("estimated", sa.JSON),
    sa.column("twin", sa.JSON), sa.column("deviation", sa.JSON), sa.column("measured", sa.JSON),
    sa.column("defects", sa.JSON), sa.column("meta", sa.JSON))
_installations = sa.table(
    "installations", sa.column("id", sa.Integer), sa.column("preset", sa.String), sa.column("overrides", sa.JSON),
    sa.column("alarm_config", sa.JSON))
_alarms = sa.table(
    "alarms", sa.column("id", sa.Integer), sa.column("installation_id", sa.Integer),
    sa.column("direction", sa.String), sa.column("rule", sa.String), sa.column("bin_index", sa.Integer),
    sa.column("height_m", sa.Float), sa.column("height_lo_m", sa.Float), sa.column("height_hi_m", sa.Float),
    sa.column("deviation_n", sa.Float), sa.column("status", sa.String), sa.column("message", sa.Text))


def upgrade() -> None:
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.add_column(sa.Column('height_basis', sa.String(length=8), server_default='car', nullable=False))
        batch_op.add_column(sa.Column('defects', sa.JSON(), nullable=True))
        batch_op.alter_column('estimated', existing_type=sa.JSON(), nullable=True)
        batch_op.alter_column('twin', existing_type=sa.JSON(), nullable=True)
        batch_op.drop_constraint('uq_trip_profiles_trip_direction', type_='unique')
        batch_op.create_unique_constraint('uq_trip_profiles_trip_direction_basis',
                                          ['trip_id', 'direction', 'height_basis'])
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        batch_op.add_column(sa.Column('height_basis', sa.String(length=8), server_default='car', nullable=False))
        batch_op.add_column(sa.Column('joint_m', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('segment', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('rail_side', sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column('misalignment_mm', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('misalignment_sd_mm', sa.Float(), nullable=True))
    bind = op.get_bind()
    _rail_profiles(bind)
    _one_alarm_per_run(bind)


def _geometry(preset_name: str, overrides: dict):
    from liftcore.monitoring import rail_defects
    from liftcore.physics.params import preset

    params = preset(preset_name).with_overrides(overrides or {})
    g = params.cabin_rails
    s = params.cabin.shoe_half_spacing
    return (-s, s), rail_defects.RailLayout(g.bottom, g.segment_length, int(g.n_segments))


def _rail_profiles(bind) -> None:
    import math

    import numpy as np

    from liftcore.monitoring import binning, rail_defects

    insts = {r.id: r for r in bind.execute(sa.select(_installations))}
    geometry = {}
    rows = list(bind.execute(sa.select(_profiles).where(_profiles.c.height_basis == "car")
                             .order_by(_profiles.c.id)))
    note = "migrated: the size in mm was not fitted (needs the twin); re-run the trip's job for it"
    for p in rows:
        inst = insts[p.installation_id]
        if inst.id not in geometry:
            try:
                geometry[inst.id] = _geometry(inst.preset, inst.overrides)
            except (KeyError, ValueError, TypeError) as exc:
                log.warning("installation %s: no shoe geometry (%s); its profiles stay on car height only",
                            inst.id, exc)
                geometry[inst.id] = None
        if geometry[inst.id] is None or p.direction not in binning.DIRECTIONS:
            continue
        offsets, layout = geometry[inst.id]
        try:
            dev = np.array([np.nan if x is None else x for x in p.deviation], dtype=float)
            threshold = float((inst.alarm_config or {}).get("threshold_n") or 10.0)
            rail, defects = rail_defects.locate_on_rail(np.asarray(p.bin_edges, float), dev, offsets, layout,
                                               p.direction, threshold)
        except ValueError as exc:  # bins of varying width, say: nothing to map onto
            log.warning("trip profile %s: not mapped onto rail height (%s)", p.id, exc)
            continue
        r = rail.to_dict()
        bind.execute(_profiles.insert().values(
            tenant_id=p.tenant_id, installation_id=p.installation_id, trip_id=p.trip_id, direction=p.direction,
            height_basis="rail", started_at=p.started_at, bin_edges=r["bin_edges"],
            counts=[int(math.ceil(c - 1e-9)) for c in r["coverage"]], estimated=None, twin=None,
            deviation=r["deviation"], measured=None,
            defects=[dataclasses.replace(d, fit_note=note).to_dict() for d in defects],
            meta={**(p.meta or {}), "shoe_offsets": r["shoe_offsets"], "fit_rms": r["fit_rms"],
                  "migrated": "0002"}))


def _one_alarm_per_run(bind) -> None:
    rows = list(bind.execute(sa.select(_alarms).where(_alarms.c.status.in_(("open", "acknowledged")))
                             .order_by(_alarms.c.installation_id, _alarms.c.direction, _alarms.c.rule,
                                       _alarms.c.status, _alarms.c.bin_index, _alarms.c.id)))
    runs: list[list] = []
    for a in rows:
        last = runs[-1][-1] if runs else None
        if (last is not None and (last.installation_id, last.direction, last.rule, last.status)
                == (a.installation_id, a.direction, a.rule, a.status) and a.bin_index - last.bin_index <= 1):
            runs[-1].append(a)
        else:
            runs.append([a])
    for run in runs:
        if len(run) == 1:
            continue
        keep = max(run, key=lambda a: abs(a.deviation_n))
        lo, hi = min(a.height_lo_m for a in run), max(a.height_hi_m for a in run)
        bind.execute(_alarms.update().where(_alarms.c.id == keep.id).values(
            height_lo_m=lo, height_hi_m=hi,
            message=f"{keep.message} [one alarm for {len(run)} contiguous car-height bins {lo:.2f}-{hi:.2f} m]"))
        bind.execute(_alarms.delete().where(_alarms.c.id.in_([a.id for a in run if a.id != keep.id])))


def downgrade() -> None:
    bind = op.get_bind()
    bind.execute(_profiles.delete().where(_profiles.c.height_basis != "car"))
    bind.execute(_alarms.update().where(_alarms.c.direction == "both").values(direction="up"))
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        batch_op.drop_column('misalignment_sd_mm')
        batch_op.drop_column('misalignment_mm')
        batch_op.drop_column('rail_side')
        batch_op.drop_column('segment')
        batch_op.drop_column('joint_m')
        batch_op.drop_column('height_basis')
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.drop_constraint('uq_trip_profiles_trip_direction_basis', type_='unique')
        batch_op.create_unique_constraint('uq_trip_profiles_trip_direction', ['trip_id', 'direction'])
        batch_op.alter_column('twin', existing_type=sa.JSON(), nullable=False)
        batch_op.alter_column('estimated', existing_type=sa.JSON(), nullable=False)
        batch_op.drop_column('defects')
        batch_op.drop_column('height_basis')
