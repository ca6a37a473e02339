"""The ``hull`` generator: each part becomes its convex hull, reduced to a face budget.

Convention ``aabb_center_max_abs_unit``: a part's points are centred on their axis-aligned
box and divided by their largest absolute coordinate, so they span [-1,1] on their longest
half-extent. The mesh is returned in that normalized frame; placing it back in the world is
retrieval's job, which matches boxes, so the output's box is fitted to the points' box.

Per part: normalize; hull (qhull, joggled ``QJ`` when the points are nearly coplanar; exactly
planar parts get a tiny thickness along their normal first); if the hull has more faces than
``face_budget``, quadric decimation (open3d) and a re-hull of what it kept, else a hull of
farthest-point-sampled hull vertices (a hull of V points has at most 2V-4 faces, so
V = (budget+4)//2 always fits). Winding is outward, and every mesh is convex and closed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull, QhullError

from worker.pipeline.generate import HullConfig, PartOutcome, each_part
from worker.pipeline.sampling import farthest_point_indices
from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

NORMALIZATION = "aabb_center_max_abs_unit"

# Half-thickness given to an exactly planar part, in normalized units: enough for a closed
# hull, far below anything a viewer or the box match would notice.
_THICKNESS = 1e-3
# Relative singular value under which a part counts as flat (rank 2) or linear (rank 1).
_RANK_TOL = 1e-9


class DegeneratePart(ValueError):
    """A part whose points span no surface (empty, coincident, collinear or not finite)."""


def normalize(points: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Map points to the ``aabb_center_max_abs_unit`` frame.

    points : (n,3) float.  Returns (normalized (n,3), centre (3,), scale) with
    normalized = (points - centre) / scale and max |normalized| = 1.
    """
    if len(points) == 0:
        raise DegeneratePart("part has no points")
    if not np.all(np.isfinite(points)):
        raise DegeneratePart("part has non-finite coordinates")
    centre = (points.min(axis=0) + points.max(axis=0)) / 2.0
    centred = points - centre
    scale = float(np.abs(centred).max())
    if scale <= 0.0:
        raise DegeneratePart("all points of the part coincide")
    return centred / scale, centre, scale


def _hull(points: FloatArray) -> tuple[FloatArray, IntArray]:
    """Convex hull with outward winding, compacted to the vertices it uses.

    points : (n,3) float, affinely 3-D.  Returns vertices (v,3) float, faces (f,3) int64.
    """
    try:
        hull = ConvexHull(points)
    except QhullError:
        # Nearly coplanar input: joggling perturbs it just enough for a full-dimensional hull.
        hull = ConvexHull(points, qhull_options="QJ")
    simplices = np.asarray(hull.simplices, dtype=np.int64)
    tri = points[simplices]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    # qhull's simplices are unordered; its facet equations carry the outward normal.
    inward = np.einsum("ij,ij->i", normal, hull.equations[:, :3]) < 0.0
    simplices[inward] = simplices[inward][:, ::-1]
    used, faces = np.unique(simplices, return_inverse=True)
    return points[used], faces.reshape(-1, 3).astype(np.int64)


def _solid_points(points: FloatArray) -> tuple[FloatArray, bool]:
    """Points ready for a 3-D hull, and whether they had to be thickened.

    points : (n,3) float, normalized.  Flat parts (rank 2) are offset by ±``_THICKNESS``
    along their normal; lower ranks cannot make a surface and raise :class:`DegeneratePart`.
    """
    unique = np.unique(points, axis=0)
    if len(unique) < 3:
        raise DegeneratePart(f"part has {len(unique)} distinct point(s); a surface needs 3")
    centred = unique - unique.mean(axis=0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    rank = int(np.sum(sv > _RANK_TOL * sv[0]))
    if rank < 2:
        raise DegeneratePart("part's points are collinear")
    if rank == 2 or len(unique) < 4:
        offset = _THICKNESS * vt[2]
        return np.concatenate([unique + offset, unique - offset]), True
    return unique, False


def _decimate(vertices: FloatArray, faces: IntArray, budget: int) -> FloatArray | None:
    """Vertices kept by quadric decimation to ``budget`` triangles, or None if it failed."""
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    reduced = mesh.simplify_quadric_decimation(target_number_of_triangles=budget)
    kept = np.asarray(reduced.vertices, dtype=np.float64)
    if len(kept) < 4 or not np.all(np.isfinite(kept)):
        return None
    return kept


def reduce_hull(
    vertices: FloatArray, faces: IntArray, budget: int, seed: int
) -> tuple[FloatArray, IntArray]:
    """A convex mesh with at most ``budget`` faces approximating the hull (vertices, faces).

    Decimation keeps the shape best, but a re-hull of its vertices may exceed the budget
    (or be degenerate); then FPS on the hull vertices guarantees it, V = (budget+4)//2.
    """
    if len(faces) <= budget:
        return vertices, faces
    kept = _decimate(vertices, faces, budget)
    if kept is not None:
        try:
            v, f = _hull(kept)
        except QhullError:
            pass
        else:
            if len(f) <= budget:
                return v, f
    m = max(4, (budget + 4) // 2)
    while m >= 4:
        pick = vertices[farthest_point_indices(vertices, m, seed)]
        try:
            v, f = _hull(pick)
        except QhullError:
            m -= 1
            continue
        if len(f) <= budget:
            return v, f
        m -= 1  # only when qhull added points (joggle); shrink until it fits
    raise DegeneratePart(f"cannot fit the hull into {budget} faces")


def fit_box(vertices: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Scale and shift each axis so the vertices' box becomes [lo, hi] (an affine map, so
    convexity and winding survive). Axes where either box is flat are left alone.

    vertices : (v,3) float; lo, hi : (3,) float.
    """
    v_lo, v_hi = vertices.min(axis=0), vertices.max(axis=0)
    span, target = v_hi - v_lo, hi - lo
    out = vertices.copy()
    for axis in range(3):
        if span[axis] > 1e-12 and target[axis] > 1e-12:
            out[:, axis] = lo[axis] + (vertices[:, axis] - v_lo[axis]) * (target[axis] / span[axis])
    return out


def part_meta(centre: FloatArray, scale: float, points: int, thickened: bool) -> dict[str, float]:
    """What a CPU generator records on a part mesh: its normalization and input size."""
    return {
        "center_x": float(centre[0]),
        "center_y": float(centre[1]),
        "center_z": float(centre[2]),
        "scale": scale,
        "points": float(points),
        "thickened": float(thickened),
    }


def hull_part(points: FloatArray, budget: int, seed: int) -> MeshData:
    """The normalized-frame hull mesh of one part. points : (n,3) float in the world frame.

    Raises :class:`DegeneratePart` (or a qhull error) when no mesh can be made.
    """
    normalized, centre, scale = normalize(np.asarray(points, dtype=np.float64))
    solid, thickened = _solid_points(normalized)
    vertices, faces = _hull(solid)
    vertices, faces = reduce_hull(vertices, faces, budget, seed)
    # The hull of the points has exactly their box; decimated or sampled hulls do not, and
    # retrieval recovers the pose from that box, so put it back (and inside [-1,1]).
    vertices = fit_box(vertices, normalized.min(axis=0), normalized.max(axis=0))
    vertices = np.clip(vertices, -1.0, 1.0)  # only rounding or a thickened flat axis reach it
    return MeshData(
        vertices=np.ascontiguousarray(vertices),
        faces=np.ascontiguousarray(faces, dtype=np.int64),
        meta=part_meta(centre, scale, len(points), thickened),
    )


class HullGenerator:
    """Convex hull per part, at most ``face_budget`` faces, in the normalized frame."""

    normalization = NORMALIZATION

    def __init__(self, config: HullConfig) -> None:
        self.config = config

    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        """One outcome per part, same order; a failing part gets ``error`` and no mesh.
        ``seeds[i]`` seeds part i's decimation (one seed per part)."""
        budget = self.config.face_budget
        return each_part(batch, seeds, lambda part, s: hull_part(part.points, budget, s))
