"""Indexes for listings: assets and jobs newest first, assets by name
(``Client.assets``, ``Client.jobs``).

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
    op.create_index("ix_assets_created_at", "assets", ["created_at"])
    op.create_index("ix_assets_name", "assets", ["name"])
    op.create_index("ix_jobs_created_at", "jobs", ["created_at"])


def downgrade() -> None:
    op.drop_index("ix_jobs_created_at", table_name="jobs")
    op.drop_index("ix_assets_name", table_name="assets")
    op.drop_index("ix_assets_created_at", table_name="assets")
