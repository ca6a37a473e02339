"""parts.pool, parts.seed, parts.claim, parts.claimed_by, parts.claimed_at: GPU workers
claim pending parts (their own job's and, to fill a batch, other jobs' with the same
generator) under a lease that a lost worker stops renewing.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("parts", sa.Column("pool", sa.String(length=500), nullable=True))
    op.add_column("parts", sa.Column("seed", sa.BigInteger(), nullable=True))
    op.add_column("parts", sa.Column("claim", sa.Uuid(), nullable=True))
    op.add_column("parts", sa.Column("claimed_by", sa.String(length=200), nullable=True))
    op.add_column("parts", sa.Column("claimed_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index("ix_parts_pool_status", "parts", ["pool", "status"])


def downgrade() -> None:
    op.drop_index("ix_parts_pool_status", table_name="parts")
    with op.batch_alter_table("parts") as batch:
        for column in ("claimed_at", "claimed_by", "claim", "seed", "pool"):
            batch.drop_column(column)
