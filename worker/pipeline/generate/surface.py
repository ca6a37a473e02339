"""The ``surface`` and ``auto`` generators: compact surfaces for parts that are not convex.

``surface``: screened Poisson reconstruction (open3d) of the part's oriented points in the
``aabb_center_max_abs_unit`` frame, trimmed where the octree had no support (low density),
clipped to the points' box, then quadric decimation to the face budget. Poisson needs
outward normals, which the pipeline guarantees (estimated at load when missing). A part the
reconstruction cannot cover falls back to its hull, recorded in the mesh's ``meta``.

``auto``: per part, the hull when the part is nearly convex (its hull stays within
``concavity`` of its points, as a fraction of its own diagonal), else the surface.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from worker.pipeline.generate import AutoConfig, PartOutcome, SurfaceConfig, WrapConfig, each_part
from worker.pipeline.generate.hull import fit_box, hull_part, normalize
from worker.pipeline.generate.wrap import wrap_part
from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import FloatArray, MeshData, PointCloud

NORMALIZATION = "aabb_center_max_abs_unit"


def poisson_part(
    points: FloatArray, normals: FloatArray, budget: int, depth: int, trim: float
) -> MeshData:
    """points, normals : (n,3) float, world frame -> a mesh in the normalized frame with at
    most ``budget`` faces. Raises ValueError when no usable surface comes out."""
    import open3d as o3d

    normalized, centre, scale = normalize(np.asarray(points, dtype=np.float64))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(normalized))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, linear_fit=True
        )
    dens: FloatArray = np.asarray(density, dtype=np.float64)
    if len(dens) == 0:
        raise ValueError("poisson reconstruction produced no surface")
    mesh.remove_vertices_by_mask((dens < float(np.quantile(dens, trim))).tolist())
    lo, hi = normalized.min(axis=0), normalized.max(axis=0)
    pad = 0.02 * float(np.max(hi - lo))
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) > budget:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=budget)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0 or not np.isfinite(vertices).all():
        raise ValueError("poisson surface was empty after trimming")
    vertices = np.clip(fit_box(vertices, lo, hi), -1.0, 1.0)
    return MeshData(
        vertices,
        faces,
        meta={
            "scale": scale,
            "center_x": float(centre[0]),
            "center_y": float(centre[1]),
            "center_z": float(centre[2]),
            "poisson": 1.0,
        },
    )


def covers(mesh: MeshData, normalized_points: FloatArray, tolerance: float) -> float:
    """Share of the part's points within ``tolerance`` of the mesh surface (normalized)."""
    pts, _ = sample_mesh(mesh, max(2000, 4 * len(normalized_points)), np.random.default_rng(0))
    d, _ = cKDTree(pts).query(normalized_points)
    return float(np.mean(d <= tolerance))


def part_concavity(points: FloatArray, rng: np.random.Generator) -> float:
    """95th percentile distance from the part's hull surface to its points, over its own
    box diagonal (0 for flat or tiny parts, which the hull handles). points : (n,3)."""
    if len(points) < 8:
        return 0.0
    try:
        hull = ConvexHull(points)
    except QhullError:
        return 0.0
    mesh = MeshData(hull.points, np.asarray(hull.simplices, dtype=np.int64))
    samples, _ = sample_mesh(mesh, 2000, rng)
    d, _ = cKDTree(points).query(samples)
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    return float(np.percentile(d, 95)) / diagonal if diagonal > 0 else 0.0


class SurfaceGenerator:
    normalization = NORMALIZATION

    def __init__(self, config: SurfaceConfig) -> None:
        self.config = config

    def one(self, part: PointCloud, seed: int) -> MeshData:
        if part.normals is None:
            raise ValueError("the surface generator needs oriented normals")
        c = self.config
        try:
            mesh = poisson_part(part.points, part.normals, c.face_budget, c.depth, c.trim)
            normalized, _, _ = normalize(part.points)
            if covers(mesh, normalized, c.cover_tolerance) >= c.min_cover:
                return mesh
        except (ValueError, RuntimeError):
            pass
        fallback = hull_part(part.points, c.face_budget, seed)
        return MeshData(fallback.vertices, fallback.faces, {**fallback.meta, "poisson": 0.0})

    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        return each_part(batch, seeds, self.one)


class AutoGenerator:
    normalization = NORMALIZATION

    def __init__(self, config: AutoConfig) -> None:
        self.config = config
        self.surface = SurfaceGenerator(SurfaceConfig(face_budget=config.face_budget))
        self.wrap = WrapConfig(face_budget=min(config.face_budget, WrapConfig().face_budget))

    def one(self, part: PointCloud, seed: int) -> MeshData:
        if part_concavity(part.points, np.random.default_rng(seed)) <= self.config.concavity:
            return hull_part(part.points, self.config.face_budget, seed)
        if self.config.concave == "wrap":
            return wrap_part(part.points, part.normals, self.wrap, seed)
        return self.surface.one(part, seed)

    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        return each_part(batch, seeds, self.one)
