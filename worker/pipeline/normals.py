"""Normal estimation for clouds that arrive without normals.

open3d is imported inside the functions so that importing this module stays cheap (and
possible on the light install, where open3d is absent).
"""

from __future__ import annotations

import numpy as np

from worker.pipeline.types import FloatArray, PointCloud

__all__ = ["ensure_normals", "estimate_normals", "plane_normals"]


def plane_normals(hoods: FloatArray) -> FloatArray:
    """Unoriented unit normals of the least-squares planes through neighbourhoods.

    hoods : (n,k,3) float, k points each. Returns (n,3): per neighbourhood, the eigenvector
    of its covariance with the least variance.
    """
    centred = hoods - hoods.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    return np.ascontiguousarray(vecs[:, :, 0])  # ascending eigenvalues: column 0


def estimate_normals(points: FloatArray, k: int = 16) -> FloatArray:
    """Estimate unit normals for ``points``, oriented outward.

    points : (n,3) float, n >= 3. k : neighbours used both for the local plane fit (PCA of
    the k nearest points) and for the Riemannian graph that propagates a consistent
    orientation (open3d's ``orient_normals_consistent_tangent_plane``). The result is then
    flipped as a whole so that most normals point away from the centroid, i.e. the sum of
    ``dot(n_i, p_i - centroid)`` is positive.

    Everything runs on the points centred on their bounding box and scaled to a unit
    diagonal: Qhull (inside the orientation) fails on clouds far from the origin, such as
    a unit sphere at 1e4 or a scan in UTM coordinates. A translation and a uniform scale
    leave normals unchanged, so none are mapped back.

    Returns (n,3) float64 C-contiguous unit vectors. Deterministic: the same points give
    the same normals.
    """
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (n,3), got {pts.shape}")
    n = int(pts.shape[0])
    if n < 3:
        raise ValueError(f"need at least 3 points to estimate normals, got {n}")
    if k < 3:
        raise ValueError(f"k must be at least 3, got {k}")
    knn = min(k, n - 1)
    low, high = pts.min(axis=0), pts.max(axis=0)
    diagonal = float(np.linalg.norm(high - low)) or 1.0
    pts = (pts - (low + high) / 2.0) / diagonal  # the unit frame: see the docstring

    # Qhull, which open3d uses to build the orientation graph, rejects exactly cospherical
    # or coplanar input and is very slow on large coplanar patches (a box's faces). The
    # graph is therefore built on a copy joggled by a seeded, negligible amount
    # (1e-7 of the bounding-box diagonal, which is 1 here); the plane fit uses the exact
    # points.
    jitter = np.random.default_rng(0).normal(scale=1e-7, size=pts.shape)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    joggled = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts + jitter))
    joggled.normals = cloud.normals
    try:
        joggled.orient_normals_consistent_tangent_plane(knn)
    except RuntimeError as exc:  # Qhull failure on pathological input
        raise ValueError(f"could not orient normals: {exc}") from exc
    normals = np.array(joggled.normals, dtype=np.float64)

    length = np.linalg.norm(normals, axis=1)
    bad = ~(length > 1e-12) | ~np.isfinite(length)
    if bad.any():  # flat-out degenerate neighbourhoods (e.g. duplicates): point radially
        radial = pts[bad] - pts.mean(axis=0)
        radial_len = np.linalg.norm(radial, axis=1)
        radial[radial_len <= 1e-12] = (0.0, 0.0, 1.0)
        normals[bad] = radial
        length[bad] = np.linalg.norm(radial, axis=1)
    normals /= length[:, None]

    if float(np.einsum("ij,ij->", normals, pts - pts.mean(axis=0))) < 0.0:
        normals = -normals
    return np.ascontiguousarray(normals)


def ensure_normals(cloud: PointCloud, k: int = 16) -> PointCloud:
    """Return ``cloud`` unchanged if it has normals, else with estimated outward normals.

    cloud.points : (n,3); the returned normals are (n,3) unit float64.
    """
    if cloud.normals is not None:
        return cloud
    return PointCloud(cloud.points, estimate_normals(cloud.points, k))
