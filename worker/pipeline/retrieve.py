"""Pose retrieval, as in the Mesh RAG paper.

A generated part mesh M (in its generator's frame) is placed on its prompt points P:

1. coarse:  T_restore = T(c_P) · S(e_P / e_M) · T(−c_M), from the two axis-aligned boxes
   (centres c, extents e; non-uniform scale, no rotation);
2. fine:    point-to-plane ICP (open3d) of points sampled with normals on T_restore·M against
   P with its normals, starting from identity; T_final = T_ICP · T_restore.

ICP is kept only when it lowers the median point-to-plane residual of the placed samples, so
a coarse step that is already exact is never made worse.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import FloatArray, MeshData, PointCloud

_EPS = 1e-9


def aabb(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """points : (n,3) float -> (centre (3,), extent (3,)) of the axis-aligned box."""
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be (n,3) with n > 0, got {points.shape}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def coarse_transform(target: FloatArray, source: FloatArray) -> FloatArray:
    """The box-to-box transform taking ``source`` (m,3) onto ``target`` (n,3): (4,4) float.

    Axes where the source is flat keep scale 1 (no division by zero); the centres still meet.
    A flat target (a planar part) keeps a sliver of its largest extent on the flat axis, so
    the transform stays invertible (normals, ICP) instead of collapsing the mesh to a plane.
    """
    c_p, e_p = aabb(target)
    c_m, e_m = aabb(source)
    e_p = np.maximum(e_p, 1e-6 * float(e_p.max()))
    scale = np.where(e_m > _EPS * max(1.0, float(e_m.max())), e_p / np.maximum(e_m, _EPS), 1.0)
    t = np.eye(4)
    t[:3, :3] = np.diag(scale)
    t[:3, 3] = c_p - scale * c_m
    return t


def apply_transform(points: FloatArray, transform: FloatArray) -> FloatArray:
    """points : (n,3), transform : (4,4) -> (n,3)."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def transform_normals(normals: FloatArray, transform: FloatArray) -> FloatArray:
    """Normals under an affine map use the inverse transpose; re-normalized. (n,3) -> (n,3)."""
    m = np.linalg.inv(transform[:3, :3]).T
    out = normals @ m.T
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), _EPS)


def icp_point_to_plane(
    source: FloatArray,
    source_normals: FloatArray,
    target: FloatArray,
    target_normals: FloatArray,
    max_distance: float,
    max_iterations: int = 30,
) -> tuple[FloatArray, float, float]:
    """Rigid point-to-plane ICP from identity: (transform (4,4), fitness, inlier rmse)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    src.normals = o3d.utility.Vector3dVector(source_normals)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    tgt.normals = o3d.utility.Vector3dVector(target_normals)
    result = reg.registration_icp(
        src,
        tgt,
        max_distance,
        np.eye(4),
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(
            relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=max_iterations
        ),
    )
    # open3d's parallel reductions differ run to run in the last bits (~1e-15); snapping to
    # 1e-10 keeps a re-run's meshes byte-identical, so content-addressed blobs dedupe.
    transform: FloatArray = np.asarray(
        np.round(np.asarray(result.transformation), 10), dtype=np.float64
    )
    return transform, round(float(result.fitness), 10), round(float(result.inlier_rmse), 10)


def _fit(placed: FloatArray, part: PointCloud, tree: Any) -> tuple[float, float]:
    """(median point-to-plane residual of the placed samples, symmetric mean nearest-point
    distance between them and the part's points). placed : (m,3); tree over part.points."""
    from scipy.spatial import cKDTree

    assert part.normals is not None
    d_to_part, idx = tree.query(placed, k=1)
    plane = np.abs(np.einsum("ij,ij->i", placed - part.points[idx], part.normals[idx]))
    d_to_placed, _ = cKDTree(placed).query(part.points, k=1)
    return float(np.median(plane)), 0.5 * float(d_to_part.mean() + d_to_placed.mean())


@dataclass(frozen=True)
class Pose:
    """coarse, icp, final : (4,4) float with final = icp @ coarse."""

    coarse: FloatArray
    icp: FloatArray
    final: FloatArray
    fitness: float
    rmse: float
    icp_kept: bool
    residual_coarse: float
    residual_final: float


def retrieve_pose(
    mesh: MeshData,
    part: PointCloud,
    *,
    samples: int = 512,
    seed: int = 0,
    max_distance: float = 0.1,
    max_iterations: int = 30,
    icp: bool = True,
) -> Pose:
    """Place ``mesh`` (generator frame) on ``part`` (world frame, normals required).

    max_distance is the ICP correspondence radius as a fraction of the part's box diagonal.
    """
    if part.normals is None:
        raise ValueError("retrieval needs part normals (point-to-plane ICP)")
    coarse = coarse_transform(part.points, mesh.vertices)
    if not icp:
        return Pose(coarse, np.eye(4), coarse, 0.0, 0.0, False, float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    pts, nrm = sample_mesh(mesh, samples, rng)
    placed = apply_transform(pts, coarse)
    placed_n = transform_normals(nrm, coarse)
    diag = float(np.linalg.norm(aabb(part.points)[1]))
    t_icp, fitness, rmse = icp_point_to_plane(
        placed,
        placed_n,
        part.points,
        part.normals,
        max(max_distance * diag, _EPS),
        max_iterations,
    )
    from scipy.spatial import cKDTree

    tree = cKDTree(part.points)
    before, spread_before = _fit(placed, part, tree)
    after, spread_after = _fit(apply_transform(placed, t_icp), part, tree)
    # Point-to-plane ICP can slide a flat part along its plane at no cost in plane residual;
    # the symmetric point distance catches that, so both must not get worse.
    keep = after < before and spread_after <= spread_before
    final_icp = t_icp if keep else np.eye(4)
    return Pose(
        coarse=coarse,
        icp=final_icp,
        final=final_icp @ coarse,
        fitness=fitness,
        rmse=rmse,
        icp_kept=keep,
        residual_coarse=before,
        residual_final=after if keep else before,
    )
