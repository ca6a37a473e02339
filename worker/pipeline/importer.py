"""Import: an existing mesh file -> parts (a mesh in its own frame and where it sits).

Two ways to find the parts, in this order:

- **scene nodes** — a GLB/glTF with two or more triangle-mesh nodes gives one part per node:
  the node's geometry as stored (its own frame) and the node's world transform (4,4); a
  node with no surface area where it is placed (:func:`flat_nodes`) is left out;
- **connected components** — anything else (one node, or OBJ/PLY/STL/OFF) is flattened to
  one mesh in its world frame, its coincident vertices merged (in a centred, scaled frame
  for huge coordinates: ``io.merge_frame``), and split into the components
  trimesh's ``split(only_watertight=False)`` finds (faces joined by shared edges). A
  component under ``min_face_share`` of the faces (0.5%) is merged into the nearest kept
  component (smallest distance from its vertex centroid to that component's bounding box),
  and beyond ``max_parts`` kept components the smallest are merged the same way. These
  parts have the identity transform.

Plain functions on trimesh objects and numpy arrays: no database, no blobs.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import InvalidPrompt
from worker.pipeline.io import (
    MAX_ABS_COORDINATE,
    beyond_bound,
    face_index_problem,
    gltf_accessor_problem,
    merge_frame,
    mesh_file_problem,
    read_ply_mesh,
)
from worker.pipeline.sampling import face_areas, surface_area
from worker.pipeline.types import FloatArray, IntArray, MeshData

#: Mesh formats import reads (by file extension).
IMPORT_FORMATS = ("glb", "gltf", "obj", "ply", "stl", "off")
#: Formats whose scene nodes become parts; other formats are split into components.
SCENE_FORMATS = ("glb", "gltf")

MIN_FACE_SHARE = 0.005
MAX_PARTS = 256


def import_format(filename: str) -> str:
    """The import format of ``filename`` from its extension; ValueError if not a mesh."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    ext = base.rsplit(".", 1)[-1].lower() if "." in base.strip(".") else ""
    if ext not in IMPORT_FORMATS:
        what = f"extension {ext!r}" if ext else "no extension"
        raise ValueError(
            f"cannot import {filename!r}: {what}; mesh formats are {', '.join(IMPORT_FORMATS)}"
        )
    return ext


def load_mesh_file(data: bytes, fmt: str) -> Any:
    """File bytes -> a ``trimesh.Scene`` (GLB/glTF) or ``trimesh.Trimesh`` (the others).

    Vertices are kept as stored (no processing). ValueError for anything unreadable; for
    gzip-compressed bytes, a .gltf with external buffers or a binary STL whose length does
    not match its triangle count it says so (``io.mesh_file_problem``), and for a GLB/glTF
    accessor of a type the spec does not allow (``io.gltf_accessor_problem``). A PLY is
    read by the prompt reader (``io.read_ply_mesh``), which checks its rows against its
    header.
    """
    import trimesh

    if not data:
        raise ValueError(f"empty file: the {fmt} mesh has 0 bytes")
    if fmt == "ply":  # the prompt reader's checks (rows, counts, indices), not trimesh's
        if problem := mesh_file_problem(data, fmt):  # gzip-compressed
            raise ValueError(f"could not read the file as a ply mesh: {problem}")
        try:
            vertices, faces = read_ply_mesh(data)
        except InvalidPrompt as exc:
            raise ValueError(f"could not read the file as a ply mesh: {exc}") from None
        return trimesh.Trimesh(vertices, faces, process=False, validate=False)
    if problem := gltf_accessor_problem(data, fmt):
        raise ValueError(f"could not read the file as a {fmt} mesh: {problem}")
    try:
        if fmt in SCENE_FORMATS:
            loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="scene")
        else:
            loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many kinds for bad bytes
        why = mesh_file_problem(data, fmt) or " ".join(str(exc).split()) or type(exc).__name__
        raise ValueError(f"could not read the file as a {fmt} mesh: {why}") from None
    if not isinstance(loaded, trimesh.Scene | trimesh.Trimesh):
        raise ValueError(f"could not read the file as a {fmt} mesh: got {type(loaded).__name__}")
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces) == 0:
        problem = mesh_file_problem(data, fmt)  # trimesh reads gzip or a bad STL as empty
        if problem:
            raise ValueError(f"could not read the file as a {fmt} mesh: {problem}")
    meshes = loaded.geometry.values() if isinstance(loaded, trimesh.Scene) else [loaded]
    for mesh in meshes:  # a face index past the vertices (or below 0) breaks every step
        faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3), np.int64)))
        if problem := face_index_problem(faces, len(mesh.vertices)):
            raise ValueError(f"could not read the file as a {fmt} mesh: {problem}")
    return loaded


def split_parts(
    scene_or_path: Any,
    *,
    min_face_share: float = MIN_FACE_SHARE,
    max_parts: int = MAX_PARTS,
) -> list[tuple[MeshData, FloatArray]]:
    """The parts of a mesh file, a ``trimesh.Scene`` or a ``trimesh.Trimesh``.

    Returns ``[(mesh, transform), ...]``: mesh vertices (v,3) float64 and faces (f,3) int64
    in the part's own frame; transform (4,4) float64, part frame -> asset. Scene nodes
    first (two or more mesh nodes), else connected components (module docstring).
    ValueError when there is no triangle, or a coordinate is NaN/inf or beyond
    ±``MAX_ABS_COORDINATE``.
    """
    import trimesh

    source = scene_or_path
    if isinstance(source, str | Path):
        path = Path(source)
        source = load_mesh_file(path.read_bytes(), import_format(path.name))
    if isinstance(source, trimesh.Scene):
        placed = _placed_nodes(source)
        nodes = [(m, t, world) for _, m, t, world in placed if surface_area(world) > 0.0]
        if not nodes and placed:  # every node flat (flat_nodes): nothing to make parts of
            raise ValueError("the mesh has no surface area: every triangle is degenerate")
        if len(nodes) >= 2:
            return [(_checked(m), t) for m, t, _ in nodes]
        if not nodes:
            raise ValueError("the file holds no triangles")
        worlds = [world for _, _, world in nodes]
        whole = MeshData(
            np.concatenate([m.vertices for m in worlds]),
            np.concatenate(_offset_faces(worlds)),
        )
    elif isinstance(source, trimesh.Trimesh):
        whole = MeshData(
            np.asarray(source.vertices, np.float64), np.asarray(source.faces, np.int64)
        )
    else:
        raise ValueError(f"cannot split a {type(source).__name__}: give a path, Scene or Trimesh")
    whole = _checked(whole)
    if not surface_area(whole) > 0.0:
        raise ValueError("the mesh has no surface area: every triangle is degenerate")
    identity = np.eye(4)
    return [(m, identity.copy()) for m in components(whole, min_face_share, max_parts)]


def components(
    mesh: MeshData, min_face_share: float = MIN_FACE_SHARE, max_parts: int = MAX_PARTS
) -> list[MeshData]:
    """Split ``mesh`` (vertices (v,3), faces (f,3)) into its edge-connected components.

    Coincident vertices are merged first (so a seam of duplicated vertices does not split a
    part), in :func:`~worker.pipeline.io.merge_frame` so that huge coordinates (up to
    ±``MAX_ABS_COORDINATE``) do not overflow trimesh's rounding; the merged vertices keep
    their coordinates exactly. Components under ``min_face_share`` of the faces, and any
    beyond the ``max_parts`` largest, are merged into their nearest kept component, and so
    are components with no surface area (degenerate triangles only). Returned in the order
    of their first face in ``mesh``. ValueError if no component has a surface area.
    """
    import trimesh

    if max_parts < 1:
        raise ValueError(f"max_parts must be at least 1, got {max_parts}")
    centre, scale = merge_frame(mesh.vertices)
    local = (np.asarray(mesh.vertices, np.float64) - centre) / scale
    tm = trimesh.Trimesh(local, mesh.faces, process=False, validate=False)
    tm.merge_vertices(merge_tex=True, merge_norm=True)
    faces = np.asarray(tm.faces, np.int64)
    # each merged vertex is its group's first original one (what trimesh keeps), read from
    # the input rather than mapped back from the merge frame: no rounding
    first = np.full(len(tm.vertices), len(mesh.vertices), np.int64)
    np.minimum.at(first, faces.ravel(), np.asarray(mesh.faces, np.int64).ravel())
    vertices = np.ascontiguousarray(mesh.vertices[first], np.float64)
    labels = component_labels(len(faces), np.asarray(tm.face_adjacency, np.int64))
    order = np.argsort(labels, kind="stable")  # faces grouped by label, ascending within
    groups = np.split(order, np.flatnonzero(np.diff(labels[order])) + 1)
    groups.sort(key=lambda g: int(g[0]))
    sizes = np.array([len(g) for g in groups])
    by_size = np.argsort(-sizes, kind="stable")
    area = face_areas(MeshData(vertices, faces))  # a component's: the sum of its faces'
    flat = {i for i, g in enumerate(groups) if not area[g].sum() > 0}
    if len(flat) == len(groups):
        raise ValueError("the mesh has no surface area: every triangle is degenerate")
    keep = [int(i) for i in by_size if i not in flat]
    big = [i for i in keep if sizes[i] >= min_face_share * len(faces)][:max_parts]
    if not big:  # every component is tiny: keep the largest ones
        big = keep[:max_parts]
    kept = set(big)
    members: dict[int, list[IntArray]] = {i: [groups[i]] for i in big}
    boxes = {}
    for i in big:
        used = vertices[np.unique(faces[groups[i]])]
        boxes[i] = (used.min(axis=0), used.max(axis=0))
    for i, g in enumerate(groups):
        if i in kept:
            continue
        centroid = vertices[np.unique(faces[g])].mean(axis=0)
        nearest = min(big, key=lambda k: _box_distance(centroid, *boxes[k]))
        members[nearest].append(g)
    out = []
    for i in sorted(big, key=lambda k: int(groups[k][0])):
        out.append(_submesh(vertices, faces, np.sort(np.concatenate(members[i]))))
    return out


def component_labels(n: int, edges: IntArray) -> IntArray:
    """Connected components of the graph on nodes ``0..n-1`` with ``edges`` (e, 2):
    per node, the smallest node of its component (n,).

    numpy only (trimesh's connected_components needs scipy or networkx, which the light
    install that runs ``import`` lacks): every edge between two trees hooks the larger
    root under the smaller, then pointer jumping flattens the trees. Each round at least
    halves a component's roots, so O(log n) rounds.
    """
    parent = np.arange(n, dtype=np.int64)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    while True:
        a, b = parent[edges[:, 0]], parent[edges[:, 1]]
        apart = a != b
        if not apart.any():
            return parent
        np.minimum.at(parent, np.maximum(a, b)[apart], np.minimum(a, b)[apart])
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped


def _box_distance(point: FloatArray, lo: FloatArray, hi: FloatArray) -> float:
    """Distance from point (3,) to the axis-aligned box [lo, hi] (0 inside)."""
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - point, point - hi))))


def _submesh(vertices: FloatArray, faces: IntArray, face_index: IntArray) -> MeshData:
    """The faces ``face_index`` with only the vertices they use, renumbered."""
    used, inverse = np.unique(faces[face_index], return_inverse=True)
    return MeshData(np.ascontiguousarray(vertices[used]), inverse.reshape(-1, 3).astype(np.int64))


def flat_nodes(scene: Any) -> list[str]:
    """The triangle-mesh nodes of ``scene`` with no surface area where the asset would hold
    them (every triangle degenerate, or a transform that scales the node flat: the usual
    way to hide a helper object), by name: :func:`split_parts` leaves them out. ValueError
    as :func:`split_parts` raises it for a node it cannot place."""
    return [name for name, _, _, world in _placed_nodes(scene) if not surface_area(world) > 0.0]


def _placed_nodes(scene: Any) -> list[tuple[str, MeshData, FloatArray, MeshData]]:
    """:func:`_mesh_nodes` with each node's geometry placed where the asset will hold it
    (name, mesh, transform (4,4), placed mesh); ValueError for a NaN/inf transform, or a
    placed coordinate NaN/inf or out of bounds (:func:`_checked`)."""
    out = []
    for name, mesh, transform in _mesh_nodes(scene):
        if not np.all(np.isfinite(transform)):
            raise ValueError(f"scene node {name!r} has a NaN/inf transform")
        out.append((name, mesh, transform, _checked(_placed(mesh, transform))))
    return out


def _mesh_nodes(scene: Any) -> list[tuple[str, MeshData, FloatArray]]:
    """(node name, geometry in its own frame, world transform (4,4)) of each triangle-mesh
    node of ``scene``, sorted by node name; point clouds, paths and empty meshes are
    skipped."""
    import trimesh

    out = []
    for node in sorted(scene.graph.nodes_geometry):
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        mesh = MeshData(np.asarray(geom.vertices, np.float64), np.asarray(geom.faces, np.int64))
        out.append((str(node), mesh, np.asarray(transform, np.float64).copy()))
    return out


def _placed(mesh: MeshData, transform: FloatArray) -> MeshData:
    from worker.pipeline.assemble import place

    return place(mesh, transform)


def _offset_faces(meshes: list[MeshData]) -> list[IntArray]:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return [m.faces + int(o) for m, o in zip(meshes, offsets, strict=True)]


def _checked(mesh: MeshData) -> MeshData:
    if mesh.n_faces == 0:
        raise ValueError("the file holds no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("the mesh has NaN/inf vertex coordinates")
    largest = float(np.max(np.abs(mesh.vertices)))
    if largest > MAX_ABS_COORDINATE:
        raise ValueError(f"the mesh has {beyond_bound(mesh.vertices, largest)}")
    return mesh
