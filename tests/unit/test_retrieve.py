"""Retrieval with known answers: box match + point-to-plane ICP recover known moves."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from worker.pipeline.retrieve import (
    apply_transform,
    coarse_transform,
    retrieve_pose,
    transform_normals,
)
from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import MeshData, PointCloud


def _part(seed: int) -> MeshData:
    """An irregular convex part in a generator-like frame, about unit size."""
    rng = np.random.default_rng(seed)
    hull = trimesh.convex.convex_hull(rng.normal(size=(150, 3)) * [1.0, 0.7, 0.5])
    return MeshData(np.asarray(hull.vertices, float), np.asarray(hull.faces, np.int64))


def _move(seed: int, degrees: float) -> np.ndarray:
    """(4,4): rotation about a random axis (by ``degrees``) · non-uniform scale, + shift."""
    rng = np.random.default_rng(1000 + seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = trimesh.transformations.rotation_matrix(np.radians(degrees), axis)[:3, :3]
    t = np.eye(4)
    t[:3, :3] = r @ np.diag(rng.uniform(0.3, 3.0, size=3))
    t[:3, 3] = rng.uniform(-5, 5, size=3)
    return t


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _placed_chamfer(mesh: MeshData, transform: np.ndarray, target: np.ndarray) -> float:
    placed = MeshData(apply_transform(mesh.vertices, transform), mesh.faces)
    pts, _ = sample_mesh(placed, 6000, np.random.default_rng(7))
    return _chamfer(pts, target)


def test_coarse_transform_maps_box_onto_box() -> None:
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, size=(50, 3))
    tgt = src * [2.0, 0.5, 3.0] + [1.0, -2.0, 0.25]
    t = coarse_transform(tgt, src)
    np.testing.assert_allclose(apply_transform(src, t), tgt, atol=1e-12)
    np.testing.assert_allclose(np.diag(t)[:3], [2.0, 0.5, 3.0])


def test_coarse_transform_of_a_flat_source_keeps_unit_scale_on_that_axis() -> None:
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    tgt = src * 2 + [0, 0, 5]
    t = coarse_transform(tgt, src)
    assert np.isfinite(t).all()
    np.testing.assert_allclose(apply_transform(src, t), tgt, atol=1e-12)


def test_a_flat_target_still_gives_an_invertible_transform() -> None:
    """A planar part (zero extent on one axis) against a thickened mesh: no singular map."""
    rng = np.random.default_rng(2)
    tgt = np.c_[rng.uniform(-1, 1, size=(200, 2)), np.zeros(200)]
    mesh = trimesh.creation.box(extents=(2.0, 2.0, 0.002))
    t = coarse_transform(tgt, np.asarray(mesh.vertices))
    assert abs(np.linalg.det(t[:3, :3])) > 0
    part = PointCloud(tgt, np.tile([0.0, 0.0, 1.0], (200, 1)))
    pose = retrieve_pose(MeshData(np.asarray(mesh.vertices), np.asarray(mesh.faces)), part)
    assert np.isfinite(pose.final).all()


def test_transform_normals_stays_perpendicular_under_non_uniform_scale() -> None:
    mesh = _part(1)
    t = _move(1, 0.0)
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    moved = apply_transform(mesh.vertices, t)[mesh.faces]
    edges = moved[:, 1] - moved[:, 0]
    assert np.abs(np.einsum("ij,ij->i", transform_normals(n, t), edges)).max() < 1e-9


@pytest.mark.parametrize("seed", range(5))
def test_scale_and_translation_recovered_exactly_when_target_holds_the_vertices(seed: int) -> None:
    mesh = _part(seed)
    truth = _move(seed, 0.0)
    moved = MeshData(apply_transform(mesh.vertices, truth), mesh.faces)
    pts, nrm = sample_mesh(moved, 3000, np.random.default_rng(seed))
    vn = trimesh.Trimesh(moved.vertices, moved.faces, process=False).vertex_normals
    target = PointCloud(np.vstack([moved.vertices, pts]), np.vstack([vn, nrm]))
    pose = retrieve_pose(mesh, target, seed=seed)
    err = np.abs(apply_transform(mesh.vertices, pose.final) - moved.vertices).max()
    assert err < 1e-6
    np.testing.assert_allclose(pose.final, pose.icp @ pose.coarse)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("degrees", [3.0, 10.0])
def test_rotation_is_fixed_by_icp_from_surface_samples(seed: int, degrees: float) -> None:
    mesh = _part(seed)
    truth = _move(seed, degrees)
    moved = MeshData(apply_transform(mesh.vertices, truth), mesh.faces)
    pts, nrm = sample_mesh(moved, 8000, np.random.default_rng(seed + 50))
    pose = retrieve_pose(mesh, PointCloud(pts, nrm), seed=seed)
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
    coarse_cd = _placed_chamfer(mesh, pose.coarse, pts) / diag
    final_cd = _placed_chamfer(mesh, pose.final, pts) / diag
    assert pose.icp_kept
    assert final_cd < 0.01, (coarse_cd, final_cd)
    assert final_cd < coarse_cd


def test_icp_that_slides_a_flat_part_along_its_plane_is_rejected(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Point-to-plane ICP can drift along a slab's plane at no residual cost (seen on a bed
    frame in the shared meshes). With the coarse step 4 mm off the plane, a move that fixes
    the offset but also slides the slab lowers the median plane residual just as the honest
    fix does; only the guard's point distance tells them apart."""
    import worker.pipeline.retrieve as retrieve

    slab = trimesh.creation.box(extents=(1.0, 1.0, 0.05))
    mesh = MeshData(np.asarray(slab.vertices, float), np.asarray(slab.faces, np.int64))
    pts, nrm = sample_mesh(mesh, 20000, np.random.default_rng(0))
    off = np.eye(4)
    off[2, 3] = 0.004
    monkeypatch.setattr(retrieve, "coarse_transform", lambda target, source: off)

    def icp_returning(t: np.ndarray) -> Any:
        return lambda *args, **kwargs: (t, 1.0, 0.0)

    honest = np.eye(4)
    honest[2, 3] = -0.004
    drift = honest.copy()
    drift[0, 3] = 0.35  # and along the plane
    monkeypatch.setattr(retrieve, "icp_point_to_plane", icp_returning(honest))
    assert retrieve_pose(mesh, PointCloud(pts, nrm)).icp_kept
    monkeypatch.setattr(retrieve, "icp_point_to_plane", icp_returning(drift))
    pose = retrieve_pose(mesh, PointCloud(pts, nrm))
    assert pose.residual_coarse > 0.003  # the plane residual alone would take the drift
    assert not pose.icp_kept
    np.testing.assert_allclose(pose.final, off)


def test_retrieval_needs_normals() -> None:
    mesh = _part(0)
    with pytest.raises(ValueError, match="normals"):
        retrieve_pose(mesh, PointCloud(mesh.vertices))


def test_retrieval_is_deterministic() -> None:
    mesh = _part(3)
    truth = _move(3, 8.0)
    moved = MeshData(apply_transform(mesh.vertices, truth), mesh.faces)
    pts, nrm = sample_mesh(moved, 4000, np.random.default_rng(0))
    a = retrieve_pose(mesh, PointCloud(pts, nrm), seed=4)
    b = retrieve_pose(mesh, PointCloud(pts, nrm), seed=4)
    np.testing.assert_array_equal(a.final, b.final)
