"""SQLAlchemy 2 models: assets, their versions, jobs, parts and blobs.

The schema itself is created by Alembic (``storage/migrations``); these classes must match
the latest migration (a test compares them).
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    Uuid,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def as_utc(t: datetime) -> datetime:
    """A timestamp read back, in UTC: SQLite hands them back naive (they were written in
    UTC), PostgreSQL in the session's time zone."""
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dict[str, Any]: JSON,
        datetime: DateTime(timezone=True),
    }


class Blob(Base):
    """Every blob the database refers to (content-addressed: key = sha256)."""

    __tablename__ = "blobs"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(BigInteger)
    media_type: Mapped[str] = mapped_column(String(100))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Asset(Base):
    __tablename__ = "assets"
    #: listings are newest first, paged by (created_at, id) (``repo.list_assets``)
    __table_args__ = (
        Index("ix_assets_page", "created_at", "id"),
        Index("ix_assets_name_page", "name", "created_at", "id"),
    )

    id: Mapped[uuid.UUID] = mapped_column(Uuid, primary_key=True, default=uuid.uuid4)
    name: Mapped[str | None] = mapped_column(String(200))
    head_version_id: Mapped[uuid.UUID | None] = mapped_column(
        Uuid, ForeignKey("asset_versions.id", use_alter=True, name="fk_assets_head_version")
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class AssetVersion(Base):
    __tablename__ = "asset_versions"
    __table_args__ = (UniqueConstraint("asset_id", "number", name="uq_asset_versions_number"),)

    id: Mapped[uuid.UUID] = mapped_column(Uuid, primary_key=True, default=uuid.uuid4)
    asset_id: Mapped[uuid.UUID] = mapped_column(Uuid, ForeignKey("assets.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)
    parent_id: Mapped[uuid.UUID | None] = mapped_column(Uuid, ForeignKey("asset_versions.id"))
    job_id: Mapped[uuid.UUID | None] = mapped_column(Uuid, ForeignKey("jobs.id"))
    mesh_key: Mapped[str] = mapped_column(String(64), ForeignKey("blobs.key"))
    manifest_key: Mapped[str] = mapped_column(String(64), ForeignKey("blobs.key"))
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    message: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    #: listings are newest first, paged by (created_at, id) (``repo.list_jobs``): all jobs,
    #: an asset's, those in some states (the last two also serve lookups by asset, status)
    __table_args__ = (
        Index("ix_jobs_page", "created_at", "id"),
        Index("ix_jobs_asset_page", "asset_id", "created_at", "id"),
        Index("ix_jobs_status_page", "status", "created_at", "id"),
    )

    id: Mapped[uuid.UUID] = mapped_column(Uuid, primary_key=True, default=uuid.uuid4)
    kind: Mapped[str] = mapped_column(String(32), default="generate")
    status: Mapped[str] = mapped_column(String(16), default="queued")
    stage: Mapped[str | None] = mapped_column(String(32))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    priority: Mapped[int] = mapped_column(Integer, default=5)
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True)
    request_hash: Mapped[str] = mapped_column(String(64))
    stage_seconds: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    task_seconds: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    asset_id: Mapped[uuid.UUID | None] = mapped_column(Uuid, ForeignKey("assets.id"))
    base_version_id: Mapped[uuid.UUID | None] = mapped_column(
        Uuid, ForeignKey("asset_versions.id", use_alter=True, name="fk_jobs_base_version")
    )
    segmentation_key: Mapped[str | None] = mapped_column(String(64))
    #: image/text prompts: {"lifter", "prompt", "images", "structure", "cloud", "meta"}
    lift: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: edits: the plan (base, alignment, kept parts, what guided it)
    edit: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    #: set by a cancel while the job runs; workers check it between stages and batches
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    #: embedded mode: the process (``host:pid``) whose thread runs the job; None on Celery
    runner: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[datetime | None] = mapped_column()
    finished_at: Mapped[datetime | None] = mapped_column()


class Part(Base):
    """One part of a job: pending → claimed (by one generator call, under a lease) → done
    or failed."""

    __tablename__ = "parts"
    __table_args__ = (
        UniqueConstraint("job_id", "index", name="uq_parts_job_index"),
        Index("ix_parts_pool_status", "pool", "status"),
    )

    id: Mapped[uuid.UUID] = mapped_column(Uuid, primary_key=True, default=uuid.uuid4)
    job_id: Mapped[uuid.UUID] = mapped_column(Uuid, ForeignKey("jobs.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    batch: Mapped[int] = mapped_column(Integer)
    segment: Mapped[int] = mapped_column(Integer)
    point_count: Mapped[int] = mapped_column(Integer)
    points_key: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), default="pending")
    mesh_key: Mapped[str | None] = mapped_column(String(64))
    faces: Mapped[int | None] = mapped_column(Integer)
    error: Mapped[str | None] = mapped_column(Text)
    seconds: Mapped[float | None] = mapped_column(Float)
    #: deliveries of this part's generation (a part that kills its worker stops after N)
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: which parts may share a generator call: the generator's name and config
    pool: Mapped[str | None] = mapped_column(String(500))
    #: the part's own generation seed (the job's seed plus the part's index)
    seed: Mapped[int | None] = mapped_column(BigInteger)
    #: the generator call that holds (or held) the part; its worker; the lease's last renewal
    claim: Mapped[uuid.UUID | None] = mapped_column(Uuid)
    claimed_by: Mapped[str | None] = mapped_column(String(200))
    claimed_at: Mapped[datetime | None] = mapped_column()
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
