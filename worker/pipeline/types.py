"""Typed values passed between pipeline stages."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class PointCloud:
    """points : (n,3) float64; normals : (n,3) float64 unit vectors, or None."""

    points: FloatArray
    normals: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (n,3), got {self.points.shape}")
        if self.normals is not None and self.normals.shape != self.points.shape:
            raise ValueError(
                f"normals must match points {self.points.shape}, got {self.normals.shape}"
            )

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> PointCloud:
        return PointCloud(self.points[index], None if self.normals is None else self.normals[index])


@dataclass(frozen=True)
class MeshData:
    """vertices : (v,3) float64; faces : (f,3) int64 indices into vertices."""

    vertices: FloatArray
    faces: IntArray
    meta: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (v,3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be (f,3), got {self.faces.shape}")

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])
