"""Indexes for listings, newest first and paged by (created_at, id): assets (all, by
name) and jobs (all, of an asset, in some states). The jobs' indexes on asset_id and
status alone are replaced by the ones that start with them.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-13
"""

from __future__ import annotations

from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_assets_page", "assets", ["created_at", "id"])
    op.create_index("ix_assets_name_page", "assets", ["name", "created_at", "id"])
    op.create_index("ix_jobs_page", "jobs", ["created_at", "id"])
    op.create_index("ix_jobs_asset_page", "jobs", ["asset_id", "created_at", "id"])
    op.create_index("ix_jobs_status_page", "jobs", ["status", "created_at", "id"])
    op.drop_index("ix_jobs_asset_id", table_name="jobs")
    op.drop_index("ix_jobs_status", table_name="jobs")


def downgrade() -> None:
    op.create_index("ix_jobs_status", "jobs", ["status"])
    op.create_index("ix_jobs_asset_id", "jobs", ["asset_id"])
    for name in ("ix_jobs_status_page", "ix_jobs_asset_page", "ix_jobs_page"):
        op.drop_index(name, table_name="jobs")
    op.drop_index("ix_assets_name_page", table_name="assets")
    op.drop_index("ix_assets_page", table_name="assets")
