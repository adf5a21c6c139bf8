"""rail-height defects: profiles say their height basis, a rail-height profile per trip and direction,
one alarm per defect

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 02:30:00

Schema: ``trip_profiles.height_basis`` ('car' | 'rail', unique per trip, direction and basis),
``trip_profiles.defects``, ``estimated``/``twin`` nullable (rail rows have no friction levels);
``alarms.height_basis`` and the defect's joint, segment, rail side and misalignment (mm, sd).

Data: every stored profile is on car height and stays so. Its rail-height row is not computed here:
that needs the domain library (the installation's shoe levels, the rail mapping, the defects), and a
migration that imports live code replays differently whenever that code changes (issue 22). An
installation upgraded from 0001 gets its rail-height rows, defects and their size in mm by analysing
its stored trips again (``POST /api/v1/installations/{id}/reanalyses``), from the raw trips.
(Until 2026-12-23 this revision computed them here, without the size in mm.)

Existing alarms were one per car bin: the open or acknowledged ones of one installation, direction
and rule on contiguous bins become one alarm (the bin with the largest |deviation| kept, its range the
run's), still on car height; the service moves each onto the rail defect it belongs to on the next trip.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

_profiles = sa.table(
    "trip_profiles", sa.column("id", sa.Integer), sa.column("tenant_id", sa.Integer),
    sa.column("installation_id", sa.Integer), sa.column("trip_id", sa.Integer), sa.column("direction", sa.String),
    sa.column("height_basis", sa.String), sa.column("started_at", sa.DateTime(timezone=True)),
    sa.column("bin_edges", sa.JSON), sa.column("counts", sa.JSON), sa.column("estimated", sa.JSON),
    sa.column("twin", sa.JSON), sa.column("deviation", sa.JSON), sa.column("measured", sa.JSON),
    sa.column("defects", sa.JSON), sa.column("meta", sa.JSON))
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
    _one_alarm_per_run(op.get_bind())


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
