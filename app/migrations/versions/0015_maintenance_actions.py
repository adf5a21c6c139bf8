"""maintenance_actions: what a technician did, and whether the trips after it confirm it (issue 25)

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-24 05:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0015'
down_revision = '0014'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'maintenance_actions',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('tenant_id', sa.Integer(), nullable=False),
        sa.Column('installation_id', sa.Integer(), nullable=False),
        sa.Column('alarm_id', sa.Integer(), nullable=True),
        sa.Column('kind', sa.String(length=32), nullable=False),
        sa.Column('height_m', sa.Float(), nullable=True),
        sa.Column('rail', sa.String(length=16), nullable=True),
        sa.Column('note', sa.Text(), nullable=True),
        sa.Column('performed_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('recorded_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('recorded_by', sa.String(length=32), nullable=False),
        sa.Column('status', sa.String(length=16), nullable=False),
        sa.Column('verdict', sa.Text(), nullable=True),
        sa.Column('trips_judged', sa.Integer(), server_default='0', nullable=False),
        sa.Column('decided_at', sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(['alarm_id'], ['alarms.id'], name=op.f('fk_maintenance_actions_alarm_id_alarms'),
                                ondelete='SET NULL'),
        sa.ForeignKeyConstraint(['installation_id'], ['installations.id'],
                                name=op.f('fk_maintenance_actions_installation_id_installations'), ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_maintenance_actions_tenant_id_tenants'),
                                ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_maintenance_actions')),
    )
    op.create_index(op.f('ix_maintenance_actions_tenant_id'), 'maintenance_actions', ['tenant_id'])
    op.create_index('ix_maintenance_actions_installation', 'maintenance_actions', ['installation_id', 'status'])


def downgrade() -> None:
    op.drop_index('ix_maintenance_actions_installation', table_name='maintenance_actions')
    op.drop_index(op.f('ix_maintenance_actions_tenant_id'), table_name='maintenance_actions')
    op.drop_table('maintenance_actions')
