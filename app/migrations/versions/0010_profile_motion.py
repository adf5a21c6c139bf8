"""trip_profiles.speed, trip_profiles.acceleration: how the car passed each bin (issue 23)

The alarm rules judge a trip's bin against the trips that passed it the same way (at speed,
accelerating, decelerating, slowly: ``liftcore.monitoring.coverage``), so a car-height profile
records its bins' mean speed and acceleration along the travel. Rows stored before have none: their
bins count as passed at speed, as the baseline learned them.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-23 19:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.add_column(sa.Column('speed', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('acceleration', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.drop_column('acceleration')
        batch_op.drop_column('speed')
