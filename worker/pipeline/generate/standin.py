"""A fixed-duration stand-in for a GPU generator, for benchmarks of the queue and workers.

It is not a mesh generator: each call sleeps ``seconds_per_call`` (standing for one batched
forward pass, whatever the batch holds) and returns each part's axis-aligned box (12 faces)
in the normalized frame, so retrieval and assembly downstream still run for real. Scaling
benchmarks use it to measure what the service does around generation with many GPU workers
on a machine that has none (``benchmarks/scaling.py``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from worker.pipeline.generate import PartOutcome, StandinConfig, each_part
from worker.pipeline.types import MeshData, PointCloud

_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
        [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
    ],
    dtype=np.int64,
)  # fmt: skip


def box_of(part: PointCloud) -> MeshData:
    """The part's axis-aligned box in its normalized frame: vertices (8,3), faces (12,3)."""
    lo, hi = part.points.min(axis=0), part.points.max(axis=0)
    extent = np.maximum(hi - lo, 1e-6)
    return MeshData(_CORNERS * (extent / extent.max()), _FACES.copy())


class StandinGenerator:
    """Sleeps ``seconds_per_call`` per batch, then a box per part (see the module docstring)."""

    normalization = "aabb_center_max_abs_unit"

    def __init__(self, config: StandinConfig) -> None:
        self.config = config

    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        time.sleep(self.config.seconds_per_call)
        return each_part(batch, seeds, lambda part, _s: box_of(part))
