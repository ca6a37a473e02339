"""Prompts a job can carry. Point clouds now; images and text join the union later."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.blobs import BlobRef

#: File formats a point-cloud prompt may arrive in. Meshes are sampled to a cloud.
CLOUD_FORMATS = ("ply", "xyz", "txt", "npy", "npz")
MESH_FORMATS = ("obj", "stl", "off", "glb", "gltf", "ply")
PROMPT_FORMATS = tuple(sorted(set(CLOUD_FORMATS) | set(MESH_FORMATS)))


class PointCloudPrompt(BaseModel):
    """A point cloud (optionally with normals) or a mesh to sample one from."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["point_cloud"] = "point_cloud"
    blob: BlobRef
    format: Literal["ply", "xyz", "txt", "npy", "npz", "obj", "stl", "off", "glb", "gltf"]
    filename: str | None = Field(default=None, max_length=255)
    sample_points: int = Field(
        default=8192,
        ge=64,
        le=1_000_000,
        description="points sampled from a mesh prompt (and the cap a cloud is subsampled to)",
    )


Prompt = Annotated[PointCloudPrompt, Field(discriminator="kind")]
