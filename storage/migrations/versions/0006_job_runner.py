"""jobs.runner: in embedded mode, the process (``host:pid``) whose thread runs the job, so
a job whose process ended (a web server worker recycled, a killed script) is found at
once instead of after MESHRAG_STALE_AFTER_S.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("runner", sa.String(length=200), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("runner")
