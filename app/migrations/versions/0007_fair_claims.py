"""jobs: index (tenant_id, started_at) for the fair claim (the tenant served longest ago goes first)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 05:00:00
"""

from __future__ import annotations

from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_jobs_tenant_started", "jobs", ["tenant_id", "started_at"])


def downgrade() -> None:
    op.drop_index("ix_jobs_tenant_started", table_name="jobs")
