"""Assembly: placed part meshes into one scene (GLB, one node per part) or one mesh (OBJ/PLY)."""

from __future__ import annotations

import io
import re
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


def scene_centre(parts: Sequence[MeshData]) -> FloatArray:
    """The centre (3,) of the bounding box of all the parts' vertices (zeros if none)."""
    used = [p.vertices for p in parts if len(p.vertices)]
    if not used:
        return np.zeros(3)
    low = np.min([v.min(axis=0) for v in used], axis=0)
    high = np.max([v.max(axis=0) for v in used], axis=0)
    return np.asarray((low + high) / 2.0, dtype=np.float64)


def export_scene(
    parts: Sequence[MeshData], fmt: str = "glb", names: Sequence[str] | None = None
) -> bytes:
    """Placed parts (world vertices (v,3) float64, faces (f,3)) -> file bytes.

    GLB keeps one node per part (named ``part_000``…). GLB stores vertices as 32-bit
    floats, so each part's vertices are stored relative to :func:`scene_centre` and the
    node's matrix (JSON doubles) translates them back: world coordinates keep float64
    precision far from the origin, and 32-bit precision relative to the object's size.
    OBJ (decimal text) holds one object per part, PLY (binary, double positions, as
    :func:`mesh_to_ply`) the concatenated mesh (the format has no objects), both in world
    coordinates.
    """
    import trimesh

    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; use one of {', '.join(EXPORT_FORMATS)}")
    if not parts:
        raise ValueError("nothing to export: no parts")
    names = list(names) if names is not None else [f"part_{i:03d}" for i in range(len(parts))]
    if fmt == "glb":
        centre = scene_centre(parts)
        to_world = np.eye(4)
        to_world[:3, 3] = centre
        scene = trimesh.Scene()
        for name, part in zip(names, parts, strict=True):
            local = MeshData(np.asarray(part.vertices, np.float64) - centre, part.faces)
            scene.add_geometry(_trimesh(local), node_name=name, geom_name=name, transform=to_world)
        data = scene.export(file_type="glb")
    elif fmt == "ply":  # trimesh's PLY writer rounds positions to 32-bit floats
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        data = mesh_to_ply(
            MeshData(
                np.concatenate([np.asarray(p.vertices, np.float64) for p in parts]),
                np.concatenate(
                    [np.asarray(p.faces, np.int64) + o for p, o in zip(parts, offsets, strict=True)]
                ),
            )
        )
    else:  # OBJ: one object per part, named, in order (decimal text keeps the precision)
        placed = trimesh.Scene()
        for name, part in zip(names, parts, strict=True):
            placed.add_geometry(_trimesh(part), node_name=name, geom_name=name)
        data = placed.export(file_type=fmt)
    return data if isinstance(data, bytes) else str(data).encode()


#: The part-blob layout: little-endian doubles for positions, triangles as uchar-counted
#: int32 lists. Written by :func:`mesh_to_ply` and read back without a mesh library.
_PART_PLY_HEADER = (
    "ply\nformat binary_little_endian 1.0\ncomment meshrag part\n"
    "element vertex {v}\nproperty double x\nproperty double y\nproperty double z\n"
    "element face {f}\nproperty list uchar int vertex_indices\nend_header\n"
)
_PART_PLY_RE = re.compile(
    re.escape(_PART_PLY_HEADER).replace(r"\{v\}", r"(\d+)").replace(r"\{f\}", r"(\d+)").encode()
)
_FACE_ROW = np.dtype([("n", "u1"), ("v", "<i4", (3,))])


def mesh_to_ply(mesh: MeshData) -> bytes:
    """A triangle mesh as binary PLY bytes (what part blobs hold), deterministic.

    Layout: ``_PART_PLY_HEADER``, then (v,3) ``<f8`` positions, then f rows of
    (uchar 3, 3 × ``<i4``) indices. Any PLY reader opens it.
    """
    vertices = np.ascontiguousarray(mesh.vertices, dtype="<f8")
    faces = np.asarray(mesh.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("mesh faces refer to vertices that do not exist")
    rows = np.empty(len(faces), dtype=_FACE_ROW)
    rows["n"] = 3
    rows["v"] = faces
    header = _PART_PLY_HEADER.format(v=len(vertices), f=len(faces)).encode("ascii")
    return header + vertices.tobytes() + rows.tobytes()


def mesh_from_bytes(data: bytes, fmt: str = "ply") -> MeshData:
    """Read a mesh blob back: vertices (v,3) float64, faces (f,3) int64.

    Part blobs written by :func:`mesh_to_ply` are read directly (a few microseconds);
    any other file goes through trimesh.
    """
    match = _PART_PLY_RE.match(data) if fmt == "ply" else None
    if match is not None:
        n_v, n_f = int(match.group(1)), int(match.group(2))
        start = match.end()
        end_v = start + 24 * n_v
        if len(data) != end_v + _FACE_ROW.itemsize * n_f:
            raise ValueError(
                f"part PLY is {len(data)} bytes; its header promises {n_v} vertices "
                f"and {n_f} faces ({end_v + _FACE_ROW.itemsize * n_f} bytes)"
            )
        vertices = np.frombuffer(data, dtype="<f8", count=3 * n_v, offset=start).reshape(n_v, 3)
        rows = np.frombuffer(data, dtype=_FACE_ROW, count=n_f, offset=end_v)
        if n_f and (np.any(rows["n"] != 3) or rows["v"].min() < 0 or rows["v"].max() >= n_v):
            raise ValueError("part PLY has a face that is not a triangle of its vertices")
        return MeshData(vertices.astype(np.float64), rows["v"].astype(np.int64))
    import trimesh

    loaded: Any = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="mesh")
    return MeshData(
        np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces, dtype=np.int64)
    )
