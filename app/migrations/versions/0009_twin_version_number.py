"""installations.twin_version: the active version's number as an integer (it was text)

0006 made every installation's ``twin_version`` the number of its active row of ``twin_versions``
(its old free text moved to that row's ``label``), so every value is a number's text; the column
now says so, and the services stop converting at each use (issue 22). The API's ``twin_version``
field stays text.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-23 18:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.alter_column('twin_version', existing_type=sa.String(length=64), type_=sa.Integer(),
                              existing_nullable=False, postgresql_using='twin_version::integer')


def downgrade() -> None:
    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.alter_column('twin_version', existing_type=sa.Integer(), type_=sa.String(length=64),
                              existing_nullable=False, postgresql_using='twin_version::text')
