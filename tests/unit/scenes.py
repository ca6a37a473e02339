"""Scenes for tests: a two-box mesh file to import, and reading GLBs back (each mesh node's
vertices in the world frame)."""

from __future__ import annotations

import io

import numpy as np
import trimesh
from numpy.typing import NDArray


def world_vertices(scene: trimesh.Scene | bytes) -> dict[str, NDArray[np.float64]]:
    """Each mesh node's vertices (v,3) in the world frame (its node pose applied), by
    node name; ``scene`` a loaded scene or GLB bytes (loaded without processing)."""
    if isinstance(scene, bytes):
        scene = trimesh.load(io.BytesIO(scene), file_type="glb", process=False)
    out = {}
    for node in scene.graph.nodes_geometry:
        pose, geometry = scene.graph[node]
        out[node] = trimesh.transform_points(scene.geometry[geometry].vertices, pose)
    return out


def two_boxes_obj() -> bytes:
    """An OBJ of two separate boxes (two connected components: two parts on import)."""
    a = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    b = trimesh.creation.box(extents=[0.5, 2.0, 0.5])
    b.apply_translation([3.0, 0.0, 0.0])
    data = trimesh.util.concatenate([a, b]).export(file_type="obj")
    return data.encode() if isinstance(data, str) else data
