"""Generators: one mesh per part, called on batches of parts.

A generator sees each part's points in the world frame and normalizes them to its own
convention (declared in ``needs.normalization``); it returns each mesh in its own output
frame. Placing the mesh back is retrieval's job (:mod:`worker.pipeline.retrieve`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from pydantic import BaseModel, ConfigDict, Field

from worker.pipeline.plugins import PluginNeeds, PluginSpec, Registry
from worker.pipeline.types import MeshData, PointCloud


@dataclass(frozen=True)
class PartOutcome:
    """The result for one part of a batch: a mesh, or why there is none."""

    mesh: MeshData | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.mesh is not None


class Generator(Protocol):
    def generate(self, batch: list[PointCloud], seed: int) -> list[PartOutcome]:
        """One outcome per input part, same order; never raises for one bad part."""
        ...


class HullConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    face_budget: int = Field(default=800, ge=4, le=100_000, description="faces per part")


GENERATORS: Registry[Generator] = Registry("generator", "meshrag.generators")

GENERATORS.register(
    PluginSpec(
        name="hull",
        config=HullConfig,
        needs=PluginNeeds(
            device="cpu", normals=False, normalization="aabb_center_max_abs_unit", batch_size=64
        ),
        target="worker.pipeline.generate.hull:HullGenerator",
        summary="convex hull of the part, decimated to the face budget",
    )
)
