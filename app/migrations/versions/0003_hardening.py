"""hardening: audit trail, operator role, job back-off, one unresolved alarm per bin, tenant job index

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 02:50:00

The operator role needs no schema change (api_keys.role is a string). Before the unique index is
created, duplicate unresolved alarms of one bin (possible before it existed, from concurrent trips
on PostgreSQL) are folded into the oldest: the newer ones are marked resolved.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

UNRESOLVED = "status IN ('open', 'acknowledged')"


def upgrade() -> None:
    op.create_table('audit_events',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('tenant_id', sa.Integer(), nullable=False),
    sa.Column('at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('actor_key_id', sa.String(length=32), nullable=False),
    sa.Column('actor_role', sa.String(length=16), nullable=False),
    sa.Column('action', sa.String(length=64), nullable=False),
    sa.Column('object_type', sa.String(length=32), nullable=False),
    sa.Column('object_id', sa.Integer(), nullable=False),
    sa.Column('details', sa.JSON(), nullable=False),
    sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_audit_events_tenant_id_tenants'),
                            ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_audit_events'))
    )
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.create_index('ix_audit_events_object', ['tenant_id', 'object_type', 'object_id', 'id'], unique=False)

    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('not_before', sa.DateTime(timezone=True), nullable=True))
        batch_op.create_index('ix_jobs_tenant_status', ['tenant_id', 'status'], unique=False)

    op.execute(f"""
        UPDATE alarms SET status = 'resolved', resolved_at = raised_at
        WHERE {UNRESOLVED} AND EXISTS (
            SELECT 1 FROM alarms AS older
            WHERE older.installation_id = alarms.installation_id AND older.height_basis = alarms.height_basis
              AND older.direction = alarms.direction AND older.rule = alarms.rule AND older.bin_index = alarms.bin_index
              AND older.status IN ('open', 'acknowledged') AND older.id < alarms.id)
    """)
    op.create_index('uq_alarms_unresolved_bin', 'alarms', ['installation_id', 'height_basis', 'direction', 'rule', 'bin_index'],
                    unique=True, sqlite_where=sa.text(UNRESOLVED), postgresql_where=sa.text(UNRESOLVED))


def downgrade() -> None:
    op.drop_index('uq_alarms_unresolved_bin', table_name='alarms')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_index('ix_jobs_tenant_status')
        batch_op.drop_column('not_before')
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.drop_index('ix_audit_events_object')
    op.drop_table('audit_events')
