"""Reading prompts from bytes: round trips per format, seeded sampling, bad input."""

from __future__ import annotations

import io
import pickle
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import trimesh
from numpy.typing import NDArray

from schemas.errors import InvalidPrompt
from worker.pipeline.io import CloudLimits, detect_format, read_prompt, validate_cloud
from worker.pipeline.types import PointCloud

N = 200


def _cloud(n: int = N, seed: int = 1) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points (n,3) on a unit sphere around (1,2,3) and their unit normals (n,3)."""
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    return normals + np.array([1.0, 2.0, 3.0]), normals


def _ply(
    points: NDArray[np.float64],
    normals: NDArray[np.float64] | None = None,
    *,
    fmt: str = "ascii",
    dtype: str = "float",
    extra: bool = False,
    declared: int | None = None,
    faces: NDArray[np.int64] | None = None,
) -> bytes:
    """A PLY written by hand. ``extra`` adds a uchar colour and a leading list element."""
    n = len(points) if declared is None else declared
    head = ["ply", f"format {fmt} 1.0", "comment written by test_io"]
    if extra:
        head += ["element camera 2", "property list uchar int ids", "property float f"]
    head += [f"element vertex {n}"] + [f"property {dtype} {c}" for c in "xyz"]
    if extra:
        head += ["property uchar red"]
    if normals is not None:
        head += [f"property {dtype} {c}" for c in ("nx", "ny", "nz")]
    if faces is not None:
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header = ("\n".join([*head, "end_header"]) + "\n").encode("ascii")
    columns = [points] + ([np.full((len(points), 1), 7)] if extra else [])
    columns += [normals] if normals is not None else []
    if fmt == "ascii":
        lines = []
        if extra:
            lines += ["3 1 2 3 0.5", "0 1.5"]
        lines += [" ".join(str(v) for v in row) for row in np.hstack(columns)]
        if faces is not None:
            lines += ["3 " + " ".join(str(int(i)) for i in face) for face in faces]
        return header + ("\n".join(lines) + "\n").encode("ascii")
    order = "<" if fmt == "binary_little_endian" else ">"
    code = {"float": "f4", "double": "f8", "int": "i4"}[dtype]
    fields = [(c, order + code) for c in "xyz"]
    fields += [("red", "u1")] if extra else []
    fields += [(c, order + code) for c in ("nx", "ny", "nz")] if normals is not None else []
    table = np.zeros(len(points), dtype=np.dtype(fields))
    for i, c in enumerate("xyz"):
        table[c] = points[:, i]
    if extra:
        table["red"] = 7
    if normals is not None:
        for i, c in enumerate(("nx", "ny", "nz")):
            table[c] = normals[:, i]
    body = b""
    if extra:
        ids = np.array([1, 2, 3], dtype=order + "i4").tobytes()
        f = np.array([0.5], dtype=order + "f4").tobytes()
        body += b"\x03" + ids + f + b"\x00" + np.array([1.5], dtype=order + "f4").tobytes()
    body += table.tobytes()
    if faces is not None:
        face_rows = np.zeros(len(faces), dtype=[("n", "u1"), ("v", order + "i4", (3,))])
        face_rows["n"] = 3
        face_rows["v"] = faces
        body += face_rows.tobytes()
    return header + body


def _box_bytes(fmt: str) -> bytes:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    if fmt == "gltf":
        return trimesh.exchange.gltf.export_gltf(box, embed_buffers=True)["model.gltf"]
    data = box.export(file_type=fmt)
    return data.encode("utf-8") if isinstance(data, str) else data


# --------------------------------------------------------------------------- formats


@pytest.mark.parametrize(
    "filename, fmt",
    [
        ("a.ply", "ply"),
        ("dir/B.PLY", "ply"),
        ("c.xyz", "xyz"),
        ("c.txt", "txt"),
        ("scan.npy", "npy"),
        ("scan.npz", "npz"),
        ("chair.obj", "obj"),
        ("chair.stl", "stl"),
        ("chair.off", "off"),
        ("C:\\models\\chair.glb", "glb"),
        ("chair.gltf", "gltf"),
    ],
)
def test_detect_format(filename: str, fmt: str) -> None:
    assert detect_format(filename) == fmt


@pytest.mark.parametrize("filename", ["chair.fbx", "chair", "archive.tar.gz"])
def test_detect_format_unknown_extension(filename: str) -> None:
    with pytest.raises(InvalidPrompt, match=r"chair|archive") as err:
        detect_format(filename)
    assert "supported formats" in err.value.message and "ply" in err.value.message


def test_read_prompt_rejects_unknown_format() -> None:
    with pytest.raises(InvalidPrompt, match="unsupported prompt format 'fbx'"):
        read_prompt(b"data", "fbx")


@pytest.mark.parametrize("dtype", ["float", "double"])
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("with_normals", [False, True])
@pytest.mark.parametrize("extra", [False, True])
def test_ply_round_trip(fmt: str, dtype: str, with_normals: bool, extra: bool) -> None:
    points, normals = _cloud()
    data = _ply(points, normals if with_normals else None, fmt=fmt, dtype=dtype, extra=extra)
    cloud = read_prompt(data, "ply")
    tol = 1e-6 if dtype == "float" else 1e-12
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    assert cloud.points.shape == (N, 3)
    np.testing.assert_allclose(cloud.points, points, atol=tol)
    if with_normals:
        assert cloud.normals is not None
        np.testing.assert_allclose(cloud.normals, normals, atol=tol)
    else:
        assert cloud.normals is None


def test_ply_integer_coordinates_and_crlf_header() -> None:
    points = np.random.default_rng(0).integers(-50, 50, size=(N, 3)).astype(np.float64)
    data = _ply(points, fmt="binary_little_endian", dtype="int")
    cut = data.index(b"end_header\n") + len(b"end_header\n")
    cloud = read_prompt(data[:cut].replace(b"\n", b"\r\n") + data[cut:], "ply")
    np.testing.assert_array_equal(cloud.points, points)
    ascii_crlf = _ply(points, dtype="int").replace(b"\n", b"\r\n")
    np.testing.assert_array_equal(read_prompt(ascii_crlf, "ply").points, points)


def test_ply_with_zero_faces_is_a_cloud() -> None:
    points, _ = _cloud()
    cloud = read_prompt(_ply(points, faces=np.zeros((0, 3), dtype=np.int64)), "ply")
    np.testing.assert_allclose(cloud.points, points, atol=1e-6)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_with_faces_is_sampled_as_a_mesh(fmt: str) -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    data = _ply(np.asarray(box.vertices), fmt=fmt, faces=np.asarray(box.faces))
    cloud = read_prompt(data, "ply", sample_points=500)
    assert cloud.points.shape == (500, 3)
    assert cloud.normals is not None
    np.testing.assert_allclose(np.abs(cloud.points).max(axis=0), (0.5, 1.0, 1.5), atol=1e-9)
    # trimesh's own PLY export (binary, with faces) reads the same way
    exported = read_prompt(box.export(file_type="ply"), "ply", sample_points=500)
    assert exported.points.shape == (500, 3)


@pytest.mark.parametrize("sep", [" ", ",", ", ", "\t"])
@pytest.mark.parametrize("with_normals", [False, True])
@pytest.mark.parametrize("fmt", ["xyz", "txt"])
def test_xyz_round_trip(sep: str, with_normals: bool, fmt: str) -> None:
    points, normals = _cloud()
    table = np.hstack([points, normals]) if with_normals else points
    lines = ["# exported by a scanner", ""]
    lines += [sep.join(repr(float(v)) for v in row) for row in table]
    cloud = read_prompt(("\n".join(lines) + "\n").encode(), fmt)
    np.testing.assert_allclose(cloud.points, points, rtol=0, atol=1e-12)
    if with_normals:
        assert cloud.normals is not None
        np.testing.assert_allclose(cloud.normals, normals, atol=1e-12)
    else:
        assert cloud.normals is None


@pytest.mark.parametrize("with_normals", [False, True])
def test_npy_round_trip(with_normals: bool) -> None:
    points, normals = _cloud()
    buffer = io.BytesIO()
    np.save(buffer, np.hstack([points, normals]) if with_normals else points.astype(np.float32))
    cloud = read_prompt(buffer.getvalue(), "npy")
    np.testing.assert_allclose(cloud.points, points, atol=1e-6)
    assert cloud.points.dtype == np.float64
    assert (cloud.normals is not None) == with_normals


@pytest.mark.parametrize("layout", ["points", "points+normals", "single3", "single6"])
def test_npz_round_trip(layout: str) -> None:
    points, normals = _cloud()
    buffer = io.BytesIO()
    if layout == "points":
        np.savez(buffer, points=points)
    elif layout == "points+normals":
        np.savez_compressed(buffer, points=points, normals=normals)
    elif layout == "single3":
        np.savez(buffer, cloud=points)
    else:
        np.savez(buffer, np.hstack([points, normals]))
    cloud = read_prompt(buffer.getvalue(), "npz")
    np.testing.assert_allclose(cloud.points, points)
    if layout in ("points+normals", "single6"):
        assert cloud.normals is not None
        np.testing.assert_allclose(cloud.normals, normals)
    else:
        assert cloud.normals is None


@pytest.mark.parametrize("fmt", ["obj", "stl", "off", "glb", "gltf"])
def test_mesh_round_trip_samples_the_surface(fmt: str) -> None:
    cloud = read_prompt(_box_bytes(fmt), fmt, sample_points=1000, seed=3)
    assert cloud.points.shape == (1000, 3)
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    half = np.array([0.5, 1.0, 1.5])
    # every sample lies on the box surface: on some face, inside the others' bounds
    on_face = np.isclose(np.abs(cloud.points), half, atol=1e-6)
    assert on_face.any(axis=1).all()
    assert (np.abs(cloud.points) <= half + 1e-6).all()
    assert cloud.normals is not None
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    # the normal of each sample is its face's outward axis
    assert (np.einsum("ij,ij->i", cloud.normals, np.sign(cloud.points) * on_face) > 0.99).all()
    # area weighting: the two 2x3 faces (x = ±0.5) carry 12/22 of the area
    share = on_face[:, 0].mean()
    assert abs(share - 12 / 22) < 0.05


def test_mesh_sampling_is_seeded() -> None:
    data = _box_bytes("obj")
    a = read_prompt(data, "obj", sample_points=256, seed=7)
    b = read_prompt(data, "obj", sample_points=256, seed=7)
    c = read_prompt(data, "obj", sample_points=256, seed=8)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.normals is not None and b.normals is not None
    np.testing.assert_array_equal(a.normals, b.normals)
    assert not np.array_equal(a.points, c.points)


def test_glb_scene_with_several_meshes_is_concatenated() -> None:
    scene = trimesh.Scene(
        [trimesh.creation.box(), trimesh.creation.icosphere().apply_translation((3.0, 0, 0))]
    )
    cloud = read_prompt(scene.export(file_type="glb"), "glb", sample_points=2000)
    assert (cloud.points[:, 0] < 0.6).any() and (cloud.points[:, 0] > 2.0).any()


def test_large_cloud_is_not_subsampled() -> None:
    points, _ = _cloud(n=5000)
    cloud = read_prompt(_ply(points, fmt="binary_little_endian"), "ply", sample_points=100)
    assert len(cloud) == 5000


def test_non_unit_normals_are_normalized() -> None:
    points, normals = _cloud()
    cloud = read_prompt(_ply(points, normals * 3.0, dtype="double"), "ply")
    assert cloud.normals is not None
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-12)


def test_fmt_accepts_dot_and_upper_case() -> None:
    points, _ = _cloud()
    buffer = io.BytesIO()
    np.save(buffer, points)
    assert len(read_prompt(buffer.getvalue(), ".NPY")) == N


def test_io_imports_neither_scipy_nor_open3d() -> None:
    code = (
        "import sys, worker.pipeline.io\n"
        "print([m for m in ('scipy', 'open3d', 'torch') if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------- bad input


def test_empty_bytes() -> None:
    for fmt in ("ply", "xyz", "npy", "obj"):
        with pytest.raises(InvalidPrompt, match="empty file"):
            read_prompt(b"", fmt)


def test_too_many_bytes() -> None:
    with pytest.raises(InvalidPrompt, match="too large: 2000 bytes; the limit is 1000"):
        read_prompt(b"0" * 2000, "xyz", limits=CloudLimits(max_bytes=1000))


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_truncated_binary_ply(fmt: str) -> None:
    points, normals = _cloud()
    data = _ply(points, normals, fmt=fmt)
    row = 6 * 4
    with pytest.raises(
        InvalidPrompt, match=rf"truncated PLY: header declares {N} vertices, found {N - 11}"
    ):
        read_prompt(data[: -row * 10 - 3], "ply")


def test_truncated_binary_ply_in_a_list_element() -> None:
    points, _ = _cloud()
    data = _ply(points, fmt="binary_little_endian", extra=True)
    cut = data.index(b"end_header\n") + len(b"end_header\n") + 5
    with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 2 'camera' entries"):
        read_prompt(data[:cut], "ply")


def test_truncated_binary_ply_faces() -> None:
    box = trimesh.creation.box()
    data = _ply(np.asarray(box.vertices), fmt="binary_little_endian", faces=np.asarray(box.faces))
    with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 12 faces, found 9"):
        read_prompt(data[: -13 * 2 - 5], "ply")
    with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 12 faces, found 11"):
        read_prompt(data[:-1], "ply")


def test_truncated_ascii_ply() -> None:
    points, _ = _cloud()
    data = _ply(points, declared=N + 50)
    with pytest.raises(
        InvalidPrompt, match=rf"truncated PLY: header declares {N + 50} vertices, found {N}"
    ):
        read_prompt(data, "ply")


def test_truncated_ascii_ply_faces() -> None:
    box = trimesh.creation.box()
    data = _ply(np.asarray(box.vertices), faces=np.asarray(box.faces))
    data = b"\n".join(data.split(b"\n")[:-5]) + b"\n"
    with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 12 faces, found 8"):
        read_prompt(data, "ply")


def test_ascii_ply_row_with_wrong_width() -> None:
    points, _ = _cloud()
    lines = _ply(points).split(b"\n")
    at = lines.index(b"end_header") + 5
    lines[at] = lines[at] + b" 9"
    with pytest.raises(InvalidPrompt, match="PLY vertex 4 is malformed"):
        read_prompt(b"\n".join(lines), "ply")


@pytest.mark.parametrize(
    "data, message",
    [
        (b"plx\nformat ascii 1.0\n", "not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", "no 'end_header'"),
        (b"ply\nformat utf8 1.0\nend_header\n", "unknown format"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n", "'half'"),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n",
            "lacks properties y, z",
        ),
    ],
)
def test_bad_ply_header(data: bytes, message: str) -> None:
    with pytest.raises(InvalidPrompt, match=message):
        read_prompt(data, "ply")


@pytest.mark.parametrize("bad, label", [(np.nan, "NaN"), (np.inf, "inf"), (-np.inf, "-inf")])
def test_non_finite_coordinates(bad: float, label: str) -> None:
    points, _ = _cloud()
    points[[3, 10, 50], [0, 1, 2]] = bad
    with pytest.raises(InvalidPrompt, match="prompt has 3 NaN/inf coordinates"):
        read_prompt(_ply(points, fmt="binary_little_endian"), "ply")
    text = "\n".join(" ".join(str(v) for v in row) for row in points).encode()
    assert label.lstrip("-").lower() in text.decode().lower()
    with pytest.raises(InvalidPrompt, match="prompt has 3 NaN/inf coordinates"):
        read_prompt(text, "xyz")


def test_non_finite_normals() -> None:
    points, normals = _cloud()
    normals[7] = np.nan
    with pytest.raises(InvalidPrompt, match="prompt has 3 NaN/inf normal components"):
        read_prompt(_ply(points, normals, fmt="binary_big_endian"), "ply")


def test_zero_length_normals() -> None:
    points, normals = _cloud()
    normals[[1, 2]] = 0.0
    with pytest.raises(InvalidPrompt, match="prompt has 2 zero-length normals"):
        read_prompt(_ply(points, normals), "ply")


def test_too_few_points() -> None:
    points, _ = _cloud(n=10)
    with pytest.raises(InvalidPrompt, match="prompt has 10 points; at least 64 are needed"):
        read_prompt(_ply(points), "ply")
    buffer = io.BytesIO()
    np.save(buffer, points)
    with pytest.raises(InvalidPrompt, match="prompt has 10 points; at least 64 are needed"):
        read_prompt(buffer.getvalue(), "npy")


def test_too_many_points() -> None:
    points, _ = _cloud()
    limits = CloudLimits(max_points=150)
    with pytest.raises(InvalidPrompt, match=f"prompt has {N} points; at most 150 are accepted"):
        read_prompt(_ply(points, fmt="binary_little_endian"), "ply", limits=limits)
    buffer = io.BytesIO()
    np.save(buffer, points)
    with pytest.raises(InvalidPrompt, match=f"prompt has {N} points; at most 150"):
        read_prompt(buffer.getvalue(), "npy", limits=limits)
    text = "\n".join(" ".join(str(v) for v in row) for row in points).encode()
    with pytest.raises(InvalidPrompt, match="at most 150 are accepted"):
        read_prompt(text, "xyz", limits=limits)


def test_sample_points_out_of_range() -> None:
    with pytest.raises(InvalidPrompt, match="sample_points=10 is out of range"):
        read_prompt(_box_bytes("obj"), "obj", sample_points=10)


def test_degenerate_cloud() -> None:
    points = np.tile([1.0, 2.0, 3.0], (100, 1))
    with pytest.raises(InvalidPrompt, match="degenerate prompt: all 100 points coincide"):
        read_prompt(_ply(points), "ply")


def test_tiny_cloud_is_refused_for_its_size_not_as_coincident() -> None:
    points, _ = _cloud()
    with pytest.raises(InvalidPrompt, match=r"bounding box is 2e-30 across; at least 1e-12"):
        read_prompt(_ply(points * 1e-30 - 1e-30 * points.min(axis=0)), "ply")


@pytest.mark.parametrize("scale", [1e39, 1e200])
def test_coordinates_beyond_float32_meshes_are_refused(scale: float) -> None:
    """1e39 is finite in float64 but inf in the float32 GLB; 1e200 broke qhull in the
    worker. Both are refused when the prompt is read, naming the bound."""
    points, _ = _cloud()
    with pytest.raises(InvalidPrompt, match=r"600 coordinates beyond ±1e\+12 .*32-bit floats"):
        read_prompt(_ply(points * scale, fmt="binary_little_endian", dtype="double"), "ply")
    assert len(read_prompt(_ply(points * 1e9, dtype="double"), "ply").points) == N


def test_obj_with_a_nan_vertex_is_refused_not_repaired() -> None:
    """trimesh's processing would drop the NaN vertex and its face; the prompt is refused."""
    obj = b"v 0 0 0\nv 1 0 0\nv 1 1 nan\nv 0 1 0\nf 1 2 3\nf 1 3 4\nf 1 2 4\n"
    with pytest.raises(InvalidPrompt, match="obj mesh has 1 NaN/inf vertex coordinates"):
        read_prompt(obj, "obj")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_with_more_data_than_its_header_declares(fmt: str) -> None:
    """A header that under-counts would silently lose the rest: refused."""
    points, _ = _cloud()
    data = _ply(points, fmt=fmt, declared=N // 2)
    unit = "lines" if fmt == "ascii" else "bytes"
    extra = N // 2 if fmt == "ascii" else 12 * (N // 2)
    with pytest.raises(
        InvalidPrompt, match=f"PLY holds {extra} more {unit} after the elements .*100 vertex"
    ):
        read_prompt(data, "ply")
    # a newline, zero padding or a DOS end-of-file mark after the last element is not data
    for tail in (b"\n", b"\x00" * 64, b"\x1a"):
        assert len(read_prompt(_ply(points, fmt=fmt) + tail, "ply").points) == N


@pytest.mark.parametrize("fmt", ["obj", "glb", "stl", "off", "gltf", "ply"])
def test_random_bytes_mesh(fmt: str) -> None:
    garbage = np.random.default_rng(0).bytes(4096)
    pattern = "not a PLY file" if fmt == "ply" else f"could not read {fmt} mesh"
    with pytest.raises(InvalidPrompt, match=pattern):
        read_prompt(garbage, fmt)


def test_mesh_without_faces() -> None:
    with pytest.raises(InvalidPrompt, match="could not read obj mesh: it has no faces"):
        read_prompt(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "obj")


def test_ragged_xyz() -> None:
    text = b"# header\n0 0 0\n1 1 1\n\n2 2 2 5\n3 3 3\n"
    with pytest.raises(InvalidPrompt, match="ragged xyz rows: line 5 has 4 values"):
        read_prompt(text, "xyz")


def test_xyz_wrong_width_and_non_numeric() -> None:
    with pytest.raises(InvalidPrompt, match=r"txt line 2: expected 3 values .* got 2"):
        read_prompt(b"# two columns\n1 2\n3 4\n", "txt")
    rows = [f"{i} {i} {i}" for i in range(100)]
    rows[41] = "1 two 3"
    with pytest.raises(InvalidPrompt, match="xyz line 42: 'two' is not a number"):
        read_prompt("\n".join(rows).encode(), "xyz")
    for token in ("1_0", "\u0661"):  # float() takes a digit separator and Arabic-Indic digits
        rows[41] = f"1 {token} 3"
        with pytest.raises(InvalidPrompt, match=f"xyz line 42: '{token}' is not a number"):
            read_prompt("\n".join(rows).encode(), "xyz")
    rows[41] = "1\u00a02\u00a03"  # non-ASCII blanks still separate values
    assert read_prompt("\n".join(rows).encode(), "xyz").points.shape == (100, 3)
    with pytest.raises(InvalidPrompt, match="xyz prompt has no data rows"):
        read_prompt(b"# nothing here\n\n", "xyz")
    with pytest.raises(InvalidPrompt, match="not UTF-8 text"):
        read_prompt(b"\xff\xfe\x00garbage", "xyz")


def test_pickled_npy() -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"points": [1, 2, 3]}], dtype=object), allow_pickle=True)
    with pytest.raises(InvalidPrompt, match="npy prompt holds pickled Python objects"):
        read_prompt(buffer.getvalue(), "npy")
    with pytest.raises(InvalidPrompt, match="npy prompt holds pickled data"):
        read_prompt(pickle.dumps(np.zeros((100, 3))), "npy")


def test_pickled_npz() -> None:
    buffer = io.BytesIO()
    np.savez(buffer, points=np.array([object()] * 3, dtype=object))
    with pytest.raises(InvalidPrompt, match="npz prompt holds pickled Python objects"):
        read_prompt(buffer.getvalue(), "npz")


@pytest.mark.parametrize(
    "arrays, message",
    [
        ({"points": np.zeros((100, 2))}, r"'points' must be \(n,3\)"),
        ({"points": np.zeros((100, 3)), "normals": np.zeros((99, 3))}, "'normals' must match"),
        ({"a": np.zeros((100, 3)), "b": np.zeros((100, 3))}, "needs a 'points' array"),
        ({"cloud": np.zeros((100, 4))}, r"must be \(n,3\) or \(n,6\)"),
        ({"points": np.array(["a"] * 300).reshape(100, 3)}, "must hold real numbers"),
    ],
)
def test_bad_npz_layout(arrays: dict[str, Any], message: str) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    with pytest.raises(InvalidPrompt, match=message):
        read_prompt(buffer.getvalue(), "npz")


def test_bad_npy_bytes() -> None:
    with pytest.raises(InvalidPrompt, match="not a valid npy file"):
        read_prompt(b"just some text", "npy")
    buffer = io.BytesIO()
    np.save(buffer, np.zeros((100, 3)))
    with pytest.raises(InvalidPrompt, match="could not read npy array"):
        read_prompt(buffer.getvalue()[:-100], "npy")
    with pytest.raises(InvalidPrompt, match="could not read npz archive"):
        read_prompt(b"PK\x03\x04" + bytes(100), "npz")


def test_validate_cloud_directly() -> None:
    points, normals = _cloud()
    cloud = validate_cloud(PointCloud(points[:, :].T.copy().T, normals * 2), CloudLimits())
    assert cloud.points.flags.c_contiguous
    assert cloud.normals is not None
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0)
    with pytest.raises(InvalidPrompt, match="at least 500 are needed"):
        validate_cloud(PointCloud(points), CloudLimits(min_points=500))


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_vertex_element_with_a_list_property(fmt: str) -> None:
    points, normals = _cloud()
    order = ">" if fmt == "binary_big_endian" else "<"
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {N}\nproperty double x\nproperty double y\n"
        "property double z\nproperty list uchar float weights\nproperty double nx\n"
        "property double ny\nproperty double nz\nelement edge 0\nproperty int a\nend_header\n"
    ).encode()
    chunks: list[bytes] = []
    for i, (p, n) in enumerate(zip(points, normals, strict=True)):
        weights = np.arange(i % 4, dtype=np.float32)
        if fmt == "ascii":
            values = [*(repr(float(v)) for v in p), str(len(weights))]
            values += [*map(str, weights), *(repr(float(v)) for v in n)]
            chunks.append((" ".join(values) + "\n").encode())
        else:
            chunks.append(
                np.asarray(p, order + "f8").tobytes()
                + bytes([len(weights)])
                + weights.astype(order + "f4").tobytes()
                + np.asarray(n, order + "f8").tobytes()
            )
    cloud = read_prompt(header + b"".join(chunks), "ply")
    np.testing.assert_allclose(cloud.points, points, atol=1e-12)
    assert cloud.normals is not None
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-12)
    with pytest.raises(InvalidPrompt, match=f"truncated PLY: header declares {N} vertices"):
        read_prompt(header + b"".join(chunks)[:-40], "ply")


def test_binary_ply_with_mixed_polygon_faces() -> None:
    """A quad and triangles in one face list: walked entry by entry, then read by trimesh."""
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], dtype=np.float64
    )
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 5\n"
        b"property list uchar int vertex_indices\nend_header\n"
    )
    faces = [[0, 3, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    body = vertices.astype("<f4").tobytes()
    for face in faces:
        body += bytes([len(face)]) + np.asarray(face, "<i4").tobytes()
    cloud = read_prompt(header + body, "ply", sample_points=300)
    assert cloud.points.shape == (300, 3)
    assert (cloud.points[:, 2] >= -1e-9).all() and (cloud.points[:, 2] <= 1 + 1e-9).all()
    with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 5 faces, found 4"):
        read_prompt(header + body[:-3], "ply")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_face_index_out_of_range(fmt: str) -> None:
    box = trimesh.creation.box()
    faces = np.asarray(box.faces).copy()
    faces[4, 1] = 8
    with pytest.raises(InvalidPrompt, match="PLY face refers to vertex 8, but the mesh has 8"):
        read_prompt(_ply(np.asarray(box.vertices), fmt=fmt, faces=faces), "ply")


def test_ascii_ply_quads_are_triangulated() -> None:
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    vertices = np.asarray(box.vertices)
    # the six faces of the box as quads, found from the triangle pairs sharing a normal
    quads = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            ring = np.flatnonzero(np.isclose(vertices[:, axis], side))
            others = [a for a in range(3) if a != axis]
            angle = np.arctan2(*(vertices[ring][:, others].T))
            quads.append(ring[np.argsort(angle)])
    header = (
        "ply\nformat ascii 1.0\nelement vertex 8\nproperty double x\nproperty double y\n"
        "property double z\nelement face 6\nproperty list uchar uint vertex_indices\n"
        "property uchar flags\nend_header\n"
    )
    rows = [" ".join(map(str, v)) for v in vertices]
    rows += ["4 " + " ".join(map(str, q)) + " 1" for q in quads]
    cloud = read_prompt((header + "\n".join(rows) + "\n").encode(), "ply", sample_points=600)
    assert cloud.points.shape == (600, 3)
    on_face = np.isclose(np.abs(cloud.points), 1.0, atol=1e-9)
    assert on_face.any(axis=1).all()


def test_degenerate_mesh() -> None:
    obj = b"v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n"
    with pytest.raises(InvalidPrompt, match="degenerate obj mesh: its surface area is zero"):
        read_prompt(obj, "obj")


def test_ascii_ply_digit_separator_is_not_a_number() -> None:
    points, _ = _cloud()
    body = _ply(points).decode()
    head, _, rest = body.partition("end_header\n")
    first, _, others = rest.partition("\n")
    bad = head + "end_header\n" + " ".join(["1_0", *first.split()[1:]]) + "\n" + others
    with pytest.raises(InvalidPrompt, match="ascii PLY body: '1_0' is not a number"):
        read_prompt(bad.encode(), "ply")


# --------------------------------------------------------------------------- audit fixes


def _mesh_text(fmt: str, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> bytes:
    """An OBJ or OFF written by hand with every float64 digit (trimesh's writers round)."""
    rows = [" ".join(repr(float(c)) for c in v) for v in vertices]
    if fmt == "obj":
        lines = [f"v {r}" for r in rows] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    else:
        lines = ["OFF", f"{len(vertices)} {len(faces)} 0", *rows]
        lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode()


def _box_mesh(fmt: str, scale: float, offset: float) -> bytes:
    """A 1 × 1 × 1 box scaled by ``scale`` and moved by ``offset`` along every axis."""
    box = trimesh.creation.box()
    vertices = np.asarray(box.vertices) * scale + offset
    faces = np.asarray(box.faces, np.int64)
    if fmt in ("obj", "off"):
        return _mesh_text(fmt, vertices, faces)
    data = trimesh.Trimesh(vertices, faces, process=False).export(file_type=fmt)
    return data.encode() if isinstance(data, str) else data


@pytest.mark.parametrize(
    "fmt, scale, offset",
    [
        ("obj", 2e11, 0.0),
        ("obj", 9e11, 0.0),
        ("obj", 1.0, 5e11),
        ("obj", 2e11, 4e11),
        ("off", 2e11, -4e11),
        ("stl", 2e11, 0.0),
        ("glb", 1e12, 0.0),
    ],
)
def test_mesh_with_huge_coordinates_is_sampled_up_to_the_bound(
    fmt: str, scale: float, offset: float
) -> None:
    """trimesh's vertex merge rounds coordinates × 1e8 into int64: beyond ~9.2e10 that
    overflowed, merged every vertex into one and the mesh was refused as having no area."""
    cloud = read_prompt(_box_mesh(fmt, scale, offset), fmt, sample_points=600)
    local = (cloud.points - offset) / scale  # on the unit box's surface
    np.testing.assert_allclose(np.abs(local).max(axis=1), 0.5, atol=1e-6)
    assert cloud.normals is not None
    np.testing.assert_allclose(np.abs(cloud.normals).max(axis=1), 1.0, atol=1e-9)


def test_mesh_beyond_the_bound_is_refused_naming_the_bound() -> None:
    with pytest.raises(InvalidPrompt, match=r"obj mesh has 12 coordinates beyond ±1e\+12"):
        read_prompt(_box_mesh("obj", 2e12, 5e11), "obj")
    with pytest.raises(InvalidPrompt, match=r"ply mesh has 24 coordinates beyond ±1e\+12"):
        box = trimesh.creation.box()
        data = _ply(np.asarray(box.vertices) * 3e12, dtype="double", faces=box.faces)
        read_prompt(data, "ply")


@pytest.mark.parametrize(
    "what, points",
    [
        ("64 points, 2 distinct", np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]], 32, axis=0)),
        ("20,000 copies and 1 outlier", np.vstack([np.zeros((20_000, 3)), [[1.0, 1.0, 1.0]]])),
        ("1,000 on a line", np.linspace(0.0, 1.0, 1000)[:, None] * [1.0, 2.0, 3.0]),
        (
            "a line at UTM-like coordinates",
            np.linspace(0.0, 10.0, 500)[:, None] * [0.6, 0.8, 0.0] + [5e5, 5e6, 100.0],
        ),
    ],
)
def test_collinear_cloud_is_refused_at_validation(what: str, points: NDArray[np.float64]) -> None:
    """These passed the count and box checks and then failed inside the job."""
    buffer = io.BytesIO()
    np.save(buffer, points)
    with pytest.raises(InvalidPrompt, match=r"degenerate prompt: its \d+ points lie on one line"):
        read_prompt(buffer.getvalue(), "npy")


def test_planar_and_barely_non_collinear_clouds_are_accepted() -> None:
    grid = np.random.default_rng(0).uniform(size=(500, 2))
    for plane in (np.c_[grid, np.zeros(500)], np.c_[grid, grid @ [0.3, -2.0]] + 1e4):
        assert validate_cloud(PointCloud(plane), CloudLimits()).points.shape == (500, 3)
    three = np.repeat([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1e-3, 0.0]], 30, axis=0)
    assert len(validate_cloud(PointCloud(three), CloudLimits())) == 90


def test_ascii_ply_rows_must_each_have_the_header_width() -> None:
    """Row 0 one value too many and row 1 one too few: the total matches, the rows do not."""
    points, _ = _cloud()
    head, _, body = _ply(points).decode().partition("end_header\n")
    rows = body.splitlines()
    moved = rows[1].split()
    rows[0] += " " + moved[0]
    rows[1] = " ".join(moved[1:])
    with pytest.raises(InvalidPrompt, match="PLY vertex 0 is malformed"):
        read_prompt((head + "end_header\n" + "\n".join(rows) + "\n").encode(), "ply")
    box = trimesh.creation.box()
    head, _, body = (
        _ply(np.asarray(box.vertices), faces=box.faces).decode().partition("end_header\n")
    )
    rows = body.splitlines()
    rows[8] += " 3"  # face 0 takes the count of face 1
    rows[9] = rows[9].split(" ", 1)[1]
    with pytest.raises(InvalidPrompt, match="PLY face 0 is malformed"):
        read_prompt((head + "end_header\n" + "\n".join(rows) + "\n").encode(), "ply")


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_comment_mentioning_end_header_is_a_comment(fmt: str) -> None:
    points, normals = _cloud()
    data = _ply(points, normals, fmt=fmt, dtype="double")
    data = data.replace(b"comment written", b"comment written before end_header was added\ncomment")
    cloud = read_prompt(data, "ply")
    np.testing.assert_allclose(cloud.points, points, atol=1e-6)
    assert cloud.normals is not None


def test_xyz_empty_field_is_refused_naming_the_line() -> None:
    rows = [f"{i}.0,{i}.5,{-i}.0" for i in range(100)]
    for bad in ("1.0,,2.0,3.0", ",1.0,2.0,3.0", "1.0, ,2.0"):
        rows[41] = bad
        with pytest.raises(InvalidPrompt, match="xyz line 42 has an empty field"):
            read_prompt("\n".join(rows).encode(), "xyz")
    rows[41] = "1.0,2.0,3.0,"  # a trailing comma ends the row: nothing is shifted
    assert read_prompt("\n".join(rows).encode(), "xyz").points.shape == (100, 3)


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply", "xyz", "npy"])
def test_gzip_compressed_prompt_says_so(fmt: str) -> None:
    import gzip

    raw = {"obj": _box_bytes("obj"), "stl": _box_bytes("stl")}.get(fmt, b"data" * 100)
    with pytest.raises(InvalidPrompt, match=f"the {fmt} file is gzip-compressed"):
        read_prompt(gzip.compress(raw), fmt)


def test_binary_stl_whose_length_does_not_match_its_header() -> None:
    data = _box_bytes("stl")  # 12 triangles: 84 + 12 × 50 bytes
    with pytest.raises(
        InvalidPrompt,
        match=r"header declares 12 triangles \(684 bytes\), but the file holds 654 bytes "
        r"\(11 triangles and 20 more bytes\)",
    ):
        read_prompt(data[:-30], "stl")
    wrong = data[:80] + (1000).to_bytes(4, "little") + data[84:]
    with pytest.raises(InvalidPrompt, match=r"declares 1000 triangles .* holds 684 bytes"):
        read_prompt(wrong, "stl")


def test_gltf_with_external_buffers_asks_for_a_glb() -> None:
    files = trimesh.exchange.gltf.export_gltf(trimesh.creation.box())  # buffers apart
    with pytest.raises(
        InvalidPrompt, match=r"external buffer files \(gltf_buffer_0.bin, .*upload a \.glb"
    ):
        read_prompt(files["model.gltf"], "gltf")


@pytest.mark.parametrize("name", ["normals", "colors", "labels"])
def test_lone_npz_array_with_another_name_is_not_taken_as_points(name: str) -> None:
    points, normals = _cloud()
    buffer = io.BytesIO()
    np.savez(buffer, **{name: normals})
    with pytest.raises(InvalidPrompt, match=rf"needs a 'points' array .*\['{name}'\].*arr_0"):
        read_prompt(buffer.getvalue(), "npz")
    for accepted in ("arr_0", "xyz", "points"):
        buffer = io.BytesIO()
        np.savez(buffer, **{accepted: points})
        np.testing.assert_allclose(read_prompt(buffer.getvalue(), "npz").points, points)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_a_ply_mesh_with_face_colours_reads_as_trimesh_reads_it(encoding: str) -> None:
    """Per-face colours beside the index list (MeshLab writes them) sent every face
    through the entry-by-entry walk: 1.3M faces took 6 s to import instead of 1.6 s."""
    import trimesh

    from worker.pipeline.io import read_ply_mesh

    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.visual.face_colors = np.random.default_rng(0).integers(0, 255, (len(mesh.faces), 4))
    data = mesh.export(file_type="ply", encoding=encoding)
    vertices, faces = read_ply_mesh(data)
    np.testing.assert_array_equal(faces, mesh.faces)
    np.testing.assert_allclose(vertices, mesh.vertices, rtol=1e-6, atol=1e-7)
    if encoding == "binary":  # and a cut one is still refused, naming where it ends
        with pytest.raises(InvalidPrompt, match="truncated PLY: header declares 1280 faces"):
            read_ply_mesh(data[:-30])


def test_a_binary_ply_of_triangles_and_quads_with_colours_is_walked() -> None:
    from worker.pipeline.io import read_ply_mesh

    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 2\nproperty uchar red\n"
        b"property list uchar int vertex_indices\nproperty uchar blue\nend_header\n"
    )
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], "<f4")
    body = vertices.tobytes()
    body += bytes([7, 3]) + np.array([0, 1, 4], "<i4").tobytes() + bytes([9])
    body += bytes([7, 4]) + np.array([0, 1, 2, 3], "<i4").tobytes() + bytes([9])
    _, faces = read_ply_mesh(header + body)
    assert sorted(map(tuple, faces.tolist())) == [(0, 1, 2), (0, 1, 4), (0, 2, 3)]
