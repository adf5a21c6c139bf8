"""Raw-trip retention (issue 26): tenants.raw_retention_days, trips.raw_state and raw_expired_at

Every stored trip is ``present``; the retention sweep moves a trip past its tenant's retention to
``expiring`` (decided, in one transaction), deletes its raw file, then marks it ``expired``.

Revision ID: 0016
Revises: 0015
Create Date: 2026-12-24 06:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0016'
down_revision = '0015'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('tenants', schema=None) as batch_op:
        batch_op.add_column(sa.Column('raw_retention_days', sa.Integer(), nullable=True))
    with op.batch_alter_table('trips', schema=None) as batch_op:
        batch_op.add_column(sa.Column('raw_state', sa.String(length=16), server_default='present', nullable=False))
        batch_op.add_column(sa.Column('raw_expired_at', sa.DateTime(timezone=True), nullable=True))
    op.create_index('ix_trips_raw_state_created', 'trips', ['raw_state', 'created_at'])


def downgrade() -> None:
    op.drop_index('ix_trips_raw_state_created', table_name='trips')
    with op.batch_alter_table('trips', schema=None) as batch_op:
        batch_op.drop_column('raw_expired_at')
        batch_op.drop_column('raw_state')
    with op.batch_alter_table('tenants', schema=None) as batch_op:
        batch_op.drop_column('raw_retention_days')
