"""Segmenters: a prompt cloud in, one integer label per point out.

Built-ins are registered here explicitly; see :mod:`worker.pipeline.plugins`.
"""

from __future__ import annotations

import pathlib
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from worker.pipeline.plugins import PluginNeeds, PluginSpec, Registry, env_path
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


class GeoDecoderConfig(BaseModel):
    """The geometric mask decoder of Algorithm 1 (see ``geodecoder.py``)."""

    model_config = ConfigDict(extra="forbid")

    neighbours: int = Field(default=10, ge=3, le=64, description="k of the kNN graph")
    tolerance_tight: float = Field(
        default=0.005,
        ge=0.0,
        le=1.0,
        description="convexity tolerance of the tightest of the three nested masks, as a "
        "fraction of the object's box diagonal: how far a point of a part may lie in front "
        "of another point's tangent plane",
    )
    tolerance_mid: float = Field(default=0.02, ge=0.0, le=1.0, description="of the middle mask")
    tolerance_loose: float = Field(
        default=0.06, ge=0.0, le=1.0, description="of the loosest mask (any order: sorted)"
    )

    @property
    def tolerances(self) -> tuple[float, float, float]:
        """The three tolerances, ascending."""
        tight, mid, loose = sorted((self.tolerance_tight, self.tolerance_mid, self.tolerance_loose))
        return tight, mid, loose


class Algorithm1Config(BaseModel):
    """Automatic segmentation by prompts, masks and clustering (P3-SAM's Algorithm 1; see
    ``algorithm1.py``)."""

    model_config = ConfigDict(extra="forbid")

    work_points: int = Field(
        default=2048,
        ge=128,
        le=8192,
        description="points the masks are computed on (farthest point sampling); the rest "
        "follow their nearest neighbour",
    )
    n_prompts: int = Field(default=128, ge=1, le=1024, description="prompt points (FPS)")
    tau_nms: float = Field(
        default=0.9, gt=0.0, le=1.0, description="mask IoU above which a mask joins a cluster"
    )
    drop_clusters_up_to: int = Field(
        default=2, ge=0, description="clusters with at most this many masks are dropped"
    )
    box_iou_merge: float = Field(
        default=0.5, gt=0.0, le=1.0, description="box IoU above which clusters merge"
    )
    tau_recover: float = Field(
        default=0.7,
        gt=0.0,
        le=1.0,
        description="a discarded mask comes back when more than this share of it is unassigned",
    )
    min_part_points: int = Field(
        default=16,
        ge=1,
        description="connected pieces of a label under this many work points join a neighbour",
    )
    decoder: GeoDecoderConfig = Field(default_factory=GeoDecoderConfig)


SEGMENTERS.register(
    PluginSpec(
        name="algorithm1",
        config=Algorithm1Config,
        needs=PluginNeeds(device="cpu", normals=True),
        target="worker.pipeline.segment.algorithm1:Algorithm1Segmenter",
        summary="P3-SAM's automatic segmentation (prompts, 3 masks each, NMS, merge, recover) "
        "with a geometric decoder: nested convex regions scored by crease-bounded boundaries",
    )
)


# -- P3-SAM (GPU) ---------------------------------------------------------------------------
# Its implementation imports torch; this config and spec stay light.


def _p3sam_algorithm1() -> Algorithm1Config:
    # Upstream's automatic mode prompts 400 FPS points (demo/auto_mask.py).
    return Algorithm1Config(work_points=8192, n_prompts=400)


class P3SamConfig(BaseModel):
    """P3-SAM's network (Sonata features, mask and IoU heads) as the decoder of Algorithm 1
    (see ``p3sam.py``)."""

    model_config = ConfigDict(extra="forbid")

    weights: pathlib.Path | None = Field(
        default_factory=lambda: env_path("MESHRAG_P3SAM_WEIGHTS"),
        description="local checkpoint file or directory; default $MESHRAG_P3SAM_WEIGHTS; "
        "never downloaded",
    )
    device: Literal["cuda", "cpu"] = "cuda"
    point_count: int = Field(
        default=100_000,
        ge=128,
        le=1_000_000,
        description="points the network sees (seeded resampling, as upstream's 100k)",
    )
    prompt_batch: int = Field(
        default=32, ge=1, le=1024, description="prompts per decoder call (upstream 32)"
    )
    algorithm1: Algorithm1Config = Field(default_factory=_p3sam_algorithm1)


SEGMENTERS.register(
    PluginSpec(
        name="p3sam",
        config=P3SamConfig,
        needs=PluginNeeds(
            device="gpu",
            normals=True,
            points=100_000,
            normalization="aabb_center_max_half_extent",
            batch_size=32,
        ),
        target="worker.pipeline.segment.p3sam:P3SamSegmenter",
        summary="P3-SAM's automatic segmentation (Algorithm 1) with its network as the decoder: "
        "Sonata point features, three masks and IoU scores per prompt point",
    )
)
