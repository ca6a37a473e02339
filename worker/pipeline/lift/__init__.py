"""Lifters: image views or a text prompt in, a sparse voxel structure and a surface out.

The front stage of an image or text job: a lifter returns a :class:`LiftResult` (a
:class:`~worker.pipeline.lift.sparse.SparseStructure` on the [−0.5, 0.5]³ grid, Y up, and
the surface mesh the prompt cloud is sampled from, in the same frame); the job then goes on
exactly like a point-cloud job. Built-ins are registered here explicitly (see
:mod:`worker.pipeline.plugins`); outside packages add theirs through the entry-point group
``meshrag.lifters``.
"""

from __future__ import annotations

import pathlib
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from worker.pipeline.cameras import Camera
from worker.pipeline.lift.sparse import DEFAULT_RESOLUTION, SparseStructure
from worker.pipeline.plugins import PluginNeeds, PluginSpec, Registry, env_path
from worker.pipeline.types import MeshData

#: what a lifter lifts
LiftInput = Literal["image", "text"]


@dataclass(frozen=True)
class ImageView:
    """One decoded view of an image prompt.

    rgba : (h,w,4) uint8, EXIF orientation already applied. ``camera`` is the view's
    camera with the image's size; ``known`` says whether it came from a view label or an
    explicit camera (True) or is a guess for a view labelled ``unknown`` (False). A label
    is one of front, back, left, right, top, bottom, unknown, or ``camera`` for an
    explicit camera.
    """

    rgba: NDArray[np.uint8]
    camera: Camera
    label: str = "front"
    known: bool = True

    def __post_init__(self) -> None:
        if self.rgba.ndim != 3 or self.rgba.shape[2] != 4 or self.rgba.dtype != np.uint8:
            raise ValueError(f"rgba must be (h,w,4) uint8, got {self.rgba.shape} {self.rgba.dtype}")
        h, w = self.rgba.shape[:2]
        if (self.camera.width, self.camera.height) != (w, h):
            raise ValueError(
                f"camera is {self.camera.width}x{self.camera.height}, image is {w}x{h}"
            )


@dataclass(frozen=True)
class LiftResult:
    """structure on the grid; surface : the mesh (same frame) the prompt cloud is sampled
    from; meta : small facts for the job's stats (template name, views used, …).

    ``to_world`` = (centre (3,), scale) places the grid in the cameras' world, world =
    centre + scale · grid, when the views fix an absolute frame (explicit cameras with a
    scale, or perspective); None when they do not (named views, text).
    """

    structure: SparseStructure
    surface: MeshData
    meta: dict[str, str | float | int] = field(default_factory=dict)
    to_world: tuple[tuple[float, float, float], float] | None = None

    def world_surface(self) -> MeshData:
        """The surface in the world frame (the grid frame when there is none)."""
        if self.to_world is None:
            return self.surface
        centre, scale = self.to_world
        return MeshData(np.asarray(centre) + scale * self.surface.vertices, self.surface.faces)


class Lifter(Protocol):
    def lift_images(self, views: list[ImageView], seed: int) -> LiftResult:
        """1 to 8 views of one object -> its structure. Raises ValueError on bad input."""
        ...

    def lift_text(self, text: str, seed: int) -> LiftResult:
        """A description -> a structure. Raises ValueError on bad input."""
        ...


class _GridConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    resolution: int = Field(default=DEFAULT_RESOLUTION, ge=16, le=256)


class VisualHullConfig(_GridConfig):
    """Silhouette carving (see ``visual_hull.py``)."""

    alpha_threshold: int = Field(
        default=128, ge=1, le=255, description="alpha at or above which a pixel is the object"
    )
    background_tolerance: float = Field(
        default=0.08,
        gt=0.0,
        le=1.0,
        description="without alpha: colour distance (0..1) from the border colour that "
        "still counts as background",
    )
    inflation: Literal["auto", "round", "extrude"] = Field(
        default="auto",
        description="how a lone view gets depth: rounded by the silhouette's distance "
        "field, extruded straight, or (auto) extruded when the outline is mostly "
        "axis-aligned (furniture, machines) and rounded otherwise",
    )
    rectilinear: float = Field(
        default=0.5,
        ge=0.0,
        le=1.0,
        description="auto: extrude when at least this share of the outline is axis-aligned",
    )


class TextLibraryConfig(_GridConfig):
    """Retrieval over the procedural template library (see ``text_library.py``)."""


class TrellisConfig(_GridConfig):
    """TRELLIS image-to-3D and text-to-3D pipelines (GPU; see ``trellis.py``)."""

    image_model: pathlib.Path | None = Field(
        default_factory=lambda: env_path("MESHRAG_TRELLIS_IMAGE_PATH"),
        description="local folder of TRELLIS-image-large (pipeline.json and ckpts/)",
    )
    text_model: pathlib.Path | None = Field(
        default_factory=lambda: env_path("MESHRAG_TRELLIS_TEXT_PATH"),
        description="local folder of TRELLIS-text-large (or -base, -xlarge)",
    )
    device: str = "cuda"
    sparse_structure_steps: int = Field(default=12, ge=1, le=100)
    sparse_structure_cfg: float = Field(default=7.5, ge=0.0, le=20.0)
    slat_steps: int = Field(default=12, ge=1, le=100)
    slat_cfg: float | None = Field(
        default=None,
        ge=0.0,
        le=20.0,
        description="SLAT guidance strength; default as upstream's examples: 3.0 for images, "
        "7.5 for text",
    )
    multi_image_mode: Literal["stochastic", "multidiffusion"] = "stochastic"


LIFTERS: Registry[Lifter] = Registry("lifter", "meshrag.lifters")

LIFTERS.register(
    PluginSpec(
        name="visual_hull",
        config=VisualHullConfig,
        needs=PluginNeeds(device="cpu", inputs=["image"]),
        target="worker.pipeline.lift.visual_hull:VisualHullLifter",
        summary="silhouettes carved through the grid; a lone view inflated",
    )
)
LIFTERS.register(
    PluginSpec(
        name="text_library",
        config=TextLibraryConfig,
        needs=PluginNeeds(device="cpu", inputs=["text"]),
        target="worker.pipeline.lift.text_library:TextLibraryLifter",
        summary="the best-matching procedural template, shaped by what the text names",
    )
)
LIFTERS.register(
    PluginSpec(
        name="trellis",
        config=TrellisConfig,
        needs=PluginNeeds(device="gpu", inputs=["image", "text"], normalization="trellis"),
        target="worker.pipeline.lift.trellis:TrellisLifter",
        summary="TRELLIS image/text to 3D (weights from a local path)",
    )
)

#: the lifter a prompt kind gets when the request names none
DEFAULT_LIFTERS: dict[LiftInput, str] = {"image": "visual_hull", "text": "text_library"}


def lifter_for(kind: LiftInput, name: str | None) -> PluginSpec[Lifter]:
    """The named lifter (default for ``kind`` when None); refuses one that cannot lift it."""
    spec = LIFTERS.get(name or DEFAULT_LIFTERS[kind])
    if kind not in spec.needs.inputs:
        from schemas.errors import InvalidRequest

        raise InvalidRequest(
            f"lifter {spec.name!r} lifts {', '.join(spec.needs.inputs) or 'nothing'}, "
            f"not {kind} prompts"
        )
    return spec
