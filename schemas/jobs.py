"""Job status and results as the database records them."""

from __future__ import annotations

import uuid
from datetime import datetime
from enum import StrEnum
from typing import Literal

from pydantic import BaseModel, Field

from schemas.blobs import BlobRef
from schemas.errors import ErrorInfo
from schemas.paging import cursor_field, page_cursor


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    canceled = "canceled"

    @property
    def finished(self) -> bool:
        return self in (JobState.succeeded, JobState.failed, JobState.canceled)


class Stage(StrEnum):
    """Stage names, in job order. ``stage_seconds`` keys are these values."""

    load = "load"
    lift = "lift"
    #: an edit's alignment of the base to the guidance and the residual (in ``stage_seconds``
    #: only: it runs inside the job's load step)
    align = "align"
    segment = "segment"
    generate = "generate"
    retrieve = "retrieve"
    assemble = "assemble"
    store = "store"


class JobResult(BaseModel):
    asset_id: uuid.UUID
    version: int = Field(ge=1)
    version_id: uuid.UUID
    parent_version: int | None = None
    mesh: BlobRef
    manifest: BlobRef
    parts: int = Field(ge=0)
    faces: int = Field(ge=0)
    vertices: int = Field(ge=0)
    stage_seconds: dict[str, float] = Field(default_factory=dict)


class JobStatus(BaseModel):
    job_id: uuid.UUID
    asset_id: uuid.UUID | None
    kind: Literal["generate", "edit"] = Field(
        default="generate", description="a new version from a prompt, or an edit of one"
    )
    state: JobState
    stage: str | None = None
    progress: float = Field(ge=0.0, le=1.0, default=0.0)
    attempts: int = 0
    error: ErrorInfo | None = None
    result: JobResult | None = None
    stage_seconds: dict[str, float] = Field(
        default_factory=dict, description="compute seconds per pipeline stage"
    )
    task_seconds: dict[str, float] = Field(
        default_factory=dict,
        description="wall seconds inside each task (plan, generate summed over batches, "
        "finalize); the job's wall time minus these is time spent queued",
    )
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None = None

    @cursor_field()  # type: ignore[prop-decorator]
    @property
    def cursor(self) -> str:
        """Where a page that ends with this job ends: give it as ``before`` for the next
        page (it works on after the job is deleted: :mod:`schemas.paging`). In the JSON
        dump too, for a backend that hands it to its page."""
        return page_cursor(self.created_at, self.job_id)


class JobEvent(BaseModel):
    """One change of a job, as :meth:`worker.client.Client.events` yields them: what a UI
    shows while a job runs. The first event is the job as it stands; each later one a
    change of state, stage or progress; the last one a finished state (with the error of
    a failed job, the version of a succeeded one)."""

    job_id: uuid.UUID
    asset_id: uuid.UUID | None
    state: JobState
    stage: str | None = None
    progress: float = Field(ge=0.0, le=1.0)
    at: datetime = Field(description="when the job's row last changed")
    error: ErrorInfo | None = None
    version: int | None = Field(default=None, ge=1, description="the version a job made")

    @classmethod
    def of(cls, status: JobStatus) -> JobEvent:
        """The event that says where ``status`` stands."""
        return cls(
            job_id=status.job_id,
            asset_id=status.asset_id,
            state=status.state,
            stage=None if status.state.finished else status.stage,
            progress=status.progress,
            at=status.updated_at,
            error=status.error,
            version=status.result.version if status.result else None,
        )
