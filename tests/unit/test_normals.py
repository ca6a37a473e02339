"""Normal estimation: outward orientation on convex and non-convex shapes, determinism."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray

from worker.pipeline.normals import ensure_normals, estimate_normals
from worker.pipeline.types import PointCloud

pytest.importorskip("open3d")

Array = NDArray[np.float64]
#: (extents, centre) of the boxes making a chair: seat, back, four legs. Thickness T.
T = 0.12
LEG = 0.5 - T / 2
CHAIR: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = [
    ((1.0, 1.0, T), (0.0, 0.0, 0.5)),
    ((1.0, T, 1.0), (0.0, 0.5 - T / 2, 1.0 + T / 2)),
] + [((T, T, LEG), (sx * LEG, sy * LEG, LEG / 2)) for sx in (-1, 1) for sy in (-1, 1)]


def _sphere(n: int, seed: int = 0) -> tuple[Array, Array]:
    """Points (n,3) on a sphere of radius 2 around (1,2,3); true normals (n,3)."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    return 2.0 * normals + np.array([1.0, 2.0, 3.0]), normals


def _box(n: int, seed: int = 0) -> tuple[Array, Array]:
    """Points (n,3) on a 1 x 2 x 0.5 box's surface; true face normals (n,3)."""
    box = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    points, faces = trimesh.sample.sample_surface(box, n, seed=seed)
    return np.asarray(points), np.asarray(box.face_normals[faces])


def _chair(n: int, seed: int = 0) -> tuple[Array, Array]:
    """Points (n,3) on the boundary of a union of boxes (a chair); true normals (n,3).

    Each box is sampled, and samples inside or on another box (the glued, interior faces)
    are dropped, so what is left lies on the union's outer surface.
    """
    meshes = [trimesh.creation.box(extents=e).apply_translation(c) for e, c in CHAIR]
    areas = np.array([m.area for m in meshes])
    points, normals = [], []
    for i, mesh in enumerate(meshes):
        count = int(3 * n * areas[i] / areas.sum())
        p, f = trimesh.sample.sample_surface(mesh, count, seed=seed + i)
        keep = np.ones(len(p), dtype=bool)
        for j, (extents, centre) in enumerate(CHAIR):
            if j != i:
                low = np.subtract(centre, np.divide(extents, 2)) - 1e-9
                high = np.add(centre, np.divide(extents, 2)) + 1e-9
                keep &= ~np.all((p >= low) & (p <= high), axis=1)
        points.append(np.asarray(p)[keep])
        normals.append(np.asarray(mesh.face_normals[f])[keep])
    order = np.random.default_rng(seed).permutation(sum(len(p) for p in points))[:n]
    return np.concatenate(points)[order], np.concatenate(normals)[order]


def _agreement(estimated: Array, true: Array) -> float:
    return float(np.mean(np.einsum("ij,ij->i", estimated, true) > 0.5))


@pytest.mark.parametrize(
    "shape, n, needed",
    [(_sphere, 2000, 0.95), (_box, 3000, 0.95), (_chair, 6000, 0.90)],
    ids=["sphere", "box", "chair"],
)
def test_estimated_normals_point_outward(
    shape: Callable[[int], tuple[Array, Array]], n: int, needed: float
) -> None:
    points, true = shape(n)
    normals = estimate_normals(points)
    assert normals.shape == points.shape and normals.dtype == np.float64
    assert normals.flags.c_contiguous
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    assert _agreement(normals, true) >= needed


def test_orientation_does_not_depend_on_where_the_cloud_is() -> None:
    points, true = _sphere(1000, seed=3)
    for shift in (np.zeros(3), np.array([1e3, -2e3, 5e2])):
        assert _agreement(estimate_normals(points + shift), true) >= 0.95


def test_estimate_normals_is_deterministic() -> None:
    points, _ = _chair(4000, seed=1)
    np.testing.assert_array_equal(estimate_normals(points), estimate_normals(points.copy()))


def test_k_is_honoured_and_clamped() -> None:
    points, true = _sphere(500)
    assert _agreement(estimate_normals(points, k=8), true) >= 0.95
    few, _ = _sphere(10)
    clamped = estimate_normals(few, k=30)  # k > n - 1 neighbours exist: uses all of them
    assert clamped.shape == (10, 3) and np.isfinite(clamped).all()


def test_planar_and_duplicated_points_do_not_fail() -> None:
    grid = np.random.default_rng(0).uniform(size=(400, 2))
    flat = estimate_normals(np.c_[grid, np.zeros(400)])
    np.testing.assert_allclose(np.abs(flat[:, 2]), 1.0, atol=1e-9)
    repeated = np.repeat(_sphere(100)[0], 20, axis=0)
    normals = estimate_normals(repeated)
    assert np.isfinite(normals).all()
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize(
    "points, k, message",
    [
        (np.zeros((10, 2)), 16, r"points must be \(n,3\)"),
        (np.zeros((2, 3)), 16, "at least 3 points"),
        (np.random.default_rng(0).normal(size=(50, 3)), 2, "k must be at least 3"),
    ],
)
def test_estimate_normals_rejects_bad_input(points: Array, k: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        estimate_normals(points, k)


def test_ensure_normals_estimates_only_when_missing() -> None:
    points, true = _box(2000)
    given = PointCloud(points, true)
    assert ensure_normals(given) is given
    estimated = ensure_normals(PointCloud(points))
    assert estimated.normals is not None and estimated.normals.shape == (2000, 3)
    assert estimated.points is points
    assert _agreement(estimated.normals, true) >= 0.95


@pytest.mark.parametrize(
    "radius, centre",
    [(1.0, (1e4, 0.0, 0.0)), (5.0, (5e5, 5e6, 100.0)), (1.0, (1e9, -1e9, 1e9))],
    ids=["unit-sphere-at-1e4", "5m-sphere-at-utm", "unit-sphere-at-1e9"],
)
def test_clouds_far_from_the_origin_get_outward_normals(
    radius: float, centre: tuple[float, float, float]
) -> None:
    """Qhull (in open3d's orientation) failed on these with a precision error."""
    points, true = _sphere(3000, seed=5)
    points = (points - [1.0, 2.0, 3.0]) / 2.0 * radius + centre
    normals = estimate_normals(points)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    assert _agreement(normals, true) >= 0.95
