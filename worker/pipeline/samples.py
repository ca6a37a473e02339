"""Procedural, seeded sample objects, and the helpers that turn them into prompts.

The project must not depend on outside data, so demos and tests build their objects here:
axis-aligned boxes (furniture) and :mod:`trimesh.creation` primitives (the mug), one component
per piece in one mesh. Pieces touch rather than being booleaned, and surface hidden inside
another piece is left out, so a surface sampler sees only what a scanner would. Each builder
varies its proportions a little with the seed; the same seed always gives the same mesh.

Coordinates are metres, z up, the object standing on z = 0.
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import pairwise

import numpy as np
import trimesh

from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

__all__ = [
    "SAMPLES",
    "box_union_surface",
    "chair",
    "chair_boxes",
    "mug",
    "sample_surface",
    "table",
    "table_boxes",
    "write_ply",
]


Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # (min corner, max corner)


def box_union_surface(boxes: list[Box]) -> trimesh.Trimesh:
    """The outer surface of a union of axis-aligned boxes, as triangles.

    Each box face is cut along every other box's bounds into a grid of rectangles, and a
    rectangle is dropped when a point just outside it (along its outward normal) is inside
    another box: a leg's top under the seat, the seat's underside over the leg. A scanner
    never sees those, and samples on them would glue the parts together at their creases.
    Not watertight (T-junctions), which sampling does not need; one component per box.
    """
    lows = np.array([b[0] for b in boxes], dtype=np.float64)
    highs = np.array([b[1] for b in boxes], dtype=np.float64)
    eps = 1e-7 * float(np.max(highs - lows))
    meshes = []
    for i in range(len(boxes)):
        lo, hi = lows[i], highs[i]
        triangles: list[FloatArray] = []
        for axis in range(3):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            cuts_u = np.unique(np.clip(np.r_[lows[:, u], highs[:, u]], lo[u], hi[u]))
            cuts_v = np.unique(np.clip(np.r_[lows[:, v], highs[:, v]], lo[v], hi[v]))
            for sign, level in ((-1.0, lo[axis]), (1.0, hi[axis])):
                for u0, u1 in pairwise(cuts_u):
                    for v0, v1 in pairwise(cuts_v):
                        probe = np.empty(3)
                        probe[axis] = level + sign * eps
                        probe[u], probe[v] = (u0 + u1) / 2.0, (v0 + v1) / 2.0
                        others = np.all((probe >= lows) & (probe <= highs), axis=1)
                        others[i] = False
                        if others.any():
                            continue
                        quad = np.empty((4, 3))
                        quad[:, axis] = level
                        quad[:, u] = (u0, u1, u1, u0)
                        quad[:, v] = (v0, v0, v1, v1)
                        # (u, v, axis) is right-handed, so u×v = +axis: this order faces +axis.
                        order = [0, 1, 2, 0, 2, 3] if sign > 0 else [0, 2, 1, 0, 3, 2]
                        triangles.append(quad[order].reshape(2, 3, 3))
        if triangles:
            tri = np.concatenate(triangles)
            meshes.append(
                trimesh.Trimesh(
                    vertices=tri.reshape(-1, 3),
                    faces=np.arange(len(tri) * 3).reshape(-1, 3),
                    process=False,
                )
            )
    return _concatenate(meshes)


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    joined = trimesh.util.concatenate(meshes)
    if not isinstance(joined, trimesh.Trimesh):  # concatenate is typed to return any Geometry
        raise TypeError(f"expected a Trimesh, got {type(joined).__name__}")
    return joined


def _to_mesh_data(mesh: trimesh.Trimesh, components: int) -> MeshData:
    mesh.merge_vertices()
    return MeshData(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        meta={"components": float(components)},
    )


def _legs(x0: float, x1: float, y0: float, y1: float, thick: float, height: float) -> list[Box]:
    """Four square legs standing on z = 0 at the corners of [x0,x1]×[y0,y1]."""
    return [
        ((x, y, 0.0), (x + thick, y + thick, height))
        for x in (x0, x1 - thick)
        for y in (y0, y1 - thick)
    ]


def chair_boxes(seed: int = 0) -> dict[str, Box]:
    """The named boxes of :func:`chair` (seat, leg0..3, post0..1, back)."""
    rng = np.random.default_rng(seed)
    width = rng.uniform(0.42, 0.50)  # x
    depth = rng.uniform(0.40, 0.48)  # y
    seat_z = rng.uniform(0.42, 0.48)  # underside of the seat
    seat_t = rng.uniform(0.04, 0.06)
    leg_t = rng.uniform(0.035, 0.05)
    post_h = rng.uniform(0.10, 0.16)  # bare post between seat and backrest
    back_h = rng.uniform(0.25, 0.32)
    back_t = rng.uniform(0.03, 0.045)

    top = seat_z + seat_t
    boxes: dict[str, Box] = {"seat": ((0.0, 0.0, seat_z), (width, depth, top))}
    for k, leg in enumerate(_legs(0.0, width, 0.0, depth, leg_t, seat_z)):
        boxes[f"leg{k}"] = leg
    # Posts at the two rear corners, as deep as the backrest, carrying it.
    y_back = depth - back_t
    for k, x in enumerate((0.0, width - leg_t)):
        boxes[f"post{k}"] = ((x, y_back, top), (x + leg_t, depth, top + post_h))
    boxes["back"] = ((0.0, y_back, top + post_h), (width, depth, top + post_h + back_h))
    return boxes


def chair(seed: int = 0) -> MeshData:
    """A chair: seat slab, four legs, two back posts and a backrest slab between them.

    Legs touch the seat's underside and the posts stand on its top, so the point cloud is one
    connected piece whose parts meet at concave creases, the case the convex segmenter is for.
    """
    boxes = list(chair_boxes(seed).values())
    return _to_mesh_data(box_union_surface(boxes), len(boxes))


def table_boxes(seed: int = 0) -> dict[str, Box]:
    """The named boxes of :func:`table` (top, leg0..3)."""
    rng = np.random.default_rng(seed)
    width = rng.uniform(1.0, 1.4)
    depth = rng.uniform(0.6, 0.8)
    height = rng.uniform(0.70, 0.76)  # underside of the top
    top_t = rng.uniform(0.03, 0.05)
    leg_t = rng.uniform(0.05, 0.07)
    inset = rng.uniform(0.03, 0.08)

    boxes: dict[str, Box] = {"top": ((0.0, 0.0, height), (width, depth, height + top_t))}
    for k, leg in enumerate(_legs(inset, width - inset, inset, depth - inset, leg_t, height)):
        boxes[f"leg{k}"] = leg
    return boxes


def table(seed: int = 0) -> MeshData:
    """A table: a top slab on four legs set slightly in from its edges."""
    boxes = list(table_boxes(seed).values())
    return _to_mesh_data(box_union_surface(boxes), len(boxes))


def mug(seed: int = 0) -> MeshData:
    """A mug: a solid cylindrical body and a half-torus handle on its +x side.

    The handle is a torus with the faces inside the body dropped, so no surface hides inside
    the body (a sampler would otherwise put points there). The handle is the curved part.
    """
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.040, 0.048)
    height = rng.uniform(0.09, 0.11)
    handle_r = rng.uniform(0.028, 0.034)  # major radius, about the handle's centre
    handle_t = rng.uniform(0.007, 0.010)  # minor radius, the handle's thickness

    body = trimesh.creation.cylinder(radius=radius, height=height, sections=48)
    body.apply_translation((0.0, 0.0, height / 2.0))

    handle = trimesh.creation.torus(
        major_radius=handle_r, minor_radius=handle_t, major_sections=48, minor_sections=16
    )
    # Torus ring in the xz plane (rotate its z axis onto y), centred on the body's wall.
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    handle.apply_translation((radius, 0.0, height / 2.0))
    centres = handle.triangles_center
    outside = np.hypot(centres[:, 0], centres[:, 1]) > radius
    handle.update_faces(outside)
    handle.remove_unreferenced_vertices()
    return _to_mesh_data(_concatenate([body, handle]), 2)


SAMPLES: dict[str, Callable[[int], MeshData]] = {"chair": chair, "table": table, "mug": mug}


def separated_spheres(seed: int = 0, count: int = 3, points: int = 400) -> PointCloud:
    """``count`` spheres of ``points`` points each (with normals), far apart: a prompt
    whose parts are known (the ``convex`` segmenter finds each sphere), for queue tests and
    benchmarks. The seed varies the radii and one centre. Returns points (count·points, 3)."""
    rng = np.random.default_rng(seed)
    centres = [(3.0 * (i % 2), 3.0 * (i // 2), 0.2 * seed * (i == count - 1)) for i in range(count)]
    blobs, normals = [], []
    for centre in centres:
        p = rng.normal(size=(points, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        blobs.append(p * (0.5 + 0.05 * seed) + np.asarray(centre))
        normals.append(p)
    return PointCloud(np.concatenate(blobs), np.concatenate(normals))


def sample_surface(mesh: MeshData, n: int, seed: int) -> PointCloud:
    """Area-weighted uniform samples on a triangle mesh, with the sampled faces' normals.

    mesh : vertices (v,3) float, faces (f,3) int.  Returns points (n,3), normals (n,3).
    Deterministic for a seed; zero-area faces are never picked.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    tri: FloatArray = mesh.vertices[mesh.faces]  # (f,3,3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    total = double_area.sum()
    if n == 0:
        return PointCloud(np.zeros((0, 3)), np.zeros((0, 3)))
    if total <= 0.0:
        raise ValueError("mesh has no area to sample")

    rng = np.random.default_rng(seed)
    face: IntArray = rng.choice(len(tri), size=n, p=double_area / total).astype(np.int64)
    # Uniform barycentric sampling: fold the unit square onto the triangle (sqrt trick).
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    points = (1.0 - r1)[:, None] * a + (r1 * (1.0 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    normals = cross[face] / double_area[face, None]
    return PointCloud(np.ascontiguousarray(points), np.ascontiguousarray(normals))


def write_ply(cloud: PointCloud) -> bytes:
    """Binary little-endian PLY of a cloud: x y z (and nx ny nz when present) as float32."""
    names = ["x", "y", "z"]
    columns = [cloud.points]
    if cloud.normals is not None:
        names += ["nx", "ny", "nz"]
        columns.append(cloud.normals)
    header = "ply\nformat binary_little_endian 1.0\n"
    header += f"element vertex {len(cloud)}\n"
    header += "".join(f"property float {name}\n" for name in names)
    header += "end_header\n"
    body = np.hstack(columns).astype("<f4", copy=False)
    return header.encode("ascii") + np.ascontiguousarray(body).tobytes()
