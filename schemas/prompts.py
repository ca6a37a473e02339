"""Prompts a job can carry: a point cloud (or a mesh to sample), image views, or text.

Image and text prompts are lifted to a sparse voxel structure by the job's front stage
(``worker/pipeline/lift``) and sampled to a cloud; from there every job is the same.
View convention (Y-up world): ``front`` = camera on +Z looking at −Z, image right +X, up +Y;
``back`` = camera on −Z, right −X; ``left`` = camera on −X looking at +X, right +Z, up +Y;
``right`` = camera on +X, right −Z; ``top`` = camera on +Y looking down, right +X, up −Z;
``bottom`` = camera on −Y looking up, right +X, up +Z. Orthographic views of one prompt
share one scale and centre unless their cameras say otherwise.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas.blobs import BlobRef
from schemas.fields import Number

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
    sample_points: Annotated[int, Number] = Field(
        default=8192,
        ge=64,
        le=1_000_000,
        description="points sampled from a mesh prompt (and the cap a cloud is subsampled to)",
    )


#: Image formats an image view may be (sniffed from the bytes, not the file name).
IMAGE_FORMATS = ("png", "jpeg", "webp")
ViewLabel = Literal["front", "back", "left", "right", "top", "bottom", "unknown"]
VIEW_LABELS: tuple[str, ...] = ("front", "back", "left", "right", "top", "bottom", "unknown")
MAX_VIEWS = 8
MAX_TEXT_CHARS = 1000


class CameraSpec(BaseModel):
    """An explicit camera: looks at the origin from azimuth/elevation (degrees).

    azimuth 0, elevation 0 is the front view; azimuth −90 the left; elevation 90 the top.
    Orthographic: the image height spans ``ortho_scale`` world units (unknown: shared with
    the prompt's other views). Perspective: ``fov_deg`` vertical field of view, the camera
    ``distance`` from the origin (in the units where the object is about 1 across).
    """

    model_config = ConfigDict(extra="forbid")

    azimuth: Annotated[float, Number] = Field(default=0.0, ge=-360.0, le=360.0)
    elevation: Annotated[float, Number] = Field(default=0.0, ge=-90.0, le=90.0)
    projection: Literal["orthographic", "perspective"] = "orthographic"
    ortho_scale: Annotated[float, Number] | None = Field(default=None, gt=0.0, le=1e6)
    fov_deg: Annotated[float, Number] = Field(default=40.0, ge=1.0, le=170.0)
    distance: Annotated[float, Number] = Field(default=2.0, gt=0.0, le=1e6)


def all_given(properties: dict[str, Any]) -> dict[str, Any]:
    """A JSON Schema that matches an object holding all of ``properties`` as given (so
    ``{"not": all_given(...)}`` refuses them together; a null one does not count)."""
    return {"required": sorted(properties), "properties": properties}


class ImageViewRef(BaseModel):
    """One view of an image prompt: the stored image and where it was seen from."""

    # the validators' rules, for the JSON Schema (other languages): not both view and camera
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "not": all_given({"view": {"type": "string"}, "camera": {"type": "object"}})
        },
    )

    blob: BlobRef
    view: ViewLabel | None = Field(
        default=None, description="named view; 'unknown' when neither it nor a camera is known"
    )
    camera: CameraSpec | None = None
    filename: str | None = Field(default=None, max_length=255)

    @model_validator(mode="after")
    def _label_or_camera(self) -> ImageViewRef:
        if self.view is not None and self.camera is not None:
            raise ValueError("give a view label or an explicit camera, not both")
        if self.view is None and self.camera is None:
            self.view = "unknown"
        return self


class ImagePrompt(BaseModel):
    """1 to 8 views of one object (PNG, JPEG or WebP images uploaded to the blob store)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["image"] = "image"
    views: list[ImageViewRef] = Field(json_schema_extra={"minItems": 1, "maxItems": MAX_VIEWS})
    sample_points: Annotated[int, Number] = Field(default=8192, ge=64, le=1_000_000)

    @field_validator("views")
    @classmethod
    def _view_count(cls, views: list[ImageViewRef]) -> list[ImageViewRef]:
        if not 1 <= len(views) <= MAX_VIEWS:
            raise ValueError(f"an image prompt needs 1 to {MAX_VIEWS} views, got {len(views)}")
        return views


class TextPrompt(BaseModel):
    """A description of the object, up to 1,000 characters."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["text"] = "text"
    text: str = Field(  # the validator strips, then counts: the pattern says the same
        json_schema_extra={"pattern": rf"^\s*\S([\s\S]{{0,{MAX_TEXT_CHARS - 2}}}\S)?\s*$"}
    )
    sample_points: Annotated[int, Number] = Field(default=8192, ge=64, le=1_000_000)

    @field_validator("text")
    @classmethod
    def _text(cls, text: str) -> str:
        text = text.strip()
        if not text:
            raise ValueError("a text prompt must not be empty")
        if len(text) > MAX_TEXT_CHARS:
            raise ValueError(
                f"a text prompt may have at most {MAX_TEXT_CHARS} characters, got {len(text)}"
            )
        return text


#: a union told apart by ``kind``: the tag is required (each member's default would
#: leave it optional in the JSON Schema; pydantic needs it to choose the member)
TAG_REQUIRED: dict[str, Any] = {"required": ["kind"]}

Prompt = Annotated[
    PointCloudPrompt | ImagePrompt | TextPrompt,
    Field(discriminator="kind", json_schema_extra=TAG_REQUIRED),
]
