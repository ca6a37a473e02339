"""The surface and auto generators: compact non-convex parts within the face budget."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from worker.pipeline.generate import GENERATORS
from worker.pipeline.generate.hull import normalize
from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import MeshData, PointCloud


def _cloud(mesh: trimesh.Trimesh, n: int = 3000, seed: int = 0) -> PointCloud:
    pts, nrm = sample_mesh(
        MeshData(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
        n,
        np.random.default_rng(seed),
    )
    return PointCloud(pts, nrm)


def _u_shape() -> trimesh.Trimesh:
    """A U (three boxes): far from convex; its hull fills the gap between the arms."""
    parts = [
        trimesh.creation.box(extents=(1.0, 0.2, 0.2)),
        trimesh.creation.box(extents=(0.2, 0.2, 0.8)),
        trimesh.creation.box(extents=(0.2, 0.2, 0.8)),
    ]
    parts[1].apply_translation((-0.4, 0.0, 0.5))
    parts[2].apply_translation((0.4, 0.0, 0.5))
    return trimesh.util.concatenate(parts)


def _cd(mesh: MeshData, cloud: PointCloud) -> float:
    normalized, _, _ = normalize(cloud.points)
    pts, _ = sample_mesh(mesh, 5000, np.random.default_rng(1))
    return 0.5 * (
        cKDTree(pts).query(normalized)[0].mean() + cKDTree(normalized).query(pts)[0].mean()
    )


def test_surface_follows_a_non_convex_part_better_than_the_hull() -> None:
    cloud = _cloud(_u_shape())
    surface = GENERATORS.get("surface").build({}).generate([cloud], 0)[0]
    hull = GENERATORS.get("hull").build({}).generate([cloud], 0)[0]
    assert surface.mesh is not None and hull.mesh is not None
    assert surface.mesh.meta["poisson"] == 1.0
    assert surface.mesh.n_faces <= 800
    assert np.abs(surface.mesh.vertices).max() <= 1.0
    assert _cd(surface.mesh, cloud) < 0.5 * _cd(hull.mesh, cloud)


def test_surface_respects_a_small_budget() -> None:
    out = GENERATORS.get("surface").build({"face_budget": 100}).generate([_cloud(_u_shape())], 0)
    assert out[0].mesh is not None and out[0].mesh.n_faces <= 100


def test_surface_without_normals_is_that_parts_error_only() -> None:
    good = _cloud(_u_shape())
    bare = PointCloud(good.points)
    out = GENERATORS.get("surface").build({}).generate([good, bare, good], 0)
    assert [o.ok for o in out] == [True, False, True]
    assert out[1].error is not None and "normals" in out[1].error


def test_auto_takes_the_hull_for_a_box_and_the_surface_for_a_u() -> None:
    box = _cloud(trimesh.creation.box(extents=(1.0, 0.5, 0.3)))
    u = _cloud(_u_shape())
    out = GENERATORS.get("auto").build({}).generate([box, u], 0)
    assert out[0].mesh is not None and out[1].mesh is not None
    assert "poisson" not in out[0].mesh.meta  # the hull generator's mesh
    assert out[1].mesh.meta.get("poisson") == 1.0
