"""The surface, wrap and auto generators: compact non-convex parts within the face budget."""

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


def _curved_panel(span: float = np.pi / 2, thickness: float = 0.06, n: int = 24) -> trimesh.Trimesh:
    """A slab bent along a 90° arc of radius 1 (a chair back): shallowly concave, so its
    hull bridges the arc with a flat face while the slab itself stays thin."""
    a = np.linspace(-span / 2, span / 2, n)
    rows = [
        np.c_[r * np.sin(a), r * np.cos(a), np.full(n, z)]
        for r in (1.0, 1.0 + thickness)
        for z in (0.0, 1.0)
    ]
    ib, it, ob, ot = (np.arange(n) + k * n for k in range(4))
    faces: list[list[int]] = []
    for p, q in ((ib, it), (it, ot), (ot, ob), (ob, ib)):
        for i in range(n - 1):
            faces += [[p[i], p[i + 1], q[i + 1]], [p[i], q[i + 1], q[i]]]
    for e in (0, n - 1):
        faces += [[ib[e], it[e], ot[e]], [ib[e], ot[e], ob[e]]]
    mesh = trimesh.Trimesh(np.vstack(rows), np.array(faces), process=True)
    mesh.fix_normals()
    return mesh


def _cd(mesh: MeshData, cloud: PointCloud) -> float:
    normalized, _, _ = normalize(cloud.points)
    pts, _ = sample_mesh(mesh, 5000, np.random.default_rng(1))
    return 0.5 * (
        cKDTree(pts).query(normalized)[0].mean() + cKDTree(normalized).query(pts)[0].mean()
    )


def test_surface_follows_a_non_convex_part_better_than_the_hull() -> None:
    cloud = _cloud(_u_shape())
    surface = GENERATORS.get("surface").build({}).generate([cloud], [0])[0]
    hull = GENERATORS.get("hull").build({}).generate([cloud], [0])[0]
    assert surface.mesh is not None and hull.mesh is not None
    assert surface.mesh.meta["poisson"] == 1.0
    assert surface.mesh.n_faces <= 800
    assert np.abs(surface.mesh.vertices).max() <= 1.0
    assert _cd(surface.mesh, cloud) < 0.5 * _cd(hull.mesh, cloud)


def test_surface_respects_a_small_budget() -> None:
    out = GENERATORS.get("surface").build({"face_budget": 100}).generate([_cloud(_u_shape())], [0])
    assert out[0].mesh is not None and out[0].mesh.n_faces <= 100


def test_surface_without_normals_is_that_parts_error_only() -> None:
    good = _cloud(_u_shape())
    bare = PointCloud(good.points)
    out = GENERATORS.get("surface").build({}).generate([good, bare, good], [0, 1, 2])
    assert [o.ok for o in out] == [True, False, True]
    assert out[1].error is not None and "normals" in out[1].error


def test_auto_takes_the_hull_for_a_box_and_the_wrap_for_a_u() -> None:
    box = _cloud(trimesh.creation.box(extents=(1.0, 0.5, 0.3)))
    u = _cloud(_u_shape())
    out = GENERATORS.get("auto").build({}).generate([box, u], [0, 1])
    assert out[0].mesh is not None and out[1].mesh is not None
    assert "wrapped" not in out[0].mesh.meta  # the hull generator's mesh
    assert out[1].mesh.meta.get("wrapped") == 1.0
    surface = GENERATORS.get("auto").build({"concave": "surface"}).generate([u], [0])[0]
    assert surface.mesh is not None and surface.mesh.meta.get("poisson") == 1.0


def test_wrap_follows_a_curved_part_better_than_the_hull() -> None:
    cloud = _cloud(_curved_panel())
    wrap = GENERATORS.get("wrap").build({}).generate([cloud], [0])[0]
    hull = GENERATORS.get("hull").build({}).generate([cloud], [0])[0]
    assert wrap.mesh is not None and hull.mesh is not None
    assert wrap.mesh.n_faces <= 200  # its default budget
    assert np.abs(wrap.mesh.vertices).max() <= 1.0
    # the box is restored exactly, as retrieval expects
    normalized, _, _ = normalize(cloud.points)
    assert np.allclose(wrap.mesh.vertices.min(axis=0), normalized.min(axis=0))
    assert np.allclose(wrap.mesh.vertices.max(axis=0), normalized.max(axis=0))
    assert _cd(wrap.mesh, cloud) < 0.5 * _cd(hull.mesh, cloud)


def test_wrap_leaves_a_convex_part_close_to_its_hull() -> None:
    cloud = _cloud(trimesh.creation.icosphere(subdivisions=3))
    wrap = GENERATORS.get("wrap").build({"face_budget": 400}).generate([cloud], [0])[0]
    assert wrap.mesh is not None and wrap.mesh.n_faces <= 400
    radius = np.linalg.norm(wrap.mesh.vertices, axis=1)
    assert radius.min() > 0.9 and radius.max() <= np.sqrt(3.0)


def test_wrap_budget_and_bad_parts() -> None:
    good = _cloud(_curved_panel())
    line = PointCloud(np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0]))
    out = GENERATORS.get("wrap").build({"face_budget": 60}).generate([good, line, good], [0, 1, 2])
    assert [o.ok for o in out] == [True, False, True]
    assert out[0].mesh is not None and out[0].mesh.n_faces <= 60
    assert out[1].error is not None and "collinear" in out[1].error
    # no normals: the tangent planes come from PCA of each neighbourhood instead
    bare = GENERATORS.get("wrap").build({}).generate([PointCloud(good.points)], [0])[0]
    hull = GENERATORS.get("hull").build({}).generate([good], [0])[0]
    assert bare.mesh is not None and hull.mesh is not None
    assert _cd(bare.mesh, good) < 0.5 * _cd(hull.mesh, good)


def test_subdivide_splits_only_long_edges_and_stays_conforming() -> None:
    from worker.pipeline.generate.wrap import subdivide

    box = trimesh.creation.box(extents=(4.0, 1.0, 1.0))
    v, f = subdivide(np.asarray(box.vertices), np.asarray(box.faces), 1.0)
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    assert np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).max() <= 1.0
    # closed and consistently wound: every edge used twice, once in each direction
    directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len({tuple(e) for e in directed.tolist()}) == len(directed)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    mesh = trimesh.Trimesh(v, f, process=True)
    assert mesh.is_watertight and np.isclose(mesh.volume, 4.0)
