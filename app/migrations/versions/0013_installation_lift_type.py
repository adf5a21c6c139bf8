"""installations.lift_type_id: an installation created from a tenant's lift type (issue 24)

Nullable: installations of a preset have none. Its parameters are stored as today (the preset and
overrides of its twin versions), derived from the lift type's datasheet when it was created, so
deleting a lift type (SET NULL) changes no installation's twin.

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24 01:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0013'
down_revision = '0012'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.add_column(sa.Column('lift_type_id', sa.Integer(), nullable=True))
        batch_op.create_foreign_key(batch_op.f('fk_installations_lift_type_id_lift_types'), 'lift_types',
                                    ['lift_type_id'], ['id'], ondelete='SET NULL')


def downgrade() -> None:
    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_installations_lift_type_id_lift_types'), type_='foreignkey')
        batch_op.drop_column('lift_type_id')
