"""The trivial segmenter: the whole object is one part."""

from __future__ import annotations

import numpy as np

from worker.pipeline.segment import WholeConfig
from worker.pipeline.types import IntArray, PointCloud


class WholeSegmenter:
    def __init__(self, config: WholeConfig) -> None:
        self.config = config

    def segment(self, cloud: PointCloud, seed: int) -> IntArray:
        return np.zeros(len(cloud), dtype=np.int64)
