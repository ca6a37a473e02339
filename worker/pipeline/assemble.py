"""Assembly: placed part meshes into one scene (GLB, one node per part) or one mesh (OBJ/PLY)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from worker.pipeline.retrieve import apply_transform
from worker.pipeline.types import FloatArray, MeshData

EXPORT_FORMATS = ("glb", "obj", "ply")


def place(mesh: MeshData, transform: FloatArray) -> MeshData:
    """Bake a (4,4) transform into the vertices; a mirroring transform flips the winding."""
    faces = mesh.faces if np.linalg.det(transform[:3, :3]) > 0 else mesh.faces[:, ::-1]
    return MeshData(apply_transform(mesh.vertices, transform), np.ascontiguousarray(faces))


def _trimesh(mesh: MeshData) -> Any:
    import trimesh

    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)


def export_scene(
    parts: Sequence[MeshData], fmt: str = "glb", names: Sequence[str] | None = None
) -> bytes:
    """Placed parts -> file bytes. GLB keeps one node per part (named ``part_000``…);
    OBJ and PLY hold the concatenated mesh."""
    import trimesh

    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; use one of {', '.join(EXPORT_FORMATS)}")
    if not parts:
        raise ValueError("nothing to export: no parts")
    names = list(names) if names is not None else [f"part_{i:03d}" for i in range(len(parts))]
    if fmt == "glb":
        scene = trimesh.Scene()
        for name, part in zip(names, parts, strict=True):
            scene.add_geometry(_trimesh(part), node_name=name, geom_name=name)
        data = scene.export(file_type="glb")
    else:
        merged: Any = trimesh.util.concatenate([_trimesh(p) for p in parts])
        data = merged.export(file_type=fmt)
    return data if isinstance(data, bytes) else str(data).encode()


def mesh_to_ply(mesh: MeshData) -> bytes:
    """A part mesh as binary PLY bytes (what part blobs hold)."""
    data = _trimesh(mesh).export(file_type="ply", encoding="binary")
    assert isinstance(data, bytes)
    return data


def mesh_from_bytes(data: bytes, fmt: str = "ply") -> MeshData:
    """Read a mesh blob back: vertices (v,3) float64, faces (f,3) int64."""
    import trimesh

    loaded: Any = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="mesh")
    return MeshData(
        np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)
    )
