"""Pruning faces no prompt point supports: the caps where two parts meet go, the surface
stays, whatever the object's size; a part the prompt does not cover is kept whole."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh

from worker.pipeline.prune import keep_faces, point_spacing, supported_faces
from worker.pipeline.samples import box_union_surface, sample_surface
from worker.pipeline.types import MeshData

BOX_A = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
BOX_B = ((1.0, 0.0, 0.0), (2.0, 1.0, 1.0))


def closed_box(lo: tuple[float, ...], hi: tuple[float, ...]) -> MeshData:
    """A closed box mesh of 12 triangles (what a hull generator makes of a box part)."""
    box = trimesh.creation.box(bounds=np.array([lo, hi]))
    return MeshData(np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64))


def two_parts(scale: float = 1.0) -> tuple[list[MeshData], np.ndarray]:
    """Two boxes side by side as two closed parts, and 8,192 prompt points on the
    outside of their union (none on the face they share)."""
    union = box_union_surface([BOX_A, BOX_B])
    mesh = MeshData(np.asarray(union.vertices) * scale, np.asarray(union.faces, np.int64))
    prompt = sample_surface(mesh, 8192, seed=0).points
    parts = [
        closed_box(tuple(np.multiply(b[0], scale)), tuple(np.multiply(b[1], scale)))
        for b in (BOX_A, BOX_B)
    ]
    return parts, prompt


@pytest.mark.parametrize("scale", [1.0, 40.0])
def test_the_caps_between_touching_parts_go_and_the_outside_stays(scale: float) -> None:
    parts, prompt = two_parts(scale)
    keep = supported_faces(parts, prompt, spacings=3.0)
    for part, k in zip(parts, keep, strict=True):
        assert k is not None
        centres = part.vertices[part.faces].mean(axis=1)
        on_shared = np.isclose(centres[:, 0], scale)  # the face the two boxes share
        assert on_shared.sum() == 2
        assert not k[on_shared].any()  # both triangles of the shared face dropped
        assert k[~on_shared].all()  # every outside face kept


def test_the_spacing_follows_the_prompt_density() -> None:
    _, prompt = two_parts()
    dense, sparse = point_spacing(prompt), point_spacing(prompt[::4])
    assert 1.6 < sparse / dense < 2.4  # four times fewer points on a surface: about twice
    assert point_spacing(prompt * 10) == pytest.approx(10 * dense)
    with pytest.raises(ValueError, match="at least 2 points"):
        point_spacing(prompt[:1])


def test_a_part_the_prompt_does_not_cover_is_kept_whole() -> None:
    parts, prompt = two_parts()
    far = closed_box((10.0, 10.0, 10.0), (11.0, 11.0, 11.0))  # no prompt point near it
    keep = supported_faces([*parts, far], prompt, spacings=3.0)
    assert keep[2] is None
    assert supported_faces(parts, prompt, spacings=0.0) == [None, None]


def test_keep_faces_drops_unused_vertices_and_keeps_face_order() -> None:
    part = closed_box((0, 0, 0), (1, 1, 1))
    keep = np.ones(part.n_faces, dtype=bool)
    keep[[0, 5]] = False
    out = keep_faces(part, keep)
    assert out.n_faces == part.n_faces - 2
    assert np.allclose(out.vertices[out.faces], part.vertices[part.faces[keep]])
    assert len(out.vertices) == len(np.unique(part.faces[keep]))
    assert keep_faces(part, None) is part
    with pytest.raises(ValueError, match="faces"):
        keep_faces(part, np.ones(3, dtype=bool))


def test_a_version_stores_its_pruned_parts_as_the_glb_holds_them(tmp_path: object) -> None:
    """Embedded job on the procedural chair: the manifest's part meshes (their blobs) have
    the faces the GLB has, and say how many were pruned."""
    from pathlib import Path

    from schemas import GenerateRequest, JobState
    from worker.client import Client
    from worker.config import Settings
    from worker.pipeline.assemble import mesh_from_bytes
    from worker.pipeline.samples import chair, write_ply

    home = Path(str(tmp_path))
    client = Client(Settings.from_env({"MESHRAG_HOME": str(home)}))
    path = home / "chair.ply"
    path.write_bytes(write_ply(sample_surface(chair(0), 8192, seed=0)))
    prompt = client.upload_prompt(path)
    runs = {}
    for prune in (3.0, 0.0):
        st = client.wait(client.submit(GenerateRequest(prompt=prompt, prune=prune)), timeout=120)
        assert st.state is JobState.succeeded and st.result is not None
        manifest = json.loads(client.rt.blobs.get(st.result.manifest.key))
        glb = trimesh.load(io.BytesIO(client.rt.blobs.get(st.result.mesh.key)), file_type="glb")
        blob_faces = [
            mesh_from_bytes(client.rt.blobs.get(p["mesh"]["key"])).n_faces
            for p in manifest["parts"]
        ]
        assert blob_faces == [p["faces"] for p in manifest["parts"]]
        assert sum(blob_faces) == sum(len(g.faces) for g in glb.geometry.values())
        runs[prune] = manifest["parts"]
    pruned, whole = runs[3.0], runs[0.0]
    assert sum(p["pruned_faces"] for p in pruned) > 0
    assert all(p["pruned_faces"] == 0 for p in whole)
    assert [p["faces"] + p["pruned_faces"] for p in pruned] == [p["faces"] for p in whole]
