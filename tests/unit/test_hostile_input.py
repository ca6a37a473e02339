"""Input a hostile or careless user sends, found by a red-team pass: each is refused with
one clear error naming the problem, and changes nothing."""

from __future__ import annotations

import json
import math
import os
import re
import stat
import struct
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from schemas import EditRequest, GenerateRequest, InvalidPrompt, JobState, NotFound, PartOps
from schemas.errors import InvalidRequest
from tests.unit.scenes import two_boxes_obj
from worker import service
from worker.cli import main
from worker.client import Client
from worker.config import ConfigError, Settings
from worker.pipeline.io import CloudLimits, validate_cloud
from worker.pipeline.types import PointCloud


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _glb(positions: np.ndarray, indices: list[int], index_type: int = 5125) -> bytes:
    """A one-mesh GLB: ``positions`` (n,3) float32 and a uint32 index accessor (declared
    of component type ``index_type``)."""
    pos = np.asarray(positions, np.float32)
    idx = np.asarray(indices, np.uint32)
    binary = pos.tobytes() + idx.tobytes()
    gltf = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": pos.nbytes},
            {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": idx.nbytes},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": len(pos),
                "type": "VEC3",
                "min": pos.min(axis=0).tolist(),
                "max": pos.max(axis=0).tolist(),
            },
            {"bufferView": 1, "componentType": index_type, "count": len(idx), "type": "SCALAR"},
        ],
    }
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    chunks += struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_a_glb_whose_faces_point_past_its_vertices_is_refused_at_upload(client: Client) -> None:
    assert client.upload_prompt(_glb(TRIANGLE, [0, 1, 2]), filename="ok.glb")  # the builder
    with pytest.raises(InvalidPrompt, match="a face refers to vertex 99, but the mesh has 3"):
        client.upload_prompt(_glb(TRIANGLE, [0, 1, 99]), filename="bad.glb")
    with pytest.raises(InvalidPrompt, match="refers to vertex 99"):
        client.import_mesh(_glb(TRIANGLE, [0, 1, 99]), filename="bad.glb")
    assert client.assets() == []


def test_a_files_bytes_given_as_a_str_are_refused_as_an_unreadable_path(client: Client) -> None:
    data = "ply\nformat ascii 1.0\n" + "0 0 0\n" * 200
    # one line: the str shown quoted and cut, and the question it raises
    with pytest.raises(
        InvalidPrompt, match=r"^cannot read 'ply\\nformat [^\n]* \(is it a path\?\)"
    ):
        client.upload_prompt(data)


def test_an_imported_ply_whose_faces_point_past_its_vertices_is_refused(client: Client) -> None:
    rows = [f"{i % 10} {i // 10} {(i * 7) % 3}" for i in range(100)]
    ply = "\n".join(
        [
            "ply",
            "format ascii 1.0",
            "element vertex 100",
            "property float x",
            "property float y",
            "property float z",
            "element face 2",
            "property list uchar int vertex_indices",
            "end_header",
            *rows,
            "3 0 1 2",
            "3 0 1 500",
        ]
    )
    with pytest.raises(InvalidPrompt, match="refers to vertex 500, but the mesh has 100"):
        client.import_mesh(ply.encode(), filename="bad.ply")
    assert client.assets() == []


def _ply(rows: list[str], faces: int) -> bytes:
    """An ascii PLY of 100 vertices whose header declares ``faces`` faces, then ``rows``."""
    vertices = [f"{i % 10} {i // 10} {(i * 7) % 3}" for i in range(100)]
    header = ["ply", "format ascii 1.0", "element vertex 100"]
    header += [f"property float {c}" for c in "xyz"]
    header += [f"element face {faces}", "property list uchar int vertex_indices", "end_header"]
    return "\n".join([*header, *vertices, *rows]).encode()


def test_an_imported_ply_whose_rows_disagree_with_its_header_is_refused(client: Client) -> None:
    """trimesh read a row declaring 200 indices but holding 3 as a triangle, and a header
    declaring more faces than the rows; import now reads PLY as upload does."""
    assert client.import_mesh(_ply(["3 0 1 2", "4 3 4 5 6"], 2), filename="ok.ply").parts
    for rows, faces, problem in [
        (["3 0 1 2", "200 4 5 6", "3 7 8 9"], 3, "PLY face 1 is malformed: '200 4 5 6'"),
        (["3 0 1 2", "200 4 5 6"], 2, "truncated PLY: header declares 2 faces, found 1"),
        (["3 0 1 2", "3 4 5 6", "3 7 8 9"], 2, "PLY holds 1 more lines after the elements"),
    ]:
        with pytest.raises(InvalidPrompt, match=f"^bad.ply: .*{problem}"):
            client.import_mesh(_ply(rows, faces), filename="bad.ply")
    assert len(client.assets()) == 1


def test_an_index_accessor_of_a_type_the_spec_forbids_is_refused(client: Client) -> None:
    """Declared FLOAT, trimesh read the indices as floats and truncated them to vertex 0:
    every face collapsed, and import made an asset that no edit could sample."""
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    problem = (
        "mesh 0 primitive 0: its indices accessor 1 is SCALAR FLOAT; indices must be SCALAR "
        "with component type UNSIGNED_BYTE, UNSIGNED_SHORT or UNSIGNED_INT"
    )
    bad = _glb(square, [0, 1, 2, 0, 2, 3], index_type=5126)
    with pytest.raises(InvalidPrompt, match=f"^bad.glb: could not read .*: {problem}$"):
        client.import_mesh(bad, filename="bad.glb")
    with pytest.raises(InvalidPrompt, match=f"^could not read glb mesh: {problem}$"):
        client.upload_prompt(bad, filename="bad.glb")
    assert client.assets() == []


def test_an_import_with_no_surface_is_refused_and_flat_pieces_left_out(
    client: Client,
) -> None:
    """A mesh of degenerate triangles, or a scene node scaled to zero, became parts that
    every later edit failed on ("no surface area to sample"). A mesh with no surface at all
    is refused; a flat piece beside real ones is merged (a component) or left out, and
    said so (a scene node: hidden helpers are scaled to zero)."""
    import trimesh

    line = "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n"
    with pytest.raises(InvalidPrompt, match=r"^flat\.obj: the mesh has no surface area"):
        client.import_mesh(line.encode(), filename="flat.obj")
    squash = np.diag([0.0, 0.0, 0.0, 1.0])
    hidden = trimesh.Scene()
    for name in ("a", "b"):
        hidden.add_geometry(trimesh.creation.box(), node_name=name, transform=squash)
    with pytest.raises(InvalidPrompt, match=r"^hidden\.glb: the mesh has no surface area"):
        client.import_mesh(hidden.export(file_type="glb"), filename="hidden.glb")
    assert client.assets() == []
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(), node_name="a")
    moved = trimesh.transformations.translation_matrix([3.0, 0.0, 0.0])
    scene.add_geometry(trimesh.creation.icosphere(), node_name="c", transform=moved)
    scene.add_geometry(trimesh.creation.box(), node_name="b\x1b[2J", transform=squash)
    info = client.import_mesh(scene.export(file_type="glb"), filename="squashed.glb")
    assert info.parts == 2
    assert info.message == "import squashed.glb (1 node(s) with no surface left out: 'b\\x1b[2J')"
    # a box and, apart from it, a strip of degenerate triangles: one part, not two
    box = trimesh.creation.box()
    rows = [f"v {x} {y} {z}" for x, y, z in box.vertices]
    rows += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    rows += [f"v {5 + i} 0 0" for i in range(40)]
    rows += [f"f {9 + i} {10 + i} {11 + i}" for i in range(38)]
    info = client.import_mesh("\n".join(rows).encode(), filename="strip.obj")
    assert info.parts == 1


def test_a_version_number_past_what_a_column_holds_is_not_found(
    client: Client, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    part = client.manifest(asset, 1).parts[0].part_id
    huge = 2**63
    calls = [
        lambda: client.manifest(asset, huge),
        lambda: client.export(asset, tmp_path / "x.glb", version=huge),
        lambda: client.revert(asset, huge),
        lambda: client.diff(asset, 1, huge),
        lambda: client.submit(
            EditRequest(asset_id=asset, base_version=huge, guidance=PartOps(remove=[part]))
        ),
    ]
    for call in calls:
        with pytest.raises(NotFound, match=f"has no version {huge}"):
            call()
    assert main(["revert", str(asset), str(huge)]) == 2
    assert f"has no version {huge}" in capsys.readouterr().err
    assert [v.number for v in client.history(asset)] == [1]


@pytest.mark.parametrize("stale", [-5.0, 0.0, math.nan, math.inf, 1e18])
def test_reap_takes_only_a_sensible_stale_time(
    client: Client, chair_ply: Path, stale: float
) -> None:
    """-5 s failed a healthy running job; inf, nan and 1e18 crashed in timedelta."""
    prompt = client.upload_prompt(chair_ply)
    job, _ = client._insert_job(GenerateRequest(prompt=prompt, segmenter="whole"))
    assert service.plan(client.rt, job) == [0]
    with pytest.raises(InvalidRequest, match="stale_after_s must be a number of seconds > 0"):
        client.reap(stale)
    assert client.status(job).state is JobState.running


def test_the_stale_time_setting_has_the_reapers_bound(home: Path) -> None:
    with pytest.raises(ConfigError, match=r"MESHRAG_STALE_AFTER_S must be > 0 and <= 1e\+09"):
        Settings.from_env({"MESHRAG_HOME": str(home), "MESHRAG_STALE_AFTER_S": "1e18"})


def test_cli_reap_refuses_a_negative_stale_time(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["reap", "--stale-after", "-5"]) == 2
    assert "stale_after_s must be a number of seconds > 0" in capsys.readouterr().err


def test_an_export_refuses_a_device_a_file_parent_and_an_unwritable_name(
    client: Client, tmp_path: Path
) -> None:
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    tmp_path = tmp_path / "out"
    tmp_path.mkdir()
    pipe = tmp_path / "pipe.glb"  # a named pipe (as a device would, it would be replaced)
    os.mkfifo(pipe)
    with pytest.raises(InvalidRequest, match="it is not a regular file"):
        client.export(asset, pipe)
    assert stat.S_ISFIFO(os.stat(pipe).st_mode)  # still the pipe
    plain = tmp_path / "plain.ply"
    plain.write_bytes(b"x")
    with pytest.raises(InvalidRequest, match=r"plain\.ply' is not a directory"):
        client.export(asset, plain / "x.obj")
    with pytest.raises(InvalidRequest, match=r"cannot export to .*File name too long"):
        client.export(asset, tmp_path / ("n" * 300 + ".glb"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe.glb", "plain.ply"]  # no .part


def test_generate_out_under_a_file_is_refused_before_the_job(
    home: Path, chair_ply: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = tmp_path / "plain"
    plain.write_bytes(b"x")
    assert main(["generate", str(chair_ply), "--out", str(plain / "x.glb"), "--quiet"]) == 2
    assert "is not a directory" in capsys.readouterr().err
    assert Client(Settings.from_env()).jobs() == []


@pytest.mark.parametrize(
    ("url", "says"),
    [
        ("bogus://", "is not a database URL"),
        ("not a url", "is not a database URL"),
        ("mysql://x/y", "its driver is not installed"),
        ("sqlite:///", "names no file"),
        ("sqlite://", "names no file"),
    ],
)
def test_an_unusable_database_url_is_a_configuration_error(
    home: Path, url: str, says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ConfigError, match=f"MESHRAG_DATABASE_URL.*{says}"):
        Settings.from_env({"MESHRAG_HOME": str(home), "MESHRAG_DATABASE_URL": url})
    os.environ["MESHRAG_DATABASE_URL"] = url
    try:
        assert main(["assets"]) == 2
    finally:
        del os.environ["MESHRAG_DATABASE_URL"]
    err = capsys.readouterr().err.strip()
    assert err.startswith("meshrag: configuration: MESHRAG_DATABASE_URL") and says in err, err


def test_a_database_file_that_is_not_sqlite_is_a_configuration_error(
    home: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    garbage = home / "garbage.db"
    garbage.parent.mkdir(parents=True, exist_ok=True)
    garbage.write_bytes(os.urandom(8192))
    monkeypatch.setenv("MESHRAG_DATABASE_URL", f"sqlite:///{garbage}")
    assert main(["assets"]) == 2
    err = capsys.readouterr().err.strip()
    assert "names a file that is not a SQLite database" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "name", ["   ", "\t", "a\nb", "two\r\nlines", "\x1b[2Jcleared", "bell\x07", "c1\x85"]
)
def test_asset_names_with_control_characters_or_blank_are_refused(
    client: Client, chair_ply: Path, name: str
) -> None:
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    with pytest.raises(InvalidRequest, match=r"the asset name .*(control characters|blank)"):
        client.rename_asset(asset, name)
    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(ValidationError, match=r"asset_name\n.*(control characters|blank)"):
        GenerateRequest(prompt=prompt, asset_name=name)
    assert client.asset(asset).name == "boxes" and len(client.jobs()) == 0
    assert client.rename_asset(asset, " oak chair ").name == " oak chair "  # spaces inside


def test_the_schema_says_what_the_name_rule_says() -> None:
    import re
    from typing import Any

    from schemas import json_schema

    def patterns(node: Any, under: bool = False) -> list[str]:
        if isinstance(node, dict):
            found = [node["pattern"]] if under and "pattern" in node else []
            for key, value in node.items():
                found += patterns(value, under or key == "asset_name")
            return found
        if isinstance(node, list):
            return [p for item in node for p in patterns(item, under)]
        return []

    shown = set(patterns(json_schema()))
    assert len(shown) == 1, shown
    pattern = re.compile(shown.pop())
    for name in ["chair", " x ", "a\u00a0b"]:
        assert pattern.fullmatch(name), name
    for name in ["", "   ", "a\nb", "\x1b[2J", "\x85"]:
        assert not pattern.fullmatch(name), name


def test_huge_normals_are_normalized_not_zeroed() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3))
    normals = rng.normal(size=(200, 3)) * 1e300
    cloud = validate_cloud(PointCloud(points, normals), CloudLimits())
    assert cloud.normals is not None
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, rtol=1e-12)
    expected = normals / np.abs(normals).max(axis=1, keepdims=True)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(cloud.normals, expected, rtol=1e-12)


def test_wrap_refuses_an_edge_that_would_subdivide_for_hours(
    client: Client, chair_ply: Path
) -> None:
    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(InvalidRequest, match="edge"):
        client.submit(
            GenerateRequest(prompt=prompt, generator="wrap", generator_config={"edge": 0.001})
        )
    assert client.jobs() == []


def test_a_generate_whose_out_fails_after_the_job_names_the_version_made(
    home: Path, chair_ply: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """The file system changed under --out while the job ran: exit 2, and the line says
    which version was made and how to write it, so a retry does not make a second asset."""

    def full(self: Client, *_: object, **__: object) -> Path:
        raise InvalidRequest("cannot write 'x.glb': No space left on device")

    monkeypatch.setattr(Client, "export", full)
    assert main(["generate", str(chair_ply), "--out", str(tmp_path / "x.glb"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    (asset,) = Client(Settings.from_env()).assets()
    assert (
        err.startswith("meshrag: job ")
        and (f"made version 1 of asset {asset.asset_id}, but cannot write 'x.glb': No space left")
        in err
        and f"`meshrag export {asset.asset_id} --version 1 --out FILE`" in err
    ), err


def test_a_view_that_shows_no_object_is_refused_at_submit(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A blank or fully transparent view was refused only by the worker's lift: the job
    failed and left an asset with no version behind."""
    import io

    from PIL import Image

    def png(image: Image.Image) -> bytes:
        buf = io.BytesIO()
        image.save(buf, format="PNG")
        return buf.getvalue()

    blank = png(Image.new("RGB", (64, 64), "white"))
    clear = png(Image.new("RGBA", (64, 64), (200, 30, 30, 0)))
    for data, says in [
        (blank, r"no pixel differs from the border colour by more than background_tole"),
        (clear, "every pixel is more transparent than alpha_threshold=128"),
    ]:
        view = client.upload_image(data, view="front", filename="v.png")
        request = GenerateRequest(prompt=client.image_prompt([view]))
        with pytest.raises(InvalidPrompt, match=rf"^view 1 \(v\.png\) shows no object .*{says}"):
            client.submit(request)
    assert client.assets() == [] and client.jobs() == []
    square = Image.new("RGB", (64, 64), "white")
    square.paste((20, 20, 20), (20, 20, 44, 44))
    view = client.upload_image(png(square), view="front", filename="sq.png")
    read: list[str] = []
    get = client.rt.blobs.get
    monkeypatch.setattr(client.rt.blobs, "get", lambda ref: read.append(ref.key) or get(ref))
    for _ in range(2):  # an object: fine, checked at upload (default settings), not again
        client.validate(GenerateRequest(prompt=client.image_prompt([view])))
    assert read == []
    loose = {"background_tolerance": 1.0}  # nothing is farther than 1 from the border
    for _ in range(2):  # another setting: the image is read again, once
        with pytest.raises(InvalidPrompt, match="shows no object to carve"):
            request = GenerateRequest(prompt=client.image_prompt([view]), lifter_config=loose)
            client.validate(request)
    assert read == [view.blob.key]


def test_a_version_number_that_is_not_an_integer_is_refused(client: Client, tmp_path: Path) -> None:
    """True was read as version 1, 1.0 too, and "1" raised a TypeError from the compare."""
    asset = client.import_mesh(two_boxes_obj(), filename="boxes.obj").asset_id
    for bad in (True, 1.0, "1"):
        calls = [
            lambda v=bad: client.manifest(asset, v),
            lambda v=bad: client.export(asset, tmp_path / "x.glb", version=v),
            lambda v=bad: client.revert(asset, v),
            lambda v=bad: client.diff(asset, v, 1),
        ]
        for call in calls:
            with pytest.raises(InvalidRequest, match="must be a version number \\(an integer\\)"):
                call()
    assert client.manifest(asset, np.int64(1)).version == 1  # an integer, as numpy has it
    assert [v.number for v in client.history(asset)] == [1]
    assert not (tmp_path / "x.glb").exists()


def test_an_edit_of_a_version_with_no_surface_says_which_part_or_version(
    client: Client, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Assets imported before import refused flat parts: their edits failed with only
    "mesh has no surface area to sample", which did not say the base was the cause."""
    import trimesh

    from worker.pipeline import importer
    from worker.pipeline.types import MeshData

    box = trimesh.creation.box()
    solid = MeshData(np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64))
    flat = MeshData(solid.vertices * [1.0, 0.0, 0.0], solid.faces)  # a line: no area
    made = {}
    for name, parts in [("one", [solid, flat]), ("none", [flat, flat])]:
        monkeypatch.setattr(
            importer, "split_parts", lambda *_, p=parts, **__: [(m, np.eye(4)) for m in p]
        )
        made[name] = client.import_mesh(two_boxes_obj(), filename=f"{name}.obj").asset_id
    monkeypatch.undo()
    prompt = client.upload_prompt(chair_ply)
    for asset, guidance, says in [
        (made["one"], PartOps(regenerate=["1"]), r"part 1 \([0-9a-f]+\) of version 1 has no sur"),
        (made["none"], prompt, "version 1 has no surface area .*generate a new asset"),
    ]:
        st = client.wait(client.submit(EditRequest(asset_id=asset, guidance=guidance)), 120)
        assert st.state is JobState.failed and st.error is not None
        assert re.search(says, st.error.message), st.error.message
        assert [v.number for v in client.history(asset)] == [1]


def test_a_gltf_nested_past_the_stack_is_an_unreadable_file(client: Client) -> None:
    """The accessor check parsed the JSON itself and let a RecursionError out: a bare
    internal error (an HTTP 500) for a bad file."""
    text = b'{"a":' + b"[" * 200_000 + b"]" * 200_000 + b"}"
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    glb = struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks
    with pytest.raises(InvalidPrompt, match=r"^deep\.glb: could not read the file as a glb mesh"):
        client.import_mesh(glb, filename="deep.glb")
    with pytest.raises(InvalidPrompt, match=r"^could not read glb mesh"):
        client.upload_prompt(glb, filename="deep.glb")
    with pytest.raises(InvalidPrompt, match="could not read"):
        client.import_mesh(text, filename="deep.gltf")
    assert client.assets() == []
