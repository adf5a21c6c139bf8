"""the trip page's counterweight friction and commissioning-channel comparison; study jobs

* ``trip_profiles.cw_twin``: the twin's counterweight friction on the car-height bins (car rows);
* ``trip_signals``: per trip and commissioning channel (rope tension at the cabin, cabin
  acceleration) the measurement against the estimator's prediction, downsampled, with the error
  over every sample (the paper's Figure 8);
* ``jobs.result``: what a job of no trip produced (``kind`` ``study``: a selection study; 0006 made
  ``trip_id`` nullable and added ``params`` and ``progress``).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 05:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.add_column(sa.Column('cw_twin', sa.JSON(), nullable=True))
    op.create_table('trip_signals',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('tenant_id', sa.Integer(), nullable=False),
    sa.Column('installation_id', sa.Integer(), nullable=False),
    sa.Column('trip_id', sa.Integer(), nullable=False),
    sa.Column('channel', sa.String(length=32), nullable=False),
    sa.Column('unit', sa.String(length=16), nullable=False),
    sa.Column('t', sa.JSON(), nullable=False),
    sa.Column('measured', sa.JSON(), nullable=False),
    sa.Column('estimated', sa.JSON(), nullable=False),
    sa.Column('rms_error', sa.Float(), nullable=False),
    sa.Column('error_pct', sa.Float(), nullable=True),
    sa.Column('n_samples', sa.Integer(), nullable=False),
    sa.ForeignKeyConstraint(['installation_id'], ['installations.id'], name=op.f('fk_trip_signals_installation_id_installations'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_trip_signals_tenant_id_tenants'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['trip_id'], ['trips.id'], name=op.f('fk_trip_signals_trip_id_trips'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_trip_signals')),
    sa.UniqueConstraint('trip_id', 'channel', name='uq_trip_signals_trip_channel')
    )
    with op.batch_alter_table('trip_signals', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_trip_signals_tenant_id'), ['tenant_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_trip_signals_installation_id'), ['installation_id'], unique=False)
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('result', sa.JSON(), nullable=True))


def downgrade() -> None:
    op.execute(sa.text("DELETE FROM jobs WHERE kind = 'study'"))  # study jobs have no place in 0007's table
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('result')
    with op.batch_alter_table('trip_signals', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_trip_signals_installation_id'))
        batch_op.drop_index(batch_op.f('ix_trip_signals_tenant_id'))
    op.drop_table('trip_signals')
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.drop_column('cw_twin')
