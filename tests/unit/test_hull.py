"""The hull generator: budgeted, closed, convex meshes in the normalized frame; one seed per
part (``each_part``, the loop every CPU generator shares)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from schemas.errors import InvalidRequest
from worker.pipeline.generate import GENERATORS, HullConfig, PartOutcome, each_part, hull
from worker.pipeline.generate.hull import HullGenerator, fit_box, normalize
from worker.pipeline.run import generate_parts
from worker.pipeline.samples import box_union_surface, sample_surface
from worker.pipeline.stages import PartCloud
from worker.pipeline.types import MeshData, PointCloud


def _sphere(n: int, seed: int = 0) -> PointCloud:
    """n points on a sphere of radius 3 at (5,-2,1): every point is a hull vertex."""
    rng = np.random.default_rng(seed)
    unit = rng.normal(size=(n, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return PointCloud(unit * 3.0 + np.array([5.0, -2.0, 1.0]))


def _blob(n: int, seed: int = 0) -> PointCloud:
    """An anisotropic Gaussian blob: a generic part, its hull well inside any budget."""
    rng = np.random.default_rng(seed)
    return PointCloud(rng.normal(size=(n, 3)) * np.array([2.0, 1.0, 0.5]) + 4.0)


def _box_cloud() -> PointCloud:
    surface = box_union_surface([((0.0, 0.0, 0.0), (0.8, 0.05, 0.3))])
    mesh = MeshData(np.asarray(surface.vertices, float), np.asarray(surface.faces, np.int64))
    return sample_surface(mesh, 2000, seed=0)


def _trimesh(outcome: PartOutcome) -> trimesh.Trimesh:
    assert outcome.ok and outcome.mesh is not None, outcome.error
    return trimesh.Trimesh(outcome.mesh.vertices, outcome.mesh.faces, process=False)


def _assert_closed_convex(mesh: trimesh.Trimesh) -> None:
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.is_convex
    assert mesh.volume > 0.0, "faces wind outward"


def _canonical(mesh: MeshData) -> tuple[np.ndarray, np.ndarray]:
    """Vertices sorted lexicographically and faces re-indexed and sorted: an order-free form."""
    order = np.lexsort(mesh.vertices.T[::-1])
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    faces = rank[mesh.faces]
    # Rotate each face to start at its smallest index (keeps its winding), then sort faces.
    start = faces.argmin(axis=1)
    faces = np.stack([np.roll(f, -s) for f, s in zip(faces, start, strict=True)])
    return mesh.vertices[order], faces[np.lexsort(faces.T[::-1])]


@pytest.mark.parametrize("budget", [100, 800])
def test_dense_sphere_respects_the_face_budget(budget: int) -> None:
    outcome = HullGenerator(HullConfig(face_budget=budget)).generate([_sphere(6000)], seeds=[0])[0]
    mesh = _trimesh(outcome)
    assert 0 < len(mesh.faces) <= budget
    assert len(mesh.faces) >= budget // 2, "the budget is used, not thrown away"
    _assert_closed_convex(mesh)
    assert np.abs(mesh.vertices).max() <= 1.0 + 1e-12
    # Still a sphere: every vertex near the unit sphere (quadric decimation puts vertices
    # where neighbouring tangent planes meet, so a little outside it).
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert radius.min() > 0.9 and radius.max() < 1.1


@pytest.mark.parametrize(
    "cloud", [_blob(3000), _box_cloud(), _sphere(500)], ids=["blob", "box", "sphere"]
)
def test_output_is_closed_convex_and_inside_the_unit_cube(cloud: PointCloud) -> None:
    outcome = HullGenerator(HullConfig()).generate([cloud], seeds=[0])[0]
    mesh = _trimesh(outcome)
    _assert_closed_convex(mesh)
    assert len(mesh.faces) <= HullConfig().face_budget
    assert np.abs(mesh.vertices).max() <= 1.0 + 1e-12
    # The mesh's box is the normalized points' box: what retrieval matches.
    normalized, _, _ = normalize(cloud.points)
    np.testing.assert_allclose(mesh.bounds, [normalized.min(0), normalized.max(0)], atol=1e-9)
    assert np.isclose(np.abs(mesh.vertices).max(), 1.0)


def test_one_bad_part_does_not_spoil_the_batch() -> None:
    two_points = PointCloud(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    outcomes = HullGenerator(HullConfig()).generate(
        [_blob(500), two_points, _blob(800, 1)], [0, 1, 2]
    )
    assert [o.ok for o in outcomes] == [True, False, True]
    assert outcomes[1].mesh is None and outcomes[1].error
    assert "2 distinct point" in outcomes[1].error


@pytest.mark.parametrize(
    "points",
    [
        np.zeros((0, 3)),
        np.ones((10, 3)),
        np.c_[np.linspace(0.0, 1.0, 20), np.linspace(0.0, 2.0, 20), np.zeros(20)],
        np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [0.0, 1.0, 0.0]]),
    ],
    ids=["empty", "coincident", "collinear", "nan"],
)
def test_impossible_parts_become_errors(points: np.ndarray) -> None:
    (outcome,) = HullGenerator(HullConfig()).generate([PointCloud(points)], seeds=[0])
    assert not outcome.ok and outcome.error


def test_flat_and_three_point_parts_get_a_thickness() -> None:
    rng = np.random.default_rng(2)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    flat = np.c_[rng.random((200, 2)), np.zeros(200)] @ rotation.T
    for points in (flat, flat[:3], np.c_[rng.random((50, 2)), np.zeros(50)]):
        (outcome,) = HullGenerator(HullConfig()).generate([PointCloud(points)], seeds=[0])
        mesh = _trimesh(outcome)
        _assert_closed_convex(mesh)
        assert outcome.mesh is not None and outcome.mesh.meta["thickened"] == 1.0
        assert np.abs(mesh.vertices).max() <= 1.0 + 1e-12


def test_smallest_budget_gives_a_tetrahedron() -> None:
    (outcome,) = HullGenerator(HullConfig(face_budget=4)).generate([_sphere(2000)], seeds=[0])
    mesh = _trimesh(outcome)
    assert len(mesh.faces) == 4
    _assert_closed_convex(mesh)


def test_normalization_removes_scale_and_shift() -> None:
    part = _blob(400, seed=5)
    moved = PointCloud(part.points * 10.0 + np.array([100.0, -50.0, 7.0]))
    a, b = HullGenerator(HullConfig()).generate([part, moved], seeds=[0, 0])
    assert a.mesh is not None and b.mesh is not None
    va, fa = _canonical(a.mesh)
    vb, fb = _canonical(b.mesh)
    np.testing.assert_array_equal(fa, fb)
    np.testing.assert_allclose(va, vb, atol=1e-9, rtol=0.0)
    assert b.mesh.meta["scale"] == pytest.approx(10.0 * a.mesh.meta["scale"])


def test_each_part_gives_part_i_seeds_i_and_wants_one_seed_per_part() -> None:
    parts = [_blob(10), _blob(20), _blob(30)]
    seen: list[tuple[int, int]] = []

    def make(part: PointCloud, seed: int) -> MeshData:
        seen.append((len(part), seed))
        if seed == 2:
            raise RuntimeError("no mesh for this one")
        return MeshData(np.eye(3), np.array([[0, 1, 2]]))

    outcomes = each_part(parts, [7, 2, 5], make)
    assert seen == [(10, 7), (20, 2), (30, 5)]
    assert [o.ok for o in outcomes] == [True, False, True]
    assert outcomes[1].error == "RuntimeError: no mesh for this one"
    for seeds in ([7, 2], [7, 2, 5, 1]):
        with pytest.raises(ValueError, match=f"{len(seeds)} seeds for a batch of 3 parts"):
            each_part(parts, seeds, make)
        with pytest.raises(ValueError, match=f"{len(seeds)} seeds for a batch of 3 parts"):
            HullGenerator(HullConfig()).generate(parts, seeds)
    assert len(seen) == 3  # refused before any part ran


def test_a_part_gets_the_same_hull_alone_and_in_a_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    # Only the farthest-point fallback of the decimation draws on the seed: force it.
    monkeypatch.setattr(hull, "_decimate", lambda *_: None)
    generator = HullGenerator(HullConfig(face_budget=50))
    part = _sphere(2000)
    (alone,) = generator.generate([part], [5])
    batched = generator.generate([_blob(500), part, _sphere(800, seed=1)], [0, 5, 1])
    assert alone.mesh is not None and batched[1].mesh is not None
    np.testing.assert_array_equal(alone.mesh.vertices, batched[1].mesh.vertices)
    np.testing.assert_array_equal(alone.mesh.faces, batched[1].mesh.faces)
    (other,) = generator.generate([part], [6])
    assert other.mesh is not None
    assert not np.array_equal(other.mesh.vertices, alone.mesh.vertices)  # the seed matters


def test_the_pipeline_seeds_parts_by_their_index_not_their_batch(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(hull, "_decimate", lambda *_: None)  # the seeded path, as above
    parts = [PartCloud(k, _sphere(1000, seed=k)) for k in range(3)]
    config = {"face_budget": 50}
    one_batch, _, calls = generate_parts(parts, "hull", config, batch_size=8, seed=3)
    one_each, _, calls_each = generate_parts(parts, "hull", config, batch_size=1, seed=3)
    assert (calls, calls_each) == (1, 3)
    for a, b in zip(one_batch, one_each, strict=True):
        assert a is not None and b is not None
        np.testing.assert_array_equal(a.vertices, b.vertices)
    third = HullGenerator(HullConfig(**config)).generate([parts[2].cloud], [3 + 2])[0].mesh
    assert third is not None and one_batch[2] is not None
    np.testing.assert_array_equal(third.vertices, one_batch[2].vertices)  # part 2: seed 3 + 2


def test_normalize_convention() -> None:
    points = np.array([[1.0, 2.0, 3.0], [3.0, 3.0, 3.5], [2.0, 6.0, 4.0]])
    normalized, centre, scale = normalize(points)
    np.testing.assert_allclose(centre, [2.0, 4.0, 3.5])
    assert scale == 2.0
    assert np.abs(normalized).max() == 1.0
    np.testing.assert_allclose(normalized.min(0) + normalized.max(0), 0.0, atol=1e-15)


def test_fit_box_is_per_axis_affine() -> None:
    vertices = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 4.0], [1.0, 0.5, 1.0]])
    fitted = fit_box(vertices, np.array([-1.0, -0.5, 0.0]), np.array([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(fitted, [[-1.0, -0.5, 0.0], [1.0, 0.5, 4.0], [0.0, 0.0, 1.0]])


def test_registry_builds_with_config() -> None:
    spec = GENERATORS.get("hull")
    assert spec.needs.normalization == "aabb_center_max_abs_unit"
    built = spec.build({"face_budget": 50})
    assert isinstance(built, HullGenerator)
    assert built.config.face_budget == 50
    (outcome,) = built.generate([_sphere(3000)], seeds=[0])
    assert outcome.mesh is not None and outcome.mesh.n_faces <= 50
    with pytest.raises(InvalidRequest):
        spec.build({"face_budget": 2})
