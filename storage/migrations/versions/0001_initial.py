"""initial schema: blobs, assets, asset_versions, jobs, parts

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    op.create_table(
        "blobs",
        sa.Column("key", sa.String(64), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("media_type", sa.String(100), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("key", name="pk_blobs"),
    )
    op.create_table(
        "assets",
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("name", sa.String(200), nullable=True),
        sa.Column("head_version_id", sa.Uuid(), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_assets"),
        # SQLite accepts a forward reference; PostgreSQL gets the key below.
        *(
            [
                sa.ForeignKeyConstraint(
                    ["head_version_id"], ["asset_versions.id"], name="fk_assets_head_version"
                )
            ]
            if sqlite
            else []
        ),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("stage", sa.String(32), nullable=True),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("priority", sa.Integer(), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.JSON(), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("idempotency_key", sa.String(200), nullable=True),
        sa.Column("request_hash", sa.String(64), nullable=False),
        sa.Column("stage_seconds", sa.JSON(), nullable=False),
        sa.Column("task_seconds", sa.JSON(), nullable=False),
        sa.Column("asset_id", sa.Uuid(), nullable=True),
        sa.Column("base_version_id", sa.Uuid(), nullable=True),
        sa.Column("segmentation_key", sa.String(64), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
        sa.Column("started_at", TS, nullable=True),
        sa.Column("finished_at", TS, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_jobs"),
        sa.ForeignKeyConstraint(["asset_id"], ["assets.id"], name="fk_jobs_asset_id_assets"),
        *(
            [
                sa.ForeignKeyConstraint(
                    ["base_version_id"], ["asset_versions.id"], name="fk_jobs_base_version"
                )
            ]
            if sqlite
            else []
        ),
        sa.UniqueConstraint("idempotency_key", name="uq_jobs_idempotency_key"),
    )
    op.create_index("ix_jobs_status", "jobs", ["status"])
    op.create_index("ix_jobs_asset_id", "jobs", ["asset_id"])
    op.create_table(
        "asset_versions",
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("asset_id", sa.Uuid(), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("parent_id", sa.Uuid(), nullable=True),
        sa.Column("job_id", sa.Uuid(), nullable=True),
        sa.Column("mesh_key", sa.String(64), nullable=False),
        sa.Column("manifest_key", sa.String(64), nullable=False),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_asset_versions"),
        sa.ForeignKeyConstraint(
            ["asset_id"], ["assets.id"], name="fk_asset_versions_asset_id_assets"
        ),
        sa.ForeignKeyConstraint(
            ["parent_id"], ["asset_versions.id"], name="fk_asset_versions_parent_id_asset_versions"
        ),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name="fk_asset_versions_job_id_jobs"),
        sa.ForeignKeyConstraint(
            ["mesh_key"], ["blobs.key"], name="fk_asset_versions_mesh_key_blobs"
        ),
        sa.ForeignKeyConstraint(
            ["manifest_key"], ["blobs.key"], name="fk_asset_versions_manifest_key_blobs"
        ),
        sa.UniqueConstraint("asset_id", "number", name="uq_asset_versions_number"),
    )
    op.create_index("ix_asset_versions_asset_id", "asset_versions", ["asset_id"])
    op.create_table(
        "parts",
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("job_id", sa.Uuid(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("batch", sa.Integer(), nullable=False),
        sa.Column("segment", sa.Integer(), nullable=False),
        sa.Column("point_count", sa.Integer(), nullable=False),
        sa.Column("points_key", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("mesh_key", sa.String(64), nullable=True),
        sa.Column("faces", sa.Integer(), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("seconds", sa.Float(), nullable=True),
        sa.Column("updated_at", TS, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_parts"),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name="fk_parts_job_id_jobs"),
        sa.UniqueConstraint("job_id", "index", name="uq_parts_job_index"),
    )
    op.create_index("ix_parts_job_id", "parts", ["job_id"])
    if not sqlite:
        op.create_foreign_key(
            "fk_assets_head_version", "assets", "asset_versions", ["head_version_id"], ["id"]
        )
        op.create_foreign_key(
            "fk_jobs_base_version", "jobs", "asset_versions", ["base_version_id"], ["id"]
        )


def downgrade() -> None:
    sqlite = op.get_bind().dialect.name == "sqlite"
    if not sqlite:
        op.drop_constraint("fk_jobs_base_version", "jobs", type_="foreignkey")
        op.drop_constraint("fk_assets_head_version", "assets", type_="foreignkey")
    for table in ("parts", "asset_versions", "jobs", "assets", "blobs"):
        op.drop_table(table)
