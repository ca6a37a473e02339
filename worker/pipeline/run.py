"""The whole method on arrays, in one call: segment → generate (batched) → retrieve → assemble.

What a job does across its tasks, without the database: used by the evaluation, the
benchmarks and anyone embedding the method as a library.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.requests import DEFAULT_GENERATOR, DEFAULT_PRUNE, DEFAULT_SEGMENTER
from worker.pipeline.assemble import place
from worker.pipeline.retrieve import Pose, retrieve_pose
from worker.pipeline.stages import PartCloud, make_batches, split_parts
from worker.pipeline.types import IntArray, MeshData, PointCloud


@dataclass
class PipelineResult:
    """One run. ``meshes[i]`` is part i in its generator's frame (None: it failed, see
    ``errors[i]``); ``poses[i]`` places it; ``placed`` holds the placed meshes that exist,
    without the faces no prompt point supports (``worker.pipeline.prune``); ``unpruned``
    the same placed meshes with every face."""

    labels: IntArray  # (n,) segment label per prompt point
    parts: list[PartCloud]
    meshes: list[MeshData | None]
    errors: list[str | None]
    poses: list[Pose | None]
    placed: list[MeshData]
    seconds: dict[str, float] = field(default_factory=dict)
    generator_calls: int = 0
    unpruned: list[MeshData] = field(default_factory=list)

    @property
    def faces(self) -> int:
        return sum(m.n_faces for m in self.placed)


def segment_cloud(
    cloud: PointCloud, segmenter: str, config: dict[str, Any] | None, seed: int
) -> tuple[IntArray, list[PartCloud]]:
    """(labels (n,), one PartCloud per label)."""
    from worker.pipeline.segment import SEGMENTERS

    labels = np.asarray(SEGMENTERS.get(segmenter).build(config).segment(cloud, seed), np.int64)
    return labels, split_parts(cloud, labels)


def generate_parts(
    parts: list[PartCloud],
    generator: str,
    config: dict[str, Any] | None,
    batch_size: int,
    seed: int,
) -> tuple[list[MeshData | None], list[str | None], int]:
    """One generator call per batch: (meshes, errors, number of calls).

    Part k gets the seed ``seed + k``, k its index among ``parts`` (not its position in a
    batch), as in the service, so its mesh does not depend on ``batch_size`` (see
    :class:`~worker.pipeline.generate.Generator` for the one exception).
    """
    from worker.pipeline.generate import GENERATORS

    gen = GENERATORS.get(generator).build(config)
    meshes: list[MeshData | None] = [None] * len(parts)
    errors: list[str | None] = [None] * len(parts)
    batches = make_batches(len(parts), batch_size)
    for members in batches:
        outcomes = gen.generate([parts[i].cloud for i in members], [seed + i for i in members])
        for i, outcome in zip(members, outcomes, strict=True):
            meshes[i], errors[i] = outcome.mesh, outcome.error
    return meshes, errors, len(batches)


def run_pipeline(
    cloud: PointCloud,
    *,
    segmenter: str = DEFAULT_SEGMENTER,
    segmenter_config: dict[str, Any] | None = None,
    generator: str = DEFAULT_GENERATOR,
    generator_config: dict[str, Any] | None = None,
    batch_size: int = 8,
    seed: int = 0,
    icp: bool = True,
    prune: float = DEFAULT_PRUNE,
) -> PipelineResult:
    """cloud : prompt with normals (see ``stages.prepare_cloud``). Seconds per stage are
    wall times of the computation alone."""
    if cloud.normals is None:
        raise ValueError("run_pipeline needs normals; call stages.prepare_cloud first")
    t0 = time.perf_counter()
    labels, parts = segment_cloud(cloud, segmenter, segmenter_config, seed)
    t1 = time.perf_counter()
    meshes, errors, calls = generate_parts(parts, generator, generator_config, batch_size, seed)
    t2 = time.perf_counter()
    poses: list[Pose | None] = []
    placed: list[MeshData] = []
    for i, (part, mesh) in enumerate(zip(parts, meshes, strict=True)):
        if mesh is None:
            poses.append(None)
            continue
        pose = retrieve_pose(mesh, part.cloud, seed=seed + i, icp=icp)
        poses.append(pose)
        placed.append(place(mesh, pose.final))
    t3 = time.perf_counter()
    from worker.pipeline.prune import keep_faces, supported_faces

    keep = supported_faces(placed, cloud.points, prune)
    pruned = [keep_faces(m, k) for m, k in zip(placed, keep, strict=True)]
    t4 = time.perf_counter()
    return PipelineResult(
        labels=labels,
        parts=parts,
        meshes=meshes,
        errors=errors,
        poses=poses,
        placed=pruned,
        seconds={"segment": t1 - t0, "generate": t2 - t1, "retrieve": t3 - t2, "prune": t4 - t3},
        generator_calls=calls,
        unpruned=placed,
    )
