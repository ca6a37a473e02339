"""Reading GLBs back in tests: each mesh node's vertices in the world frame."""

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
