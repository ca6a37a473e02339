"""Point sampling shared by the pipeline: area-weighted surface samples, farthest points."""

from __future__ import annotations

import numpy as np

from worker.pipeline.types import FloatArray, IntArray, MeshData

_EPS = 1e-9


def face_areas(mesh: MeshData) -> FloatArray:
    """The area of each of ``mesh``'s triangles (f,) (NaN where a vertex is not finite)."""
    tri = mesh.vertices[mesh.faces]  # (f,3,3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out: FloatArray = 0.5 * np.linalg.norm(cross, axis=1)
    return out


def surface_area(mesh: MeshData) -> float:
    """The total area of ``mesh``'s triangles (NaN if a vertex is not finite)."""
    return float(face_areas(mesh).sum())


def sample_mesh(mesh: MeshData, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Area-weighted surface samples: (points (n,3), face normals (n,3))."""
    tri = mesh.vertices[mesh.faces]  # (f,3,3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    if not np.isfinite(area2).all() or area2.sum() <= 0:
        raise ValueError("mesh has no surface area to sample")
    face = rng.choice(len(tri), size=n, p=area2 / area2.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    nrm = cross[face] / np.maximum(area2[face, None], _EPS)
    return pts, nrm


def farthest_point_indices(points: FloatArray, m: int, seed: int) -> IntArray:
    """Indices of ``m`` points picked by farthest point sampling, sorted.

    points : (n,3) float.  Returns (min(m,n),) int64; the first pick is chosen by the seed.
    """
    n = len(points)
    if m >= n:
        return np.arange(n, dtype=np.int64)
    first = int(np.random.default_rng(seed).integers(n))
    # One contiguous array per axis and preallocated buffers: the loop runs m times, so
    # per-iteration allocation and the strided (n,3) reduction would dominate.
    x, y, z = (np.ascontiguousarray(points[:, i]) for i in range(3))
    dist = (x - x[first]) ** 2 + (y - y[first]) ** 2 + (z - z[first]) ** 2
    tmp, tmp2 = np.empty(n), np.empty(n)
    chosen = np.empty(m, dtype=np.int64)
    chosen[0] = first
    for i in range(1, m):
        j = int(dist.argmax())
        chosen[i] = j
        np.subtract(x, x[j], out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        np.subtract(y, y[j], out=tmp2)
        np.multiply(tmp2, tmp2, out=tmp2)
        tmp += tmp2
        np.subtract(z, z[j], out=tmp2)
        np.multiply(tmp2, tmp2, out=tmp2)
        tmp += tmp2
        np.minimum(dist, tmp, out=dist)
    return np.sort(chosen)
