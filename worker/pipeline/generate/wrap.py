"""The ``wrap`` generator: the part's convex hull, shrink-wrapped onto its points.

Why: a hull is exact for convex parts but bridges every concavity with a flat face, which
costs precision and normal agreement wherever the segmenter left a part that is not quite
convex (a curved chair back, a teapot's waist). Wrapping keeps what the hull gets right,
a closed surface with the part's box, and pulls the bridging faces down onto the points.
It fixes shallow concavities only: over a deep one (the gap of a U) the nearest points lie
on the walls, and the vertices slide along them instead of dropping in; splitting such a
part is the segmenter's job.

Per part, in the ``aabb_center_max_abs_unit`` frame (the hull generator's):

1. the full convex hull of the points (flat parts thickened as ``hull`` does; their hull
   already lies on their plane and skips steps 2 and 3);
2. midpoint subdivision until no edge is longer than ``edge`` (normalized units), so a
   bridging face has vertices to move;
3. ``rounds`` times, each vertex moves to the tangent plane of its ``neighbours`` nearest
   points (their centroid, and the normalized sum of their oriented normals; PCA of the
   neighbourhood where the part has no normals): vertices already on the surface stay put,
   vertices over a shallow concavity drop into it;
4. quadric decimation (open3d) to ``face_budget`` faces, degenerate faces dropped, and the
   points' box restored (retrieval matches boxes).

The result is not convex and may not be closed where the decimation pinched it; it is a
compact surface near the points, which is what the metrics and a viewer see.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from worker.pipeline.generate import PartOutcome, WrapConfig, each_part
from worker.pipeline.generate.hull import _hull, _solid_points, fit_box, normalize, part_meta
from worker.pipeline.normals import plane_normals
from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

NORMALIZATION = "aabb_center_max_abs_unit"


def subdivide(
    vertices: FloatArray, faces: IntArray, max_edge: float
) -> tuple[FloatArray, IntArray]:
    """Split edges longer than ``max_edge`` at their midpoints until none is left.

    vertices : (v,3) float; faces : (f,3) int. Only long edges split, in both faces that
    share them (a face with one, two or three split edges becomes two, three or four), so
    the mesh stays conforming (no cracks) and small faces stay as they are. Winding is kept.
    Returns (vertices (v',3) float64, faces (f',3) int64).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    for _ in range(16):  # each round at least halves the longest edge
        edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        long_ = np.linalg.norm(v[unique[:, 0]] - v[unique[:, 1]], axis=1) > max_edge
        if not long_.any():
            break
        mid_of = np.full(len(unique), -1, dtype=np.int64)
        mid_of[long_] = len(v) + np.arange(int(long_.sum()))
        v = np.vstack([v, 0.5 * (v[unique[long_, 0]] + v[unique[long_, 1]])])
        mids = mid_of[inverse.reshape(-1, 3)]  # (f,3): midpoint of edge j = (v_j, v_j+1)
        split = mids >= 0
        count = split.sum(axis=1)
        # rotate each face so that one split edge is edge 0 (two splits: edges 0 and 1)
        rot = np.where(
            count == 1,
            np.argmax(split, axis=1),
            np.where(count == 2, (np.argmin(split, axis=1) + 1) % 3, 0),
        )
        order = (np.arange(3)[None, :] + rot[:, None]) % 3
        rows = np.arange(len(f))[:, None]
        fv, fm = f[rows, order], mids[rows, order]
        a, b, c = fv[:, 0], fv[:, 1], fv[:, 2]
        ab, bc, ca = fm[:, 0], fm[:, 1], fm[:, 2]
        out = [f[count == 0]]
        one, two, three = count == 1, count == 2, count == 3
        out += [np.stack([a, ab, c], axis=1)[one], np.stack([ab, b, c], axis=1)[one]]
        out += [
            np.stack([ab, b, bc], axis=1)[two],
            np.stack([a, ab, bc], axis=1)[two],
            np.stack([a, bc, c], axis=1)[two],
        ]
        out += [
            np.stack(t, axis=1)[three]
            for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))
        ]
        f = np.concatenate(out)
    return v, f


def project_to_points(
    vertices: FloatArray,
    points: FloatArray,
    normals: FloatArray | None,
    neighbours: int,
    rounds: int,
) -> FloatArray:
    """Move each vertex onto the tangent plane of its nearest points, ``rounds`` times.

    vertices : (v,3); points : (n,3); normals : (n,3) oriented unit normals or None.
    Returns (v,3). The plane passes through the neighbours' centroid; its normal is the
    sum of their normals (PCA of the neighbourhood when there are none).
    """
    k = int(min(neighbours, len(points)))
    tree = cKDTree(points)
    v = np.asarray(vertices, dtype=np.float64).copy()
    for _ in range(rounds):
        _, idx = tree.query(v, k=k)
        idx = idx.reshape(len(v), k)
        hood = points[idx]  # (v,k,3)
        centre = hood.mean(axis=1)
        n = normals[idx].sum(axis=1) if normals is not None else plane_normals(hood)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), 0.0)
        v -= np.einsum("vj,vj->v", v - centre, n)[:, None] * n
    return v


def _decimate(vertices: FloatArray, faces: IntArray, budget: int) -> tuple[FloatArray, IntArray]:
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    mesh.remove_duplicated_vertices()
    if len(mesh.triangles) > budget:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=budget)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return (
        np.asarray(mesh.vertices, dtype=np.float64),
        np.asarray(mesh.triangles, dtype=np.int64),
    )


def wrap_part(
    points: FloatArray, normals: FloatArray | None, config: WrapConfig, seed: int = 0
) -> MeshData:
    """The normalized-frame wrapped hull of one part (see the module doc).

    points : (n,3) float, world frame; normals : (n,3) or None. Raises
    ``hull.DegeneratePart`` (or a qhull error) when the points span no surface and
    ValueError when nothing is left after decimation. ``seed`` is unused: the steps are
    deterministic.
    """
    del seed
    normalized, centre, scale = normalize(np.asarray(points, dtype=np.float64))
    solid, thickened = _solid_points(normalized)
    vertices, faces = _hull(solid)
    if not thickened:  # a flat part's hull is already on its plane
        vertices, faces = subdivide(vertices, faces, config.edge)
        unit = None
        if normals is not None:
            unit = np.asarray(normals, dtype=np.float64)
            unit = unit / np.maximum(np.linalg.norm(unit, axis=1, keepdims=True), 1e-12)
        vertices = project_to_points(vertices, normalized, unit, config.neighbours, config.rounds)
    vertices, faces = _decimate(vertices, faces, config.face_budget)
    if len(faces) == 0 or not np.isfinite(vertices).all():
        raise ValueError("wrapped surface was empty after decimation")
    vertices = np.clip(fit_box(vertices, normalized.min(axis=0), normalized.max(axis=0)), -1, 1)
    return MeshData(
        np.ascontiguousarray(vertices),
        np.ascontiguousarray(faces),
        meta={**part_meta(centre, scale, len(points), thickened), "wrapped": 1.0},
    )


class WrapGenerator:
    """Shrink-wrapped hull per part, at most ``face_budget`` faces, normalized frame."""

    normalization = NORMALIZATION

    def __init__(self, config: WrapConfig) -> None:
        self.config = config

    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        """One outcome per part, same order; a failing part gets ``error`` and no mesh."""
        return each_part(
            batch, seeds, lambda part, s: wrap_part(part.points, part.normals, self.config, s)
        )
