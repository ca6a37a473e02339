"""Part-mesh blobs: the direct PLY codec round-trips exactly and stays a standard PLY."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from tests.unit.scenes import world_vertices
from worker.pipeline.assemble import export_scene, mesh_from_bytes, mesh_to_ply
from worker.pipeline.types import MeshData


def _mesh(seed: int) -> MeshData:
    rng = np.random.default_rng(seed)
    hull = trimesh.convex.convex_hull(rng.normal(size=(60, 3)))
    return MeshData(np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_part_ply_round_trips_bit_exactly(seed: int) -> None:
    mesh = _mesh(seed)
    back = mesh_from_bytes(mesh_to_ply(mesh))
    assert back.vertices.dtype == np.float64 and back.faces.dtype == np.int64
    assert np.array_equal(back.vertices, mesh.vertices)
    assert np.array_equal(back.faces, mesh.faces)
    assert mesh_to_ply(back) == mesh_to_ply(mesh)  # deterministic bytes


def test_part_ply_is_a_standard_ply_for_other_readers() -> None:
    mesh = _mesh(3)
    other = trimesh.load(io.BytesIO(mesh_to_ply(mesh)), file_type="ply", process=False)
    assert np.allclose(other.vertices, mesh.vertices)
    assert np.array_equal(other.faces, mesh.faces)


def test_foreign_ply_goes_through_the_fallback_reader() -> None:
    mesh = _mesh(4)
    data = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(
        file_type="ply", encoding="ascii"
    )
    back = mesh_from_bytes(data if isinstance(data, bytes) else data.encode())
    assert np.allclose(back.vertices, mesh.vertices)
    assert np.array_equal(back.faces, mesh.faces)


def test_truncated_and_corrupt_part_ply_are_refused() -> None:
    data = mesh_to_ply(_mesh(5))
    with pytest.raises(ValueError, match="header promises"):
        mesh_from_bytes(data[:-7])
    bad = bytearray(data)
    bad[-12:-8] = (10**6).to_bytes(4, "little")  # an index past the last vertex
    with pytest.raises(ValueError, match="not a triangle of its vertices"):
        mesh_from_bytes(bytes(bad))
    with pytest.raises(ValueError, match="refer to vertices"):
        mesh_to_ply(MeshData(np.zeros((3, 3)), np.array([[0, 1, 3]])))


def _placed_parts(offset: float) -> list[MeshData]:
    sphere = trimesh.creation.icosphere(subdivisions=2)
    box = trimesh.creation.box().apply_translation([3.0, 0.0, 0.0])
    return [
        MeshData(np.asarray(m.vertices) + offset, np.asarray(m.faces, np.int64))
        for m in (sphere, box)
    ]


@pytest.mark.parametrize("offset", [0.0, 5e6, 1e9, -7e11])
def test_glb_keeps_world_coordinates_far_from_the_origin(offset: float) -> None:
    """GLB vertices are 32-bit floats: baked in at 1e9 a box collapsed, at 5e6 a sphere
    was blocky. Stored around the scene's centre, with the offset in the node matrices."""
    parts = _placed_parts(offset)
    world = world_vertices(export_scene(parts))
    assert sorted(world) == ["part_000", "part_001"]
    for i, part in enumerate(parts):
        np.testing.assert_allclose(world[f"part_{i:03d}"], part.vertices, rtol=0, atol=1e-6)


def test_glb_near_the_origin_loads_as_before() -> None:
    parts = _placed_parts(0.0)
    scene = trimesh.load(io.BytesIO(export_scene(parts)), file_type="glb", process=False)
    assert sorted(scene.graph.nodes_geometry) == ["part_000", "part_001"]
    flat = scene.to_geometry()
    everything = np.concatenate([p.vertices for p in parts])
    np.testing.assert_allclose(flat.bounds, [everything.min(0), everything.max(0)], atol=1e-5)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_obj_and_ply_exports_keep_world_coordinates(fmt: str) -> None:
    parts = _placed_parts(1e9)
    flat = trimesh.load(io.BytesIO(export_scene(parts, fmt)), file_type=fmt, process=False)
    everything = np.concatenate([p.vertices for p in parts])
    assert len(flat.faces) == sum(p.n_faces for p in parts)
    np.testing.assert_allclose(flat.bounds, [everything.min(0), everything.max(0)], atol=1e-6)
    np.testing.assert_allclose(
        flat.area, sum(float(trimesh.Trimesh(p.vertices, p.faces).area) for p in parts), rtol=1e-9
    )
