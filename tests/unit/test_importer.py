"""Import: huge coordinates split and store correctly; unreadable files say why."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest
import trimesh

from tests.unit.scenes import world_vertices
from worker.client import Client
from worker.config import Settings
from worker.pipeline.importer import components, load_mesh_file, split_parts
from worker.pipeline.types import MeshData


def _two_boxes(scale: float, offset: float) -> MeshData:
    """Two unit boxes 3 apart, scaled and moved, every triangle with its own vertices (as
    STL stores them), so only the vertex merge joins each box into one part."""
    a = trimesh.creation.box()
    b = trimesh.creation.box().apply_translation([3.0, 0.0, 0.0])
    whole = trimesh.util.concatenate([a, b])
    corners = np.asarray(whole.vertices)[np.asarray(whole.faces).ravel()] * scale + offset
    return MeshData(corners, np.arange(len(corners), dtype=np.int64).reshape(-1, 3))


def _obj(mesh: MeshData) -> bytes:
    rows = [f"v {' '.join(repr(float(c)) for c in v)}" for v in mesh.vertices]
    rows += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    return ("\n".join(rows) + "\n").encode()


@pytest.mark.parametrize(
    "scale, offset", [(1.0, 0.0), (2e11, 0.0), (1.0, 2e11), (1e11, -6e11), (2.4e11, 2e11)]
)
def test_components_of_huge_coordinates(scale: float, offset: float) -> None:
    """trimesh's merge rounds × 1e8 into int64: beyond ~9.2e10 every vertex merged into
    one, so the boxes came out as 24 one-face parts of garbage."""
    mesh = _two_boxes(scale, offset)
    parts = components(mesh)
    assert [(len(p.vertices), p.n_faces) for p in parts] == [(8, 12), (8, 12)]
    for part in parts:  # the merged vertices are input vertices, exactly
        original = {tuple(v) for v in mesh.vertices}
        assert all(tuple(v) in original for v in part.vertices)
        placed = (part.vertices - offset) / scale
        np.testing.assert_allclose(np.ptp(placed, axis=0), 1.0, rtol=1e-9)


def test_components_of_an_ordinary_mesh_are_what_trimesh_merges() -> None:
    rng = np.random.default_rng(3)
    sphere = trimesh.creation.icosphere(subdivisions=2).apply_translation(rng.normal(size=3))
    corners = np.asarray(sphere.vertices)[np.asarray(sphere.faces).ravel()]
    faces = np.arange(len(corners), dtype=np.int64).reshape(-1, 3)
    (part,) = components(MeshData(corners, faces))
    merged = trimesh.Trimesh(corners, faces, process=False, validate=False)
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    np.testing.assert_array_equal(part.vertices, merged.vertices)
    np.testing.assert_array_equal(part.faces, merged.faces)


def test_import_of_a_mesh_at_huge_coordinates(settings: Settings, tmp_path: Path) -> None:
    """The version has the two boxes as parts, and its GLB holds them where they are."""
    mesh = _two_boxes(1.0, 2e11)
    client = Client(settings)
    info = client.import_mesh(_obj(mesh), filename="far.obj")
    assert (info.parts, info.faces) == (2, 24)
    world = world_vertices(client.export(info.asset_id, tmp_path / "far.glb").read_bytes())
    assert sorted(world) == ["part_000", "part_001"]
    lows = sorted(float(v[:, 0].min()) for v in world.values())
    np.testing.assert_allclose(lows, [2e11 - 0.5, 2e11 + 2.5], rtol=0, atol=1e-4)
    for vertices in world.values():
        np.testing.assert_allclose(np.ptp(vertices, axis=0), 1.0, atol=1e-4)
    # exported as PLY and OBJ (through the GLB), the boxes are still where they are: PLY
    # was written by trimesh in 32-bit floats, which are 16384 apart at 2e11
    for fmt in ("ply", "obj"):
        path = client.export(info.asset_id, tmp_path / f"far.{fmt}")
        out = trimesh.load(path, force="mesh", process=False)  # its merge overflows here
        np.testing.assert_allclose(out.bounds[:, 0], [2e11 - 0.5, 2e11 + 3.5], rtol=0, atol=1e-4)
        np.testing.assert_allclose(np.ptp(out.vertices[:, 1:], axis=0), 1.0, atol=1e-4)


def test_import_beyond_the_bound_names_it() -> None:
    with pytest.raises(ValueError, match=r"beyond ±1e\+12 \(largest 1.5e\+12\)"):
        split_parts(load_mesh_file(_obj(_two_boxes(1.0, 1.5e12)), "obj"))


def test_unreadable_mesh_files_say_why() -> None:
    box = trimesh.creation.box()
    stl = box.export(file_type="stl")
    obj = box.export(file_type="obj").encode()
    with pytest.raises(ValueError, match="the obj file is gzip-compressed"):
        load_mesh_file(gzip.compress(obj), "obj")
    with pytest.raises(ValueError, match="the stl file is gzip-compressed"):
        load_mesh_file(gzip.compress(stl), "stl")
    with pytest.raises(ValueError, match=r"declares 12 triangles \(684 bytes\).* 654 bytes"):
        load_mesh_file(stl[:-30], "stl")
    gltf = trimesh.exchange.gltf.export_gltf(box)["model.gltf"]  # buffers in other files
    with pytest.raises(ValueError, match=r"external buffer files .*upload a \.glb"):
        load_mesh_file(gltf, "gltf")


@pytest.mark.parametrize("scale", [1e-6, 1e-9, 1e-12, 1e-60])
def test_a_tiny_mesh_keeps_its_vertices_through_the_merge(scale: float) -> None:
    """trimesh merges vertices closer than 1e-8 (absolute): a sphere 1e-9 across became
    one vertex (256 garbage parts before; "no surface area" after the area check)."""
    sphere = trimesh.creation.icosphere(subdivisions=2)
    vertices = (np.asarray(sphere.vertices) + np.array([5.0, -3.0, 1.0])) * scale  # off 0
    corners = vertices[np.asarray(sphere.faces).ravel()]  # every triangle its own corners
    faces = np.arange(len(corners), dtype=np.int64).reshape(-1, 3)
    (part,) = components(MeshData(corners, faces))
    assert (len(part.vertices), part.n_faces) == (162, 320)
    assert {tuple(v) for v in part.vertices} <= {tuple(v) for v in vertices}  # as given
