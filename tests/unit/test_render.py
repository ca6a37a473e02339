"""The software renderer against known answers: extents, depths, occlusion, perspective."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from worker.cli import main
from worker.pipeline import render as render_module
from worker.pipeline.cameras import Camera, framing_camera
from worker.pipeline.render import normalize_mesh, render, render_views, to_png
from worker.pipeline.types import MeshData

# 12 triangles of the unit cube [0,1]³ (corner i has coordinates the bits of i)
_CUBE_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # x = 0, x = 1
        [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # y = 0, y = 1
        [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],  # z = 0, z = 1
    ],
    dtype=np.int64,
)  # fmt: skip


def box(
    size: tuple[float, float, float], centre: tuple[float, float, float] = (0, 0, 0)
) -> MeshData:
    corners = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=np.float64)
    vertices = (corners - 0.5) * np.asarray(size) + np.asarray(centre)
    return MeshData(vertices, _CUBE_FACES.copy())


def merge(*meshes: MeshData) -> MeshData:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return MeshData(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
    )


def quad(corners: list[list[float]]) -> MeshData:
    return MeshData(np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int64))


def extent(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(first col, last col + 1, first row, last row + 1) of the True pixels."""
    rows, cols = np.nonzero(mask)
    return int(cols.min()), int(cols.max()) + 1, int(rows.min()), int(rows.max()) + 1


def test_unit_cube_front_covers_the_central_half() -> None:
    camera = Camera.view("front", 64, ortho_scale=2.0)
    mask = render(box((1, 1, 1)), camera, "silhouette")
    assert mask.shape == (64, 64) and mask.dtype == np.bool_
    assert mask[17:47, 17:47].all()  # the central half, less a 1-pixel border
    outside = np.ones_like(mask)
    outside[15:49, 15:49] = False
    assert not mask[outside].any()
    assert abs(int(mask.sum()) - 32 * 32) <= 4 * 32
    assert extent(mask) == (16, 48, 16, 48)  # edges fall between pixel centres: exact


@pytest.mark.parametrize("distance", [2.0, 3.5])
def test_depth_of_the_front_face_is_its_distance(distance: float) -> None:
    camera = Camera.view("front", 64, ortho_scale=2.0, distance=distance)
    depth = render(box((1, 1, 1)), camera, "depth")
    assert depth.dtype == np.float32
    mask = render(box((1, 1, 1)), camera, "silhouette")
    np.testing.assert_allclose(depth[mask], distance - 0.5, atol=1e-6)
    assert np.isinf(depth[~mask]).all()


def test_an_occluded_box_does_not_show_in_depth() -> None:
    camera = Camera.view("front", 64, ortho_scale=2.0)
    small = box((0.2, 0.2, 0.2), (0.0, 0.0, -0.8))  # behind the big cube, seen from +Z
    both = merge(box((1, 1, 1)), small)
    depth = render(both, camera, "depth")
    np.testing.assert_allclose(depth[np.isfinite(depth)], 1.5, atol=1e-6)
    # the same small box is drawn when nothing is in front of it ...
    alone = render(small, camera, "depth")
    assert alone[32, 32] == pytest.approx(2.0 + 0.7)  # its front face is at z = −0.7
    # ... and from behind it is the nearer one
    back = render(both, Camera.view("back", 64, ortho_scale=2.0), "depth")
    assert back[32, 32] == pytest.approx(2.0 - 0.9)
    assert back[32, 5] == np.inf and back[32, 20] == pytest.approx(1.5)


def test_views_follow_the_convention() -> None:
    # 50 pixels per unit; the box is off-centre so a flipped axis moves it
    mesh = box((0.2, 0.6, 1.0), (0.3, 0.1, 0.2))
    size, px = 100, 50

    def edges(lo: float, hi: float, sign: float) -> tuple[int, int]:
        a, b = 50 + sign * lo * px, 50 + sign * hi * px
        return round(min(a, b)), round(max(a, b))

    def seen(label: str) -> tuple[int, int, int, int]:
        return extent(render(mesh, Camera.view(label, size, ortho_scale=2.0), "silhouette"))

    x, y, z = (0.2, 0.4), (-0.2, 0.4), (-0.3, 0.7)
    # front: right +X, up +Y
    assert seen("front") == (*edges(*x, 1), *edges(*y, -1))
    # top: right +X, up −Z (so +Z goes down the image)
    assert seen("top") == (*edges(*x, 1), *edges(*z, 1))
    # left: right +Z, up +Y
    assert seen("left") == (*edges(*z, 1), *edges(*y, -1))
    # sizes in pixels: 0.2 → 10, 0.6 → 30, 1.0 → 50
    c0, c1, r0, r1 = seen("top")
    assert (c1 - c0, r1 - r0) == (10, 50)


def test_perspective_square_covers_the_predicted_width() -> None:
    size, fov, distance, side = 128, 40.0, 2.0, 0.5
    camera = Camera.view("front", size, projection="perspective", fov_deg=fov, distance=distance)
    h = side / 2
    square = quad([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])
    mask = render(square, camera, "silhouette")
    f = size / 2 / math.tan(math.radians(fov) / 2)
    predicted = f * side / distance  # ≈ 43.9 pixels
    assert abs(int(mask[size // 2].sum()) - predicted) <= 1.0
    assert abs(int(mask[:, size // 2].sum()) - predicted) <= 1.0
    depth = render(square, camera, "depth")
    np.testing.assert_allclose(depth[mask], distance, rtol=1e-6)


def test_perspective_depth_is_perspective_correct() -> None:
    # a tilted plane: every pixel's depth must unproject onto it (depth interpolated
    # linearly in the image would bow away from the plane)
    camera = Camera(96, 96, -30.0, 20.0, "perspective", distance=2.5)
    plane = quad([[-1, -0.5, -1], [1, 0.5, -1], [1, 0.5, 1], [-1, -0.5, 1]])  # y = x / 2
    depth = render(plane, camera, "depth")
    rows, cols = np.nonzero(np.isfinite(depth))
    assert len(rows) > 1000
    points = camera.unproject(np.stack([cols + 0.5, rows + 0.5], 1), depth[rows, cols])
    np.testing.assert_allclose(points[:, 1], points[:, 0] / 2, atol=1e-5)


def test_perspective_clips_triangles_that_reach_behind_the_camera() -> None:
    # a floor under the camera running far behind it: its near part must still be drawn
    camera = Camera.view("front", 64, projection="perspective", distance=2.0)
    floor = quad([[-20, -0.5, -20], [20, -0.5, -20], [20, -0.5, 20], [-20, -0.5, 20]])
    depth = render(floor, camera, "depth")
    assert np.isfinite(depth[-1]).all()  # the bottom row sees the floor close by
    assert not np.isfinite(depth[:31]).any()  # above the horizon: nothing
    rows, cols = np.nonzero(np.isfinite(depth))
    points = camera.unproject(np.stack([cols + 0.5, rows + 0.5], 1), depth[rows, cols])
    np.testing.assert_allclose(points[:, 1], -0.5, atol=1e-6)
    assert depth[rows, cols].min() > 0


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_shaded_alpha_is_the_silhouette(projection: str) -> None:
    mesh = normalize_mesh(merge(box((1, 0.5, 0.3)), box((0.2, 0.9, 0.2), (0.3, 0.2, 0.1))))
    camera = framing_camera((35.0, 25.0), 80, projection=projection)  # type: ignore[arg-type]
    shaded = render(mesh, camera, "shaded")
    mask = render(mesh, camera, "silhouette")
    assert shaded.shape == (80, 80, 4) and shaded.dtype == np.uint8
    np.testing.assert_array_equal(shaded[..., 3] == 255, mask)
    assert set(np.unique(shaded[..., 3])) == {0, 255}
    assert not shaded[~mask].any()  # background is transparent black
    assert (shaded[mask, :3] > 0).all()
    assert (shaded[..., 0] == shaded[..., 1]).all() and (shaded[..., 1] == shaded[..., 2]).all()


def test_shading_of_a_face_towards_the_camera() -> None:
    shaded = render(box((1, 1, 1)), Camera.view("front", 32, ortho_scale=2.0), "shaded")
    expected = round(255 * render_module.ALBEDO)  # |n·l| = 1
    assert (shaded[16, 16] == [expected, expected, expected, 255]).all()
    oblique = render(box((1, 1, 1)), Camera(64, 64, 45.0, 0.0, ortho_scale=3.0), "shaded")
    lam = math.cos(math.radians(45))
    grey = round(
        255 * render_module.ALBEDO * (render_module.AMBIENT + (1 - render_module.AMBIENT) * lam)
    )
    assert abs(int(oblique[32, 28, 0]) - grey) <= 1


def test_shading_comes_from_the_nearest_face() -> None:
    # a tilted quad hidden behind the cube, listed after it: it must not tint the cube
    camera = Camera.view("front", 32, ortho_scale=2.0)
    hidden = quad([[-0.4, -0.4, -0.6], [0.4, -0.4, -0.9], [0.4, 0.4, -0.9], [-0.4, 0.4, -0.6]])
    alone = render(box((1, 1, 1)), camera, "shaded")
    np.testing.assert_array_equal(render(merge(box((1, 1, 1)), hidden), camera, "shaded"), alone)
    assert render(hidden, camera, "shaded")[16, 16, 0] != alone[16, 16, 0]


def test_small_chunks_give_the_same_image(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    soup = MeshData(rng.uniform(-0.6, 0.6, (300, 3)), rng.integers(0, 300, (100, 3)))
    camera = framing_camera((20.0, 30.0), 64)
    full = render(soup, camera, "depth")
    monkeypatch.setattr(render_module, "CHUNK_PIXELS", 50)  # splits big triangles in bands
    np.testing.assert_array_equal(render(soup, camera, "depth"), full)
    assert np.isfinite(full).sum() > 500


def test_empty_mesh_is_all_background() -> None:
    empty = MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    camera = Camera.view("front", 16)
    assert not render(empty, camera, "silhouette").any()
    assert np.isinf(render(empty, camera, "depth")).all()
    assert not render(empty, camera, "shaded").any()
    with pytest.raises(ValueError, match="no vertices"):
        normalize_mesh(empty)


def test_bad_input_is_refused() -> None:
    camera = Camera.view("front", 16)
    with pytest.raises(ValueError, match="unknown render mode"):
        render(box((1, 1, 1)), camera, "normals")  # type: ignore[arg-type]
    bad = MeshData(np.zeros((3, 3)), np.array([[0, 1, 3]], np.int64))
    with pytest.raises(ValueError, match="out of range"):
        render(bad, camera)
    with pytest.raises(ValueError, match="image must be"):
        to_png(np.zeros((4, 4), np.int32))


def test_normalize_and_render_views_share_one_frame() -> None:
    mesh = box((2.0, 4.0, 1.0), (5.0, -3.0, 1.0))
    normalized = normalize_mesh(mesh)
    lo, hi = normalized.vertices.min(0), normalized.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    assert float((hi - lo).max()) == pytest.approx(1.0)
    views = render_views(mesh, ("front", "top", "left", (30.0, 10.0)), size=110, mode="silhouette")
    assert list(views) == ["front", "top", "left", "az30_el10"]
    front, top, left = (views[k][0] for k in ("front", "top", "left"))
    # 100 pixels per unit in every axis view: heights 1.0 (y) in front and left agree
    assert extent(front)[2:] == extent(left)[2:] == (5, 105)
    assert extent(front)[:2] == extent(top)[:2] == (30, 80)  # x: 0.5 wide, centred
    assert views["front"][1].ortho_scale == views["left"][1].ortho_scale


def test_png_round_trip() -> None:
    mask = np.zeros((6, 8), bool)
    mask[2:4, 3:7] = True
    decoded = np.asarray(Image.open(io.BytesIO(to_png(mask))))
    assert decoded.shape == (6, 8)
    np.testing.assert_array_equal(decoded, np.where(mask, 255, 0))

    depth = np.full((6, 8), np.inf, np.float32)
    depth[1, 1], depth[2, 2], depth[3, 3] = 1.0, 2.0, 3.0
    img = Image.open(io.BytesIO(to_png(depth)))
    values = np.asarray(img).astype(np.int64)
    assert (values[1, 1], values[2, 2], values[3, 3]) == (65535, 32768, 1)  # near is bright
    assert values[0, 0] == 0 and int(values.sum()) == 65535 + 32768 + 1

    rgba = np.random.default_rng(0).integers(0, 256, (5, 7, 4), dtype=np.uint8)
    img = Image.open(io.BytesIO(to_png(rgba)))
    assert img.mode == "RGBA"
    np.testing.assert_array_equal(np.asarray(img), rgba)


_OBJ = "\n".join(
    [f"v {x} {y} {z}" for x in (0, 2) for y in (0, 1) for z in (0, 1)]
    + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in _CUBE_FACES]
)


def test_cli_render_writes_pngs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = tmp_path / "brick.obj"
    obj.write_text(_OBJ)
    out = tmp_path / "one.png"
    assert main(["render", str(obj), "--view", "top", "--size", "48", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out.resolve())
    img = Image.open(out)
    assert img.size == (48, 48) and img.mode == "RGBA"
    alpha = np.asarray(img)[..., 3] > 0
    c0, c1, r0, r1 = extent(alpha)
    assert (c1 - c0, r1 - r0) == (44, 22)  # 2 × 1 in x, z; framed at 1.1 × the longest side

    folder = tmp_path / "views"
    argv = ["render", str(obj), "--view", "front", "--azimuth", "30", "--elevation", "20"]
    argv += ["--mode", "silhouette", "--size", "32", "--out", f"{folder}/"]
    assert main(argv) == 0
    written = capsys.readouterr().out.split()
    assert written == [str(folder / "brick-front.png"), str(folder / "brick-az30_el20.png")]
    for path in written:
        assert Image.open(path).size == (32, 32) and Image.open(path).mode == "L"


def test_cli_render_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = tmp_path / "brick.obj"
    obj.write_text(_OBJ)
    assert main(["render", str(tmp_path / "missing.obj")]) == 2
    assert "no such mesh file" in capsys.readouterr().err
    assert main(["render", str(obj), "--view", "sideways"]) == 2
    err = capsys.readouterr().err
    assert "unknown view(s) sideways" in err and err.count("\n") == 1
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    assert main(["render", str(junk), "--out", str(tmp_path / "j.png")]) == 2
    err = capsys.readouterr().err
    assert "cannot read" in err and err.count("\n") == 1
    assert not list(tmp_path.glob("*.png"))


@pytest.mark.parametrize(
    ("option", "needle"),
    [
        (["--size", "100000"], "--size: 100000 is out of range (16 to 8192)"),
        (["--azimuth", "nan"], "--azimuth: nan is out of range"),
        (["--elevation", "95"], "--elevation: 95 is out of range"),
    ],
)
def test_render_options_out_of_range_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: list[str], needle: str
) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["render", str(tmp_path / "any.obj"), *option])
    assert stop.value.code == 2
    assert needle in capsys.readouterr().err
