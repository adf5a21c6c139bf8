"""versioned twins per installation, calibration and reanalysis jobs

Every installation gets version 1 of its twin: its preset and overrides (the twin it was analysed
against so far), with the free-text ``twin_version`` it carried as the version's label; from here on
``installations.twin_version`` is the active version's number. Every stored KPI and profile row is
recorded as computed against that version 1, and every job names its installation.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 04:48:31.997560
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def _first_versions() -> None:
    conn = op.get_bind()
    inst = sa.table("installations", sa.column("id", sa.Integer), sa.column("tenant_id", sa.Integer),
                    sa.column("preset", sa.String), sa.column("overrides", sa.JSON),
                    sa.column("twin_version", sa.String), sa.column("created_at", sa.DateTime(timezone=True)))
    json_cols = ("overrides", "mu", "channel_gains", "faults", "calibration", "refusal", "source_trip_ids")
    tv = sa.table("twin_versions", *(sa.column(c) for c in (
        "tenant_id", "installation_id", "version", "source", "label", "preset")),
        *(sa.column(c, sa.JSON) for c in json_cols), sa.column("activatable", sa.Boolean),
        sa.column("created_at", sa.DateTime(timezone=True)), sa.column("activated_at", sa.DateTime(timezone=True)))
    for row in conn.execute(sa.select(inst)).all():
        conn.execute(tv.insert().values(
            tenant_id=row.tenant_id, installation_id=row.id, version=1, source="preset", label=row.twin_version,
            preset=row.preset, overrides=row.overrides or {}, mu={}, channel_gains={}, faults=[], calibration=None,
            activatable=True, refusal=[], source_trip_ids=[], created_at=row.created_at,
            activated_at=row.created_at))
        conn.execute(inst.update().where(inst.c.id == row.id).values(twin_version="1"))
    for table in ("trip_kpis", "trip_profiles"):
        conn.execute(sa.text(
            f"UPDATE {table} SET twin_version_id = (SELECT twin_versions.id FROM twin_versions "
            f"WHERE twin_versions.installation_id = {table}.installation_id AND twin_versions.version = 1)"))
    conn.execute(sa.text("UPDATE jobs SET installation_id = (SELECT trips.installation_id FROM trips "
                         "WHERE trips.id = jobs.trip_id)"))


def upgrade() -> None:
    op.create_table('twin_versions',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('tenant_id', sa.Integer(), nullable=False),
    sa.Column('installation_id', sa.Integer(), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('source', sa.String(length=16), nullable=False),
    sa.Column('label', sa.String(length=64), nullable=True),
    sa.Column('preset', sa.String(length=64), nullable=False),
    sa.Column('overrides', sa.JSON(), nullable=False),
    sa.Column('mu', sa.JSON(), nullable=False),
    sa.Column('channel_gains', sa.JSON(), nullable=False),
    sa.Column('faults', sa.JSON(), nullable=False),
    sa.Column('calibration', sa.JSON(), nullable=True),
    sa.Column('activatable', sa.Boolean(), nullable=False),
    sa.Column('refusal', sa.JSON(), nullable=False),
    sa.Column('source_trip_ids', sa.JSON(), nullable=False),
    sa.Column('job_id', sa.Integer(), nullable=True),
    sa.Column('created_by_key_id', sa.String(length=32), nullable=True),
    sa.Column('created_by_role', sa.String(length=16), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('activated_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('rolled_back_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['installation_id'], ['installations.id'], name=op.f('fk_twin_versions_installation_id_installations'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_twin_versions_job_id_jobs'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['tenant_id'], ['tenants.id'], name=op.f('fk_twin_versions_tenant_id_tenants'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_twin_versions')),
    sa.UniqueConstraint('installation_id', 'version', name='uq_twin_versions_installation_version')
    )
    with op.batch_alter_table('twin_versions', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_twin_versions_tenant_id'), ['tenant_id'], unique=False)

    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.add_column(sa.Column('calibration_config', sa.JSON(), server_default='{}', nullable=False))

    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('installation_id', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('params', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('progress', sa.JSON(), nullable=True))
        batch_op.alter_column('trip_id',
               existing_type=sa.INTEGER(),
               nullable=True)
        batch_op.create_index(batch_op.f('ix_jobs_installation_id'), ['installation_id'], unique=False)
        batch_op.create_foreign_key(batch_op.f('fk_jobs_installation_id_installations'), 'installations', ['installation_id'], ['id'], ondelete='CASCADE')

    with op.batch_alter_table('trip_kpis', schema=None) as batch_op:
        batch_op.add_column(sa.Column('twin_version_id', sa.Integer(), nullable=True))
        batch_op.create_foreign_key(batch_op.f('fk_trip_kpis_twin_version_id_twin_versions'), 'twin_versions', ['twin_version_id'], ['id'], ondelete='SET NULL')

    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.add_column(sa.Column('twin_version_id', sa.Integer(), nullable=True))
        batch_op.create_foreign_key(batch_op.f('fk_trip_profiles_twin_version_id_twin_versions'), 'twin_versions', ['twin_version_id'], ['id'], ondelete='SET NULL')

    with op.batch_alter_table('trips', schema=None) as batch_op:
        batch_op.add_column(sa.Column('commissioning', sa.Boolean(), server_default=sa.false(), nullable=False))

    _first_versions()



def downgrade() -> None:
    # installation-wide jobs have no trip and cannot exist before 0006; the version 1 label comes back
    conn = op.get_bind()
    conn.execute(sa.text("DELETE FROM jobs WHERE trip_id IS NULL"))
    conn.execute(sa.text(
        "UPDATE installations SET twin_version = COALESCE((SELECT twin_versions.label FROM twin_versions "
        "WHERE twin_versions.installation_id = installations.id AND twin_versions.version = 1), "
        "installations.twin_version)"))
    with op.batch_alter_table('trips', schema=None) as batch_op:
        batch_op.drop_column('commissioning')

    with op.batch_alter_table('trip_profiles', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_trip_profiles_twin_version_id_twin_versions'), type_='foreignkey')
        batch_op.drop_column('twin_version_id')

    with op.batch_alter_table('trip_kpis', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_trip_kpis_twin_version_id_twin_versions'), type_='foreignkey')
        batch_op.drop_column('twin_version_id')

    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_jobs_installation_id_installations'), type_='foreignkey')
        batch_op.drop_index(batch_op.f('ix_jobs_installation_id'))
        batch_op.alter_column('trip_id',
               existing_type=sa.INTEGER(),
               nullable=False)
        batch_op.drop_column('progress')
        batch_op.drop_column('params')
        batch_op.drop_column('installation_id')

    with op.batch_alter_table('installations', schema=None) as batch_op:
        batch_op.drop_column('calibration_config')

    with op.batch_alter_table('twin_versions', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_twin_versions_tenant_id'))

    op.drop_table('twin_versions')
