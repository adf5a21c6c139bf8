"""lift_types: a tenant's lift types from their datasheets (issue 24)

One row per lift type: its name (unique in the tenant) and its datasheet as stored (the TOML file's
tables as JSON, ``liftcore.physics.datasheet``). The derived parameters are not stored: they are
derived from the datasheet when read.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-23 23:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0012'
down_revision = '0011'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('lift_types',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('tenant_id', sa.Integer(), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('datasheet', sa.JSON(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_lift_types_tenant_id_tenants'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_lift_types')),
    sa.UniqueConstraint('tenant_id', 'name', name='uq_lift_types_tenant_name')
    )
    with op.batch_alter_table('lift_types', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_lift_types_tenant_id'), ['tenant_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('lift_types', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_lift_types_tenant_id'))
    op.drop_table('lift_types')
