"""Versions, manifests and history."""

from __future__ import annotations

import uuid
from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from schemas.blobs import BlobRef
from schemas.paging import cursor_field, page_cursor


class PartManifest(BaseModel):
    """One part of a version: its mesh in the generator's frame and where it sits.

    ``part_id`` names the part across versions: a part an edit keeps keeps its id (and its
    mesh blob), so ``diff`` can tell kept parts from added and removed ones.
    """

    part_id: str = Field(default="", max_length=64, description="stable across versions")
    index: int = Field(ge=0)
    mesh: BlobRef = Field(description="part mesh (PLY) in the generator's own frame")
    transform: list[list[float]] = Field(description="4x4 row-major T_final, part frame -> asset")
    segment: int = Field(ge=0, description="label of the source segment in the prompt cloud")
    points: int = Field(ge=0, description="prompt points in the segment")
    generator: str
    seed: int
    faces: int = Field(ge=0)
    pruned_faces: int = Field(
        default=0, ge=0, description="faces the generator made that no prompt point supports"
    )
    icp_fitness: float | None = None
    icp_rmse: float | None = None


class VersionManifest(BaseModel):
    asset_id: uuid.UUID
    version: int = Field(ge=1)
    parent_version: int | None = None
    job_id: uuid.UUID | None = None
    segmenter: str
    generator: str
    seed: int
    prompt: BlobRef | None = Field(
        default=None,
        description="the prompt: the cloud or mesh file; for image and text prompts the "
        "prompt's JSON (image views name their own blobs)",
    )
    prompt_kind: str = "point_cloud"
    images: list[BlobRef] = Field(default_factory=list, description="image prompts' views")
    lifter: str | None = None
    structure: BlobRef | None = Field(
        default=None, description="image/text prompts: the sparse voxel structure (.npz)"
    )
    cloud: BlobRef | None = Field(
        default=None, description="image/text prompts: the cloud sampled from the structure"
    )
    segmentation: BlobRef | None = None
    #: edits: the version edited, what guided it, and the 4x4 alignment of the base onto
    #: the guidance. Parts are in the asset's frame (kept ones keep their transforms); the
    #: ``cloud`` and ``structure`` of image guidance stay in the guidance's frame, which
    #: the alignment maps the asset's frame onto
    base_version: int | None = None
    edit: dict[str, Any] | None = None
    parts: list[PartManifest]


class VersionDiff(BaseModel):
    """Parts of version ``b`` against version ``a`` of one asset, by part id."""

    asset_id: uuid.UUID
    a: int
    b: int
    added: list[str] = Field(description="part ids in b and not in a")
    removed: list[str] = Field(description="part ids in a and not in b")
    kept: list[str] = Field(description="part ids in both with the same mesh blob")
    moved: list[str] = Field(default_factory=list, description="kept parts whose transform differs")


class VersionInfo(BaseModel):
    asset_id: uuid.UUID
    version_id: uuid.UUID
    number: int
    parent: int | None
    job_id: uuid.UUID | None
    created_at: datetime
    message: str | None
    parts: int
    faces: int
    mesh: BlobRef
    manifest: BlobRef


class AssetInfo(BaseModel):
    asset_id: uuid.UUID
    name: str | None
    head: int | None
    created_at: datetime

    @cursor_field()  # type: ignore[prop-decorator]
    @property
    def cursor(self) -> str:
        """Where a page that ends with this asset ends: give it as ``before`` for the
        next page (it works on after the asset is deleted: :mod:`schemas.paging`). In the
        JSON dump too, for a backend that hands it to its page."""
        return page_cursor(self.created_at, self.asset_id)


class AssetDeleted(BaseModel):
    """What deleting an asset removed: the asset, its versions and its jobs (their blobs
    stay until ``meshrag gc`` finds nothing refers to them), and which of those jobs the
    delete canceled first (asked with ``cancel``; counted in ``jobs``)."""

    asset_id: uuid.UUID
    name: str | None
    versions: int
    jobs: int
    canceled: list[uuid.UUID] = Field(default_factory=list)
