"""Growth forecasts of rail defects (issue 25): each alarm's sizes per trip and its due date

``defect_observations``: one trip's own size of an alarm's defect, the series its growth model is
fitted to. ``alarms`` gains the forecast (model, rate, limit, due date and interval, note) and
``due_notified_at``, so the "alarm.due" webhook event is emitted once.

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24 03:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0014'
down_revision = '0013'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'defect_observations',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('tenant_id', sa.Integer(), nullable=False),
        sa.Column('alarm_id', sa.Integer(), nullable=False),
        sa.Column('trip_id', sa.Integer(), nullable=False),
        sa.Column('observed_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('misalignment_mm', sa.Float(), nullable=False),
        sa.Column('misalignment_sd_mm', sa.Float(), nullable=True),
        sa.Column('load_fraction', sa.Float(), nullable=True),
        sa.ForeignKeyConstraint(['alarm_id'], ['alarms.id'], name=op.f('fk_defect_observations_alarm_id_alarms'),
                                ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_defect_observations_tenant_id_tenants'),
                                ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['trip_id'], ['trips.id'], name=op.f('fk_defect_observations_trip_id_trips'),
                                ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_defect_observations')),
        sa.UniqueConstraint('alarm_id', 'trip_id', name='uq_defect_observations_alarm_trip'),
    )
    op.create_index(op.f('ix_defect_observations_tenant_id'), 'defect_observations', ['tenant_id'])
    op.create_index(op.f('ix_defect_observations_alarm_id'), 'defect_observations', ['alarm_id'])
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        batch_op.add_column(sa.Column('growth_model', sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column('growth_mm_per_day', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('maintenance_limit_mm', sa.Float(), nullable=True))
        batch_op.add_column(sa.Column('due_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column('due_lo_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column('due_hi_at', sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column('forecast_note', sa.Text(), nullable=True))
        batch_op.add_column(sa.Column('due_notified_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        for name in ('due_notified_at', 'forecast_note', 'due_hi_at', 'due_lo_at', 'due_at',
                     'maintenance_limit_mm', 'growth_mm_per_day', 'growth_model'):
            batch_op.drop_column(name)
    op.drop_index(op.f('ix_defect_observations_alarm_id'), table_name='defect_observations')
    op.drop_index(op.f('ix_defect_observations_tenant_id'), table_name='defect_observations')
    op.drop_table('defect_observations')
