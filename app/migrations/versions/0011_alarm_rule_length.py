"""alarms.rule: up to 40 characters (it was 16)

An alarm's rule names the rules that fired, joined by '+'; issue 23 adds ``both_directions`` (half-way
to a rule in each direction at the same rail height), and all three together
(``both_directions+cusum+k_of_n``) no longer fit in 16 (PostgreSQL enforces the length; SQLite
does not, but its schema says what the models say, so it is rebuilt the batch way too).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-23 22:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0011'
down_revision = '0010'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        batch_op.alter_column('rule', existing_type=sa.String(length=16), type_=sa.String(length=40),
                              existing_nullable=False)


def downgrade() -> None:
    with op.batch_alter_table('alarms', schema=None) as batch_op:
        batch_op.alter_column('rule', existing_type=sa.String(length=40), type_=sa.String(length=16),
                              existing_nullable=False, postgresql_using="left(rule, 16)")
