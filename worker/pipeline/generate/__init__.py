"""Generators: one mesh per part, called on batches of parts.

A generator sees each part's points in the world frame and normalizes them to its own
convention (declared in ``needs.normalization``); it returns each mesh in its own output
frame. Placing the mesh back is retrieval's job (:mod:`worker.pipeline.retrieve`).
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from worker.pipeline.plugins import PluginNeeds, PluginSpec, Registry, env_path
from worker.pipeline.types import MeshData, PointCloud


@dataclass(frozen=True)
class PartOutcome:
    """The result for one part of a batch: a mesh, or why there is none."""

    mesh: MeshData | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.mesh is not None


def check_seeds(batch: Sequence[object], seeds: Sequence[int]) -> None:
    """Raise ValueError unless there is exactly one seed per part of ``batch``."""
    if len(seeds) != len(batch):
        raise ValueError(
            f"{len(seeds)} seeds for a batch of {len(batch)} parts: need one seed per part"
        )


def each_part(
    batch: list[PointCloud], seeds: Sequence[int], make: Callable[[PointCloud, int], MeshData]
) -> list[PartOutcome]:
    """``make(batch[i], seeds[i])`` for every part of a CPU generator's batch, in order.

    One bad part never spoils the batch: whatever qhull, open3d or numpy raise for it
    becomes that part's ``error``, and the loop goes on. Raises ValueError (before any part
    runs) unless ``len(seeds) == len(batch)``.
    """
    check_seeds(batch, seeds)
    outcomes = []
    for part, seed in zip(batch, seeds, strict=True):
        try:
            outcomes.append(PartOutcome(mesh=make(part, seed)))
        except Exception as exc:
            outcomes.append(PartOutcome(mesh=None, error=f"{type(exc).__name__}: {exc}"))
    return outcomes


class Generator(Protocol):
    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        """One outcome per input part, same order; never raises for one bad part.

        ``seeds[i]`` is part i's own seed (``len(seeds) == len(batch)``, else ValueError),
        so a part's mesh does not depend on which other parts share its batch: the service
        batches parts of several jobs together. Upstream GPU adapters sample a whole batch
        from torch's global generator and are the exception when they sample (temperature >
        0), unless config ``isolate_rows`` runs their parts one at a time.
        """
        ...


class _FaceBudget(BaseModel):
    """What every CPU generator's config has: the faces a part may take."""

    model_config = ConfigDict(extra="forbid")

    face_budget: int = Field(default=800, ge=4, le=100_000, description="faces per part")


class HullConfig(_FaceBudget):
    pass


class SurfaceConfig(_FaceBudget):
    depth: int = Field(default=6, ge=4, le=10, description="Poisson octree depth")
    trim: float = Field(
        default=0.01, ge=0.0, lt=1.0, description="drop vertices under this density quantile"
    )
    cover_tolerance: float = Field(
        default=0.04, gt=0.0, description="normalized distance a point counts as covered"
    )
    min_cover: float = Field(
        default=0.9, ge=0.0, le=1.0, description="below this share of covered points, use the hull"
    )


class WrapConfig(_FaceBudget):
    face_budget: int = Field(
        default=200, ge=4, le=100_000, description="faces per part after decimation"
    )
    edge: float = Field(
        default=0.12,
        ge=0.03,
        le=2.0,
        description="longest hull edge before projection (normalized; each halving "
        "quadruples the faces subdivided: 0.03 gives a part about 60k)",
    )
    neighbours: int = Field(default=8, ge=1, le=64, description="points per tangent plane")
    rounds: int = Field(default=2, ge=0, le=10, description="projection passes")


class AutoConfig(_FaceBudget):
    concavity: float = Field(
        default=0.03, gt=0.0, description="hull when the part's hull stays this close to it"
    )
    concave: Literal["wrap", "surface"] = Field(
        default="wrap", description="generator for the parts that are not nearly convex"
    )


class StandinConfig(BaseModel):
    """The benchmark stand-in for a GPU generator (see ``standin.py``)."""

    model_config = ConfigDict(extra="forbid")

    seconds_per_call: float = Field(default=0.5, gt=0.0, le=600.0)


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
GENERATORS.register(
    PluginSpec(
        name="surface",
        config=SurfaceConfig,
        needs=PluginNeeds(
            device="cpu", normals=True, normalization="aabb_center_max_abs_unit", batch_size=64
        ),
        target="worker.pipeline.generate.surface:SurfaceGenerator",
        summary="Poisson surface of the part, trimmed and decimated to the face budget",
    )
)
GENERATORS.register(
    PluginSpec(
        name="wrap",
        config=WrapConfig,
        needs=PluginNeeds(
            device="cpu", normals=True, normalization="aabb_center_max_abs_unit", batch_size=64
        ),
        target="worker.pipeline.generate.wrap:WrapGenerator",
        summary="convex hull shrink-wrapped onto the part's points, decimated to the budget",
    )
)
GENERATORS.register(
    PluginSpec(
        name="auto",
        config=AutoConfig,
        needs=PluginNeeds(
            device="cpu", normals=True, normalization="aabb_center_max_abs_unit", batch_size=64
        ),
        target="worker.pipeline.generate.surface:AutoGenerator",
        summary="hull for nearly convex parts, wrap (or surface) for the others",
    )
)
GENERATORS.register(
    PluginSpec(
        name="standin",
        config=StandinConfig,
        needs=PluginNeeds(device="cpu", normalization="aabb_center_max_abs_unit", batch_size=64),
        target="worker.pipeline.generate.standin:StandinGenerator",
        summary="benchmarks only: a fixed-duration stand-in for a GPU generator (sleeps, "
        "then a box per part)",
    )
)

# -- autoregressive mesh models (GPU) -------------------------------------------------------
# Their implementations import torch; these configs and specs stay light.


class AutoregressiveConfig(BaseModel):
    """Settings both autoregressive generators share; see their subclasses for defaults."""

    model_config = ConfigDict(extra="forbid")

    weights: pathlib.Path | None = Field(
        default=None, description="local checkpoint file or directory; never downloaded"
    )
    device: Literal["cuda", "cpu"] = "cuda"
    dtype: Literal["auto", "float32", "float16", "bfloat16"] = Field(
        default="auto", description="auto: float16 on CUDA, float32 on CPU"
    )
    batch_size: int = Field(default=8, ge=1, le=64, description="parts per network call")
    max_new_tokens: int = Field(default=10_000, ge=9, le=200_000, description="tokens per part")
    temperature: float = Field(default=0.5, ge=0.0, le=10.0, description="0: greedy decoding")
    top_k: int = Field(default=50, ge=0, description="0: no top-k filter")
    top_p: float = Field(default=0.95, gt=0.0, le=1.0)
    face_budget: int = Field(default=800, ge=1, le=100_000, description="faces per part")
    isolate_rows: bool = Field(
        default=False,
        description="with temperature > 0 and a network that samples the whole batch from "
        "one generator (the upstream adapters): true runs each part alone, seeded with its "
        "own seed, so its mesh depends on its seed only (up to batch-size times more network "
        "calls); false (default) makes one call per batch, and a part's mesh then depends on "
        "the parts batched with it",
    )


class MeshAnythingConfig(AutoregressiveConfig):
    """MeshAnything V2. Defaults as upstream ``main.py``: greedy decoding (its ``--sampling``
    uses temperature 1, top-k 50, top-p 0.95) and room for its 1600-face maximum."""

    weights: pathlib.Path | None = Field(
        default_factory=lambda: env_path("MESHRAG_MESHANYTHING_WEIGHTS"),
        description="local checkpoint; default $MESHRAG_MESHANYTHING_WEIGHTS",
    )
    max_new_tokens: int = Field(default=10_083, ge=9, le=200_000, description="tokens per part")
    temperature: float = Field(default=0.0, ge=0.0, le=10.0, description="0: greedy decoding")


class BptConfig(AutoregressiveConfig):
    """BPT. Defaults as upstream ``main.py``: temperature 0.5, top-k 50, top-p 0.95,
    and its ``max_seq_len`` of 10000 tokens."""

    weights: pathlib.Path | None = Field(
        default_factory=lambda: env_path("MESHRAG_BPT_WEIGHTS"),
        description="local checkpoint; default $MESHRAG_BPT_WEIGHTS",
    )


GENERATORS.register(
    PluginSpec(
        name="meshanything_v2",
        config=MeshAnythingConfig,
        needs=PluginNeeds(
            device="gpu",
            normals=True,
            points=8192,
            normalization="aabb_center_max_abs_x0.9995",
            batch_size=8,
        ),
        target="worker.pipeline.generate.meshanything:MeshAnythingGenerator",
        summary="MeshAnything V2 (adjacent mesh tokenization), output in the unit part frame",
    )
)

GENERATORS.register(
    PluginSpec(
        name="bpt",
        config=BptConfig,
        needs=PluginNeeds(
            device="gpu",
            normals=True,
            points=4096,
            normalization="aabb_center_longest_side_pm0.95",
            batch_size=8,
        ),
        target="worker.pipeline.generate.bpt:BptGenerator",
        summary="BPT (blocked and patchified tokenization), output in the unit part frame",
    )
)
