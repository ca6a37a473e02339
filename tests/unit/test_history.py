"""Import a mesh as an asset, diff versions by part id, revert, list history (embedded)."""

from __future__ import annotations

import dataclasses
import json
import uuid
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select

from schemas import BlobRef, InvalidPrompt, InvalidRequest, NotFound, VersionManifest
from storage import repo
from storage.blobs import put_many
from storage.models import Asset, AssetVersion
from tests.unit.scenes import two_boxes_obj, world_vertices
from worker import cli, history
from worker.client import Client
from worker.config import Settings
from worker.pipeline.importer import split_parts
from worker.pipeline.types import MeshData


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    """A seeded rigid transform (4,4) with a non-trivial rotation."""
    axis = rng.normal(size=3)
    pose = trimesh.transformations.rotation_matrix(
        rng.uniform(0.3, 2.5), axis / np.linalg.norm(axis)
    )
    pose[:3, 3] = rng.uniform(-2.0, 2.0, size=3)
    return pose


def _three_nodes() -> tuple[bytes, list[trimesh.Trimesh], list[np.ndarray]]:
    """A GLB with three mesh nodes (n0, n1, n2), each geometry in its own frame."""
    rng = np.random.default_rng(7)
    meshes = [
        trimesh.creation.box(extents=[0.4, 0.2, 0.3]),
        trimesh.creation.icosphere(subdivisions=1, radius=0.25),
        trimesh.creation.cylinder(radius=0.1, height=0.5, sections=12),
    ]
    poses = [_random_pose(rng) for _ in meshes]
    scene = trimesh.Scene()
    for i, (m, pose) in enumerate(zip(meshes, poses, strict=True)):
        scene.add_geometry(m, node_name=f"n{i}", geom_name=f"g{i}", transform=pose)
    return scene.export(file_type="glb"), meshes, poses


def _assets(client: Client) -> int:
    with client.rt.db.session() as s:
        return int(s.scalar(select(func.count()).select_from(Asset)) or 0)


def _versions(client: Client) -> int:
    with client.rt.db.session() as s:
        return int(s.scalar(select(func.count()).select_from(AssetVersion)) or 0)


def _commit_manifest(client: Client, asset_id: uuid.UUID, manifest: VersionManifest) -> int:
    """Commit a hand-made manifest as the asset's next version (its GLB is version 1's)."""
    rt = client.rt
    with rt.db.session() as s:
        glb = repo.blob_ref(s, repo.get_version(s, asset_id, 1).mesh_key)

        def write_blobs(number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
            m = manifest.model_copy(update={"version": number, "parent_version": parent})
            (ref,) = put_many(rt.blobs, [(m.model_dump_json().encode(), "application/json")])
            return glb, ref

        v = repo.commit_version(
            s,
            asset_id=asset_id,
            job_id=None,
            write_blobs=write_blobs,
            stats={"parts": len(manifest.parts), "faces": sum(p.faces for p in manifest.parts)},
            message="hand-made",
        )
        return v.number


# -- import -------------------------------------------------------------------------------


def test_glb_with_three_nodes_imports_as_three_parts_with_their_transforms(
    client: Client, tmp_path: Path
) -> None:
    data, meshes, poses = _three_nodes()
    info = client.import_mesh(data, filename="three.glb", name="trio")
    assert (info.number, info.parent, info.job_id) == (1, None, None)
    assert info.parts == 3
    assert info.faces == sum(len(m.faces) for m in meshes)
    assert client.asset(info.asset_id).name == "trio"

    manifest = client.manifest(info.asset_id, 1)
    assert (manifest.segmenter, manifest.generator, manifest.version) == ("import", "import", 1)
    assert manifest.prompt is not None and client.rt.blobs.get(manifest.prompt) == data
    ids = [p.part_id for p in manifest.parts]
    assert len(set(ids)) == 3 and all(len(i) == 32 for i in ids)
    for part, mesh, pose in zip(manifest.parts, meshes, poses, strict=True):
        np.testing.assert_allclose(np.asarray(part.transform), pose, atol=1e-6)
        from worker.pipeline.assemble import mesh_from_bytes

        own = mesh_from_bytes(client.rt.blobs.get(part.mesh))
        np.testing.assert_allclose(own.vertices, mesh.vertices, atol=1e-6)
        assert part.faces == len(mesh.faces)

    # export and reload: the same geometry in the world frame, one node per part
    out = client.export(info.asset_id, tmp_path / "trio.glb")
    reloaded = trimesh.load(out, file_type="glb", process=False)
    got = world_vertices(reloaded)
    assert sorted(got) == ["part_000", "part_001", "part_002"]
    for i, (mesh, pose) in enumerate(zip(meshes, poses, strict=True)):
        want = trimesh.transform_points(mesh.vertices, pose)
        np.testing.assert_allclose(got[f"part_{i:03d}"], want, atol=1e-6)
    for fmt in ("obj", "ply"):
        flat = trimesh.load(client.export(info.asset_id, tmp_path / f"trio.{fmt}"), force="mesh")
        assert len(flat.faces) == info.faces


def test_obj_of_two_disjoint_boxes_imports_as_two_parts_by_components(
    client: Client, tmp_path: Path
) -> None:
    path = tmp_path / "boxes.obj"
    path.write_bytes(two_boxes_obj())
    info = client.import_mesh(path)
    assert info.parts == 2 and info.faces == 24
    assert client.asset(info.asset_id).name == "boxes"
    manifest = client.manifest(info.asset_id)
    centres = []
    for part in manifest.parts:
        np.testing.assert_array_equal(np.asarray(part.transform), np.eye(4))
        assert part.faces == 12
        from worker.pipeline.assemble import mesh_from_bytes

        centres.append(mesh_from_bytes(client.rt.blobs.get(part.mesh)).vertices.mean(axis=0))
    np.testing.assert_allclose(sorted(c[0] for c in centres), [0.0, 3.0], atol=1e-9)


def test_an_stl_with_unshared_vertices_still_splits_into_its_boxes(client: Client) -> None:
    # STL stores every triangle with its own three vertices: they must be merged first
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([4.0, 0.0, 0.0])
    data = trimesh.util.concatenate([a, b]).export(file_type="stl")
    info = client.import_mesh(data, filename="boxes.stl")
    assert (info.parts, info.faces) == (2, 24)


def test_tiny_components_merge_into_their_nearest_part() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    box = trimesh.creation.box()
    box.apply_translation([5.0, 0.0, 0.0])
    speck = trimesh.Trimesh([[5.6, 0, 0], [5.7, 0, 0], [5.6, 0.1, 0]], [[0, 1, 2]])
    parts = split_parts(trimesh.util.concatenate([sphere, box, speck]))
    assert [m.n_faces for m, _ in parts] == [1280, 13]  # the speck (1 face < 0.5%) joins the box
    # without the merge threshold the speck is its own part
    parts = split_parts(trimesh.util.concatenate([sphere, box, speck]), min_face_share=0.0)
    assert [m.n_faces for m, _ in parts] == [1280, 12, 1]


def test_split_parts_reads_a_path_and_refuses_an_empty_mesh(tmp_path: Path) -> None:
    path = tmp_path / "boxes.obj"
    path.write_bytes(two_boxes_obj())
    parts = split_parts(path)
    assert len(parts) == 2 and all(t.shape == (4, 4) for _, t in parts)
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    with pytest.raises(ValueError, match="no triangles"):
        split_parts(empty)
    nan = MeshData(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="NaN"):
        split_parts(trimesh.Trimesh(nan.vertices, nan.faces, process=False))
    far = trimesh.creation.box()
    far.vertices *= 1e39  # finite here, inf in the float32 GLB
    with pytest.raises(ValueError, match=r"beyond ±1e\+12 \(largest 5e\+38\)"):
        split_parts(far)
    scene = trimesh.Scene()
    for name in ("a", "b"):
        scene.add_geometry(
            trimesh.creation.box(), node_name=name, transform=np.diag([1e13, 1, 1, 1])
        )
    with pytest.raises(ValueError, match="beyond ±1e\\+12"):
        split_parts(scene)  # each node small, but placed beyond the bound


@pytest.mark.parametrize(
    ("filename", "data", "needle"),
    [
        ("blank.obj", b"", "is empty"),
        ("notes.txt", b"a mesh, honest", "mesh formats are"),
        ("noext", b"v 0 0 0\n", "no extension"),
        ("garbage.glb", bytes(range(256)) * 4, "could not read"),
        ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("nan.obj", b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN"),
    ],
)
def test_bad_files_are_refused_and_create_nothing(
    client: Client, filename: str, data: bytes, needle: str
) -> None:
    before = _assets(client)
    with pytest.raises(InvalidPrompt, match=needle):
        client.import_mesh(data, filename=filename)
    assert (_assets(client), _versions(client)) == (before, 0)


def test_a_directory_a_missing_file_and_a_too_big_file_are_refused(
    settings: Settings, tmp_path: Path
) -> None:
    client = Client(dataclasses.replace(settings, max_prompt_bytes=100))
    with pytest.raises(InvalidPrompt, match="is a directory"):
        client.import_mesh(tmp_path)
    with pytest.raises(InvalidPrompt, match="does not exist"):
        client.import_mesh(tmp_path / "nope.glb")
    big = tmp_path / "boxes.obj"
    big.write_bytes(two_boxes_obj())
    with pytest.raises(InvalidPrompt, match="the limit is 100"):
        client.import_mesh(big)
    with pytest.raises(InvalidPrompt, match="the limit is 100"):
        client.import_mesh(big.read_bytes(), filename="boxes.obj")
    with pytest.raises(InvalidPrompt, match="needs a filename"):
        client.import_mesh(b"v 0 0 0")
    assert _assets(client) == 0


def test_a_failed_commit_leaves_no_asset(client: Client, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk full")

    monkeypatch.setattr(repo, "commit_version", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    assert (_assets(client), _versions(client)) == (0, 0)


# -- diff and revert ----------------------------------------------------------------------


def test_diff_of_a_version_against_itself_keeps_every_part(client: Client) -> None:
    info = client.import_mesh(_three_nodes()[0], filename="three.glb")
    ids = [p.part_id for p in client.manifest(info.asset_id, 1).parts]
    d = client.diff(info.asset_id, 1, 1)
    assert (d.a, d.b, d.kept, d.added, d.removed, d.moved) == (1, 1, ids, [], [], [])


def test_diff_finds_removed_moved_and_added_parts_and_revert_restores_them(
    client: Client,
) -> None:
    info = client.import_mesh(_three_nodes()[0], filename="three.glb")
    aid = info.asset_id
    v1 = client.manifest(aid, 1)
    p0, p1, p2 = v1.parts
    shifted = np.asarray(p1.transform)
    shifted[0, 3] += 0.5
    fresh = p2.model_copy(update={"part_id": uuid.uuid4().hex, "index": 2})
    edited = v1.model_copy(
        update={"parts": [p0, p1.model_copy(update={"transform": shifted.tolist()}), fresh]}
    )
    assert _commit_manifest(client, aid, edited) == 2

    d = client.diff(aid, 1, 2)
    assert d.kept == [p0.part_id, p1.part_id]
    assert d.moved == [p1.part_id]
    assert d.removed == [p2.part_id]
    assert d.added == [fresh.part_id]

    # same id, new mesh: the old part is removed and the new one added
    other = p0.model_copy(update={"mesh": p2.mesh})
    changed = history.diff_manifests(v1, v1.model_copy(update={"parts": [other, p1, p2]}))
    assert (changed.removed, changed.added, changed.kept) == (
        [p0.part_id],
        [p0.part_id],
        [p1.part_id, p2.part_id],
    )

    r = client.revert(aid, 1)
    assert (r.number, r.parent, r.message, r.job_id) == (3, 2, "revert to 1", None)
    assert r.parts == 3 and r.faces == info.faces
    assert r.mesh.key == info.mesh.key
    assert r.manifest.key != info.manifest.key
    v3 = client.manifest(aid, 3)
    assert (v3.version, v3.parent_version, v3.base_version) == (3, 2, 1)
    assert [p.model_dump() for p in v3.parts] == [p.model_dump() for p in v1.parts]
    assert client.asset(aid).head == 3

    back = client.diff(aid, 2, 3)
    assert back.removed == [fresh.part_id] and back.added == [p2.part_id]
    assert back.moved == [p1.part_id]
    same = client.diff(aid, 1, 3)
    assert same.kept == [p.part_id for p in v1.parts] and not (same.moved or same.added)


def test_parts_without_ids_are_matched_by_mesh_blob(client: Client) -> None:
    info = client.import_mesh(_three_nodes()[0], filename="three.glb")
    v1 = client.manifest(info.asset_id, 1)
    old = v1.model_copy(update={"parts": [p.model_copy(update={"part_id": ""}) for p in v1.parts]})
    d = history.diff_manifests(old, v1.model_copy(update={"parts": v1.parts[1:]}))
    assert d.kept == [p.part_id for p in v1.parts[1:]]
    assert d.removed == [v1.parts[0].mesh.key]  # no id: named by its mesh blob
    assert d.added == []


def test_revert_with_a_message_and_of_a_missing_version(client: Client, tmp_path: Path) -> None:
    info = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    r = client.revert(info.asset_id, 1, message="back to the import")
    assert (r.number, r.parent, r.message) == (2, 1, "back to the import")
    a = client.export(info.asset_id, tmp_path / "v1.obj", version=1).read_bytes()
    b = client.export(info.asset_id, tmp_path / "v2.obj", version=2).read_bytes()
    assert a == b
    with pytest.raises(NotFound, match="no version 7"):
        client.revert(info.asset_id, 7)
    assert _versions(client) == 2


def test_history_lists_every_field_in_version_order(client: Client) -> None:
    info = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    client.revert(info.asset_id, 1)
    client.revert(info.asset_id, 2, message="again")
    rows = client.history(info.asset_id)
    assert [(r.number, r.parent, r.job_id, r.message, r.parts, r.faces) for r in rows] == [
        (1, None, None, "import boxes.obj", 2, 24),
        (2, 1, None, "revert to 1", 2, 24),
        (3, 2, None, "again", 2, 24),
    ]
    times = [r.created_at for r in rows]
    assert times == sorted(times) and all(t.tzinfo is not None for t in times)


# -- the command line ---------------------------------------------------------------------


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_import_diff_revert_history(
    home: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    glb = tmp_path / "three.glb"
    glb.write_bytes(_three_nodes()[0])
    code, out, _ = _cli(capsys, "import", str(glb), "--name", "trio", "--json")
    assert code == 0
    imported = json.loads(out)
    assert (imported["version"], imported["parent"], imported["parts"]) == (1, None, 3)
    asset = imported["asset"]

    code, out, _ = _cli(capsys, "revert", asset, "1", "--json")
    reverted = json.loads(out)
    assert code == 0 and (reverted["version"], reverted["parent"]) == (2, 1)
    assert reverted["mesh"] == imported["mesh"] and reverted["message"] == "revert to 1"

    code, out, _ = _cli(capsys, "diff", asset, "1", "2", "--json")
    d = json.loads(out)
    assert code == 0 and len(d["kept"]) == 3 and d["added"] == d["removed"] == d["moved"] == []
    code, out, _ = _cli(capsys, "diff", asset, "1", "2")
    assert code == 0 and "kept    3" in out

    code, out, _ = _cli(capsys, "history", asset, "--json")
    rows = json.loads(out)
    assert code == 0 and isinstance(rows, list)
    assert [(r["number"], r["parent"], r["job_id"], r["message"]) for r in rows] == [
        (1, None, None, "import three.glb"),
        (2, 1, None, "revert to 1"),
    ]
    assert all(set(r) >= {"created_at", "parts", "faces"} for r in rows)
    code, out, _ = _cli(capsys, "history", asset)
    header, *lines = out.splitlines()
    assert header.split() == ["version", "parent", "job", "created", "parts", "faces", "message"]
    assert len(lines) == 2 and lines[1].split()[:3] == ["2", "1", "-"]
    created = datetime.fromisoformat(lines[1].split()[3])
    assert created.replace(microsecond=0) == datetime.fromisoformat(rows[1]["created_at"]).replace(
        microsecond=0
    )
    assert lines[1].split()[4:6] == [str(rows[1]["parts"]), str(rows[1]["faces"])]
    assert lines[1].endswith("revert to 1")


def test_cli_refuses_a_bad_file_and_a_missing_version(
    home: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "junk.glb"
    bad.write_bytes(b"not a mesh at all")
    code, _, err = _cli(capsys, "import", str(bad))
    assert code == 2 and "invalid_prompt" in err and "junk.glb" in err
    boxes = tmp_path / "boxes.obj"
    boxes.write_bytes(two_boxes_obj())
    code, out, _ = _cli(capsys, "import", str(boxes))
    assert code == 0 and "version 1" in out and "2 parts" in out
    asset = out.split("asset ")[1].split()[0]
    code, _, err = _cli(capsys, "revert", asset, "5")
    assert code == 2 and "not_found" in err
    code, _, err = _cli(capsys, "diff", asset, "1", "9")
    assert code == 2 and "no version 9" in err


@pytest.mark.parametrize("seed", range(6))
def test_component_labels_agree_with_scipy(seed: int) -> None:
    """The numpy components (the light install has no scipy) are scipy's, node for node."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from worker.pipeline.importer import component_labels

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    edges = rng.integers(0, n, size=(int(rng.integers(0, 2 * n)), 2))
    if seed == 0:  # a long path, numbered backwards: the worst order for hooking
        edges = np.stack([np.arange(n - 1, 0, -1), np.arange(n - 2, -1, -1)], axis=1)
    labels = component_labels(n, edges)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, expected = connected_components(graph, directed=False)
    assert len(np.unique(labels)) == count
    # the same partition, and each label is its component's smallest node
    for c in range(count):
        members = np.flatnonzero(expected == c)
        assert (labels[members] == members.min()).all()


def test_names_and_messages_a_database_column_cannot_hold_are_refused(client: Client) -> None:
    """As the request models refuse them (the same rules): on PostgreSQL a 300-character
    name or a NUL was a raw DataError (a traceback, a 500); on SQLite it was stored."""
    data = two_boxes_obj()
    refused = [
        ({"name": "x" * 201}, "the asset name 'x.*at most 200 characters"),
        ({"name": ""}, "the asset name '': .*at least 1 character"),
        ({"name": "a\x00b"}, r"NUL character"),
        ({"filename": "t\x00.obj"}, r"the file name .*NUL character"),
    ]
    for kwargs, match in refused:
        source = {"filename": "boxes.obj", **kwargs}
        with pytest.raises(InvalidRequest, match=match):
            client.import_mesh(data, filename=source.pop("filename"), **source)
    assert _versions(client) == 0
    info = client.import_mesh(data, filename="boxes.obj", name="x" * 200)
    with pytest.raises(InvalidRequest, match=r"the message 'v\\x00': .*NUL"):
        client.revert(info.asset_id, 1, message="v\x00")
    assert _versions(client) == 1


def test_history_reads_its_blobs_in_one_query_however_many_versions(client: Client) -> None:
    """Two SELECTs per version made a 250-version history take 0.2–0.9 s under load."""
    from sqlalchemy import event

    info = client.import_mesh(two_boxes_obj(), filename="boxes.obj")
    statements: list[str] = []

    @event.listens_for(client.rt.db.engine, "before_cursor_execute")
    def count(conn: object, cursor: object, statement: str, *args: object) -> None:
        statements.append(statement)

    def run() -> int:
        statements.clear()
        client.history(info.asset_id)
        return len(statements)

    few = run()
    for _ in range(10):
        client.revert(info.asset_id, 1)
    assert run() == few and len(client.history(info.asset_id)) == 11
