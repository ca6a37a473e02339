"""Segmenters: a prompt cloud in, one integer label per point out.

Built-ins are registered here explicitly; see :mod:`worker.pipeline.plugins`.
"""

from __future__ import annotations

from typing import Protocol

from pydantic import BaseModel, ConfigDict, Field

from worker.pipeline.plugins import PluginNeeds, PluginSpec, Registry
from worker.pipeline.types import IntArray, PointCloud


class Segmenter(Protocol):
    def segment(self, cloud: PointCloud, seed: int) -> IntArray:
        """Labels : (n,) int64 in 0..k-1, every label used, label 0 the largest part."""
        ...


class WholeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ConvexConfig(BaseModel):
    """Approximate convex decomposition of a point cloud (see ``convex.py``)."""

    model_config = ConfigDict(extra="forbid")

    max_parts: int = Field(default=24, ge=1, le=256)
    concavity: float = Field(
        default=0.02,
        gt=0.0,
        le=1.0,
        description="stop splitting a part once its hull lies within this fraction of the "
        "object's box diagonal of its points (95th percentile)",
    )
    min_points: int = Field(default=48, ge=8, description="smallest part kept, in points")
    work_points: int = Field(
        default=4096,
        ge=256,
        le=65536,
        description="points the decomposition runs on; the rest follow their nearest neighbour",
    )
    neighbours: int = Field(default=10, ge=3, le=64, description="k of the kNN graph")


SEGMENTERS: Registry[Segmenter] = Registry("segmenter", "meshrag.segmenters")

SEGMENTERS.register(
    PluginSpec(
        name="whole",
        config=WholeConfig,
        needs=PluginNeeds(device="cpu"),
        target="worker.pipeline.segment.whole:WholeSegmenter",
        summary="the whole object as one part (the baseline)",
    )
)
SEGMENTERS.register(
    PluginSpec(
        name="convex",
        config=ConvexConfig,
        needs=PluginNeeds(device="cpu", normals=False),
        target="worker.pipeline.segment.convex:ConvexSegmenter",
        summary="approximate convex decomposition from points alone (kNN graph, spectral splits)",
    )
)
