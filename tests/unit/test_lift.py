"""The image/text front stage: cameras, sparse structures, safe image reading, visual hull."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from schemas.blobs import BlobRef
from schemas.prompts import ImagePrompt, ImageViewRef, TextPrompt
from schemas.requests import GenerateRequest
from tests.unit import badimages
from worker.pipeline.cameras import VIEWS, Camera, framing_camera
from worker.pipeline.lift import LIFTERS, ImageView, VisualHullConfig, lifter_for
from worker.pipeline.lift.images import ImageLimits, read_image, sniff_format
from worker.pipeline.lift.sparse import (
    SparseStructure,
    from_trellis_coords,
    surface_cloud,
    surface_mesh,
    voxelize,
    zup_to_yup,
)
from worker.pipeline.lift.views import camera_for, decode_views, lift
from worker.pipeline.lift.visual_hull import VisualHullLifter, rectilinearity, silhouette
from worker.pipeline.render import render
from worker.pipeline.types import MeshData

REF = BlobRef(key="0" * 64, size=1)


def _box(extents: tuple[float, float, float], center=(0.0, 0.0, 0.0)) -> MeshData:  # type: ignore[no-untyped-def]
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return MeshData(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))


def _sphere(radius: float = 0.3, r: int = 64) -> SparseStructure:
    g = (np.indices((r, r, r)) + 0.5) / r - 0.5
    return SparseStructure.from_occupancy(np.linalg.norm(g, axis=0) < radius)


# -- cameras ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("label", "right", "up", "towards"),
    [
        ("front", (1, 0, 0), (0, 1, 0), (0, 0, 1)),
        ("back", (-1, 0, 0), (0, 1, 0), (0, 0, -1)),
        ("left", (0, 0, 1), (0, 1, 0), (-1, 0, 0)),
        ("right", (0, 0, -1), (0, 1, 0), (1, 0, 0)),
        ("top", (1, 0, 0), (0, 0, -1), (0, 1, 0)),
        ("bottom", (1, 0, 0), (0, 0, 1), (0, -1, 0)),
    ],
)
def test_views_follow_the_documented_convention(
    label: str, right: tuple[int, ...], up: tuple[int, ...], towards: tuple[int, ...]
) -> None:
    r, u, d = Camera.view(label, 10).basis()
    np.testing.assert_allclose(r, right, atol=1e-12)
    np.testing.assert_allclose(u, up, atol=1e-12)
    np.testing.assert_allclose(d, towards, atol=1e-12)


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_project_unproject_round_trip(projection: str) -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (50, 3))
    cam = Camera(
        96,
        64,
        azimuth=30,
        elevation=20,
        projection=projection,
        distance=3.0,  # type: ignore[arg-type]
    )
    px, depth = cam.project(pts)
    np.testing.assert_allclose(cam.unproject(px, depth), pts, atol=1e-9)


def test_orthographic_scale_and_centre() -> None:
    cam = Camera.view("front", 200, ortho_scale=2.0)
    px, _ = cam.project(np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.3]]))
    np.testing.assert_allclose(px, [[100, 100], [150, 50]])  # 100 px per unit, row 0 at top


def test_unknown_view_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown view 'side'"):
        Camera.view("side", 10)
    with pytest.raises(ValueError, match="unknown view"):
        framing_camera("side", 10)


# -- sparse structure ---------------------------------------------------------------------


def test_surface_of_a_voxel_ball_is_closed_outward_and_the_right_size() -> None:
    mesh = surface_mesh(_sphere(0.3))
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume == pytest.approx(4 / 3 * np.pi * 0.3**3, rel=0.05)  # positive: outward
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert radius.min() > 0.28 and radius.max() < 0.32
    cloud, _ = surface_cloud(_sphere(0.3), 2000, seed=0)
    assert len(cloud) == 2000 and cloud.normals is not None
    assert (np.sum(cloud.points * cloud.normals, axis=1) > 0).mean() > 0.99


def test_a_one_cell_thin_line_survives_surface_extraction() -> None:
    occ = np.zeros((32, 32, 32), bool)
    occ[16, 4:28, 16] = True
    mesh = surface_mesh(SparseStructure.from_occupancy(occ))
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.volume > 0
    extent = mesh.vertices.max(0) - mesh.vertices.min(0)
    assert extent[1] > 0.7 and extent[0] < 0.1


def test_empty_structure_has_no_surface() -> None:
    with pytest.raises(ValueError, match="empty"):
        surface_mesh(SparseStructure(np.zeros((0, 3), np.int64)))


def test_structure_npz_round_trip_and_validation() -> None:
    s = _sphere(0.2, 32)
    back = SparseStructure.from_npz(s.to_npz())
    assert back.resolution == 32 and np.array_equal(back.coords, s.coords)
    assert s.to_npz() == back.to_npz()
    with pytest.raises(ValueError, match="coords must lie in"):
        SparseStructure(np.array([[0, 0, 32]]), resolution=32)
    with pytest.raises(ValueError, match="not a sparse-structure blob"):
        SparseStructure.from_npz(b"not an npz")


def test_trellis_coords_turn_y_up() -> None:
    r = 64
    coords = np.array([[0, 1, 2, 3], [1, 5, 5, 5]])  # (batch, x, y, z), Z up; batch 1 dropped
    s = from_trellis_coords(coords, resolution=r)
    assert s.coords.tolist() == [[1, 3, r - 1 - 2]]
    # the cell centre moves exactly as the point rotation does
    zup_centre = (np.array([[1, 2, 3]]) + 0.5) / r - 0.5
    np.testing.assert_allclose(s.centers(), zup_to_yup(zup_centre))


def test_voxelize_fills_a_box() -> None:
    s = voxelize(_box((0.5, 0.25, 0.75)), 32)
    extent = (s.coords.max(0) - s.coords.min(0) + 1) / 32
    np.testing.assert_allclose(extent, [0.5, 0.25, 0.75], atol=2 / 32)
    assert len(s) >= 0.9 * 0.5 * 0.25 * 0.75 * 32**3  # filled, not a shell


# -- images -------------------------------------------------------------------------------


def test_read_png_jpeg_webp() -> None:
    img = badimages.disc(48)
    for fmt, kw in (("PNG", {}), ("JPEG", {"quality": 95}), ("WEBP", {"lossless": True})):
        data = badimages.encoded(img, fmt, **kw)
        assert sniff_format(data) == fmt.lower()
        out = read_image(data)
        assert out.shape == (48, 48, 4) and out.dtype == np.uint8


def test_exif_orientation_is_applied() -> None:
    from PIL import Image

    img = np.zeros((20, 40, 3), np.uint8)
    img[:, :20] = 255  # left half white
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", exif=exif, quality=95)
    out = read_image(buf.getvalue())
    assert out.shape[:2] == (40, 20)  # upright: portrait
    assert out[:15, :, 0].mean() > 200 and out[-15:, :, 0].mean() < 50  # white half on top


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "is empty"),
        (b"hello, I am a text file\n" * 4, "not a PNG, JPEG or WebP"),
        (badimages.huge_png_header(), "30000x30000"),
        (badimages.truncated_png(badimages.disc(128)), "truncated or corrupt PNG"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, "PNG"),
    ],
    ids=["empty", "text-as-png", "30000x30000", "truncated", "garbage-after-magic"],
)
def test_bad_images_are_refused_with_a_reason(data: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        read_image(data, name="view 1")


def test_image_byte_and_pixel_limits() -> None:
    data = badimages.png(badimages.disc(64))
    with pytest.raises(ValueError, match="MiB; the limit"):
        read_image(data, ImageLimits(max_bytes=100))
    with pytest.raises(ValueError, match="64x64"):
        read_image(data, ImageLimits(max_pixels=1000))


# -- schemas ------------------------------------------------------------------------------


def test_view_counts_and_text_length_are_checked() -> None:
    with pytest.raises(ValueError, match="1 to 8 views, got 0"):
        ImagePrompt(views=[])
    with pytest.raises(ValueError, match="1 to 8 views, got 9"):
        ImagePrompt(views=[ImageViewRef(blob=REF, view="front")] * 9)
    with pytest.raises(ValueError, match="must not be empty"):
        TextPrompt(text="   ")
    with pytest.raises(ValueError, match="at most 1000 characters, got 10000"):
        TextPrompt(text="a" * 10_000)
    with pytest.raises(ValueError, match="not both"):
        ImageViewRef(blob=REF, view="front", camera={"azimuth": 10})  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        ImageViewRef(blob=REF, view="sideways")  # type: ignore[arg-type]
    assert ImageViewRef(blob=REF).view == "unknown"
    with pytest.raises(ValueError, match="not lifted"):
        GenerateRequest(
            prompt={"kind": "point_cloud", "blob": REF, "format": "ply"},  # type: ignore[arg-type]
            lifter="visual_hull",
        )


def test_lifter_registry_and_kinds() -> None:
    assert {"visual_hull", "text_library", "trellis"} <= set(LIFTERS.names())
    assert lifter_for("image", None).name == "visual_hull"
    assert lifter_for("text", None).name == "text_library"
    from schemas.errors import InvalidRequest, UnknownPlugin

    with pytest.raises(InvalidRequest, match="not text prompts"):
        lifter_for("text", "visual_hull")
    with pytest.raises(UnknownPlugin, match="unknown lifter 'nope'"):
        lifter_for("image", "nope")


def test_camera_for_labels_and_explicit_cameras() -> None:
    cam, label, known = camera_for(ImageViewRef(blob=REF, view="top"), 30, 20)
    assert (label, known, cam.width, cam.height, cam.elevation) == ("top", True, 30, 20, 90.0)
    cam, label, known = camera_for(ImageViewRef(blob=REF), 30, 20)
    assert (label, known) == ("unknown", False)
    spec = {"azimuth": 45, "elevation": 10, "projection": "perspective", "fov_deg": 30}
    cam, label, known = camera_for(ImageViewRef(blob=REF, camera=spec), 30, 20)  # type: ignore[arg-type]
    assert (label, known, cam.projection, cam.fov_deg) == ("camera", True, "perspective", 30)


# -- visual hull --------------------------------------------------------------------------


def _views(mesh: MeshData, labels: tuple[str, ...], size: int = 160) -> list[ImageView]:
    out = []
    for label in labels:
        cam = framing_camera(label, size)
        img = render(mesh, cam, "shaded")
        out.append(ImageView(img, Camera.view(label, size, ortho_scale=None), label))
    return out


def _extent(result) -> np.ndarray:  # type: ignore[no-untyped-def]
    v = result.surface.vertices
    return v.max(0) - v.min(0)


def test_three_views_of_a_box_carve_that_box() -> None:
    box = _box((0.2, 0.6, 1.0))  # longest side 1, as the renders are framed
    result = VisualHullLifter(VisualHullConfig()).lift_images(
        _views(box, ("front", "top", "left")), 0
    )
    assert result.meta["method"] == "carve" and result.meta["views_used"] == 3
    ext = _extent(result)
    ratio = ext / ext.max()
    np.testing.assert_allclose(ratio, [0.2, 0.6, 1.0], atol=0.04)
    assert ext.max() == pytest.approx(62 / 64, abs=0.03)  # longest side spans r − 2 cells


def test_carving_removes_what_a_view_does_not_see() -> None:
    # an L of two boxes: the front view alone cannot tell it from a slab; top shows the notch
    mesh_a = _box((1.0, 0.2, 0.4), (0.0, -0.2, -0.3))
    mesh_b = _box((0.2, 0.6, 0.4), (-0.4, 0.2, -0.3))
    verts = np.vstack([mesh_a.vertices, mesh_b.vertices])
    faces = np.vstack([mesh_a.faces, mesh_b.faces + len(mesh_a.vertices)])
    ell = MeshData(verts, faces)
    result = VisualHullLifter(VisualHullConfig()).lift_images(
        _views(ell, ("front", "top", "left")), 0
    )
    s = result.structure
    occ = s.occupancy()
    r = s.resolution
    # the notch (upper right in the front view) is empty; the corner block is full
    assert not occ[int(0.8 * r), int(0.8 * r), r // 2]
    assert occ[int(0.15 * r), int(0.8 * r), r // 2]


def test_a_lone_view_is_inflated_into_a_closed_shape() -> None:
    disc = badimages.disc(96)
    view = ImageView(disc, Camera.view("front", 96, ortho_scale=None), "front")
    result = VisualHullLifter(VisualHullConfig(inflation="round")).lift_images([view], 0)
    assert result.meta["method"] == "inflate-round"
    ext = _extent(result)
    np.testing.assert_allclose(ext / ext.max(), [1.0, 1.0, 1.0], atol=0.08)  # a ball
    tm = trimesh.Trimesh(result.surface.vertices, result.surface.faces, process=False)
    assert tm.is_watertight and tm.volume > 0
    extruded = VisualHullLifter(VisualHullConfig(inflation="extrude")).lift_images([view], 0)
    # the same silhouette extruded is a cylinder: more volume than the ball
    assert len(extruded.structure) > 1.3 * len(result.structure)


def test_auto_inflation_extrudes_rectilinear_outlines_and_rounds_curved_ones() -> None:
    square = np.zeros((64, 64), bool)
    square[16:48, 10:54] = True
    assert rectilinearity(square) > 0.9
    assert rectilinearity(badimages.disc(64)[..., 3] > 0) < 0.3
    cfg = VisualHullConfig()
    rgba = np.zeros((64, 64, 4), np.uint8)
    rgba[square] = 255
    box_view = ImageView(rgba, Camera.view("front", 64, ortho_scale=None), "front")
    assert VisualHullLifter(cfg).lift_images([box_view], 0).meta["method"] == "inflate-extrude"
    disc_view = ImageView(badimages.disc(64), Camera.view("front", 64, ortho_scale=None))
    assert VisualHullLifter(cfg).lift_images([disc_view], 0).meta["method"] == "inflate-round"


def test_unknown_views_are_not_carved_with() -> None:
    box = _box((0.2, 0.6, 1.0))
    views = _views(box, ("front",))
    unknown = ImageView(views[0].rgba, views[0].camera, "unknown", known=False)
    result = VisualHullLifter(VisualHullConfig()).lift_images([unknown, unknown], 0)
    assert result.meta["method"].startswith("inflate")


def test_silhouette_from_background_colour_without_alpha() -> None:
    img = badimages.disc(64, alpha=False)
    mask = silhouette(img)
    expected = badimages.disc(64)[..., 3] > 0
    assert (mask == expected).mean() > 0.99


def test_views_that_show_nothing_or_do_not_meet_are_refused() -> None:
    blank = np.zeros((32, 32, 4), np.uint8)
    lifter = VisualHullLifter(VisualHullConfig())
    with pytest.raises(ValueError, match="shows no object"):
        lifter.lift_images([ImageView(blank, Camera.view("front", 32, ortho_scale=None))], 0)
    left_only = np.zeros((64, 64, 4), np.uint8)
    left_only[:, :10] = 255  # front: object at far left (x < −0.34 of the shared frame)
    right_only = np.zeros((64, 64, 4), np.uint8)
    right_only[:, -10:] = 255  # top: object at far right (x > 0.34)
    views = [
        ImageView(left_only, Camera.view("front", 64, ortho_scale=None), "front"),
        ImageView(right_only, Camera.view("top", 64, ortho_scale=None), "top"),
    ]
    with pytest.raises(ValueError, match="do not intersect") as same_size:
        lifter.lift_images(views, 0)
    assert "pixels" not in str(same_size.value)  # one size: no hint about sizes


def test_views_of_different_sizes_that_do_not_meet_say_why() -> None:
    """Views without explicit scales share one pixel size: drawn at different sizes, they
    read as different objects and may not meet; the refusal says why."""
    front = np.zeros((512, 512, 4), np.uint8)
    front[:, :100] = 255  # the object at the front view's far left
    top = np.zeros((64, 64, 4), np.uint8)
    top[:, -20:] = 255  # right of centre, in a view an eighth as wide at one pixel size
    views = [
        ImageView(front, Camera.view("front", 512, ortho_scale=None), "front"),
        ImageView(top, Camera.view("top", 64, ortho_scale=None), "top"),
    ]
    lifter = VisualHullLifter(VisualHullConfig())
    with pytest.raises(ValueError, match=r"the views are 64×64, 512×512 pixels: .*resize them"):
        lifter.lift_images(views, 0)


@pytest.mark.parametrize(("distance", "fov", "slack"), [(12.0, 8.0, 0.05), (2.5, 40.0, 0.16)])
def test_perspective_cameras_carve_too(distance: float, fov: float, slack: float) -> None:
    """Far and narrow, the hull is the box; near and wide, a visual hull is known to bulge
    (a box face's cone widens behind it), so the box must fit inside with some slack."""
    box = _box((0.3, 0.6, 0.9))
    views = []
    for az, el in ((0, 0), (-90, 0), (0, 90), (45, 30)):
        cam = Camera(128, 128, az, el, "perspective", fov_deg=fov, distance=distance)
        views.append(ImageView(render(box, cam, "shaded"), cam, "camera"))
    result = VisualHullLifter(VisualHullConfig()).lift_images(views, 0)
    assert result.meta["method"] == "carve"
    ratio = _extent(result) / _extent(result).max()
    want = np.array([0.3, 0.6, 0.9]) / 0.9
    assert np.all(ratio >= want - 0.05), ratio
    assert np.all(ratio <= want + slack), ratio


def test_decode_views_and_lift_from_bytes() -> None:
    box = _box((0.4, 0.8, 1.0))
    pngs = [badimages.png(v.rgba) for v in _views(box, ("front", "top"))]
    prompt = ImagePrompt(
        views=[ImageViewRef(blob=REF, view="front"), ImageViewRef(blob=REF, view="top")]
    )
    views = decode_views(prompt, pngs)
    assert [v.label for v in views] == ["front", "top"] and all(v.known for v in views)
    result = lift(prompt, None, {"resolution": 32}, 0, images=pngs)
    assert result.structure.resolution == 32 and len(result.structure) > 0
    with pytest.raises(ValueError, match="view 2"):
        decode_views(prompt, [pngs[0], b"not an image"])
    assert set(VIEWS) == {"front", "back", "left", "right", "top", "bottom"}


def _blobs_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A silhouette of a few discs and bars, a one-pixel line and a hole: edges at every
    angle, parts thinner than a cell, an object touching the image's edge."""
    yy, xx = np.mgrid[0:h, 0:w]
    mask = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (0.2 * min(h, w)) ** 2  # the middle
    for _ in range(3):
        cy, cx, rad = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(0.05, 0.3) * min(h, w)
        mask |= (yy - cy) ** 2 + (xx - cx) ** 2 < rad**2
    r0, c0 = rng.integers(0, h), rng.integers(0, w)
    mask[r0, :] = True  # a line a pixel thin, from edge to edge
    mask[: h // 3, c0 : c0 + max(1, w // 10)] = True
    cy, cx = 0.4 * h, 0.6 * w  # a hole off the middle
    mask[(yy - cy) ** 2 + (xx - cx) ** 2 < (0.06 * min(h, w)) ** 2] = False
    return mask


def _random_camera(rng: np.random.Generator, perspective: bool) -> Camera:
    h, w = int(rng.integers(24, 90)), int(rng.integers(24, 90))
    az, el = float(rng.uniform(-180, 180)), float(rng.uniform(-89, 89))
    centre = tuple(float(c) for c in rng.normal(0, 0.1, 3))
    if perspective:  # from far and narrow to inside the cube (cells behind the eye)
        return Camera(
            w, h, az, el, "perspective", fov_deg=float(rng.uniform(10, 120)),
            distance=float(rng.uniform(0.3, 6.0)), center=centre,
        )  # fmt: skip
    return Camera(w, h, az, el, ortho_scale=float(rng.uniform(0.4, 3.0)), center=centre)


@pytest.mark.parametrize("seed", range(12))
def test_the_block_carve_is_the_cell_by_cell_carve(seed: int) -> None:
    """Deciding blocks of cells whole (dropped in one view, kept in all) gives exactly the
    cells the cell-by-cell test keeps: orthographic and perspective views at random
    angles, eyes inside the cube, grids not a power of two, blocks larger than the grid."""
    from worker.pipeline.lift.visual_hull import carve

    rng = np.random.default_rng(seed)
    views = int(rng.integers(2, 5))
    cams = [_random_camera(rng, perspective=bool(seed % 2 and n % 2 == 0)) for n in range(views)]
    masks = [_blobs_mask(rng, c.height, c.width) for c in cams]
    r = int(rng.choice([16, 23, 37, 48]))
    center, side = rng.normal(0, 0.05, 3), float(rng.uniform(0.8, 2.5))
    cell_by_cell = carve(masks, cams, r, center, side, block=1)
    assert 0 < cell_by_cell.sum() < r**3  # the views cut something, and keep something
    for block in (4, 16, 64):
        np.testing.assert_array_equal(
            carve(masks, cams, r, center, side, block=block), cell_by_cell
        )


def test_the_block_carve_of_named_views_is_the_cell_by_cell_carve() -> None:
    """Axis-aligned views of a box, where cell centres fall on pixel edges' rows."""
    from worker.pipeline.lift.visual_hull import carve, distance_fields

    box = _box((0.3, 0.6, 0.9), center=(0.05, -0.1, 0.0))
    cams = [Camera.view(v, 64) for v in ("front", "left", "top")]
    masks = [render(box, c, "silhouette") for c in cams]
    fields = distance_fields(masks)  # made once, for carves of the same masks
    for r in (32, 64):
        want = carve(masks, cams, r, np.zeros(3), 1.0, block=1)
        assert want.any()
        np.testing.assert_array_equal(carve(masks, cams, r, np.zeros(3), 1.0), want)
        for block in (1, 16):
            got = carve(masks, cams, r, np.zeros(3), 1.0, block, fields=fields)
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("mode", ["round", "extrude"])
@pytest.mark.parametrize("label", sorted(VIEWS))
def test_an_inflated_view_projects_back_onto_its_silhouette(label: str, mode: str) -> None:
    """From every named view (each turns the image's axes to other world axes, some
    mirrored), the inflated cells seen through the same camera cover the silhouette, an
    L off the image's centre, and stay on it."""
    from scipy import ndimage

    from worker.pipeline.lift.visual_hull import inflate

    mask = np.zeros((60, 48), bool)
    mask[8:50, 6:20] = True  # the L's stem, left of centre
    mask[38:50, 6:40] = True  # its foot, low
    cam = Camera.view(label, 48, 60)
    r = 40
    occ, (centre, scale) = inflate(mask, cam, r, mode)
    cells = np.argwhere(occ)
    px, _ = cam.project(np.asarray(centre) + scale * ((cells + 0.5) / r - 0.5))
    col, row = np.floor(px[:, 0]).astype(int), np.floor(px[:, 1]).astype(int)
    assert ndimage.binary_dilation(mask)[row, col].all()  # on it, to a pixel
    hit = np.zeros_like(mask)
    hit[row, col] = True
    covered = ndimage.binary_dilation(hit, iterations=2) & mask
    assert covered.sum() >= 0.95 * mask.sum()


@pytest.mark.parametrize("seed", range(4))
def test_fill_holes_is_scipys(seed: int) -> None:
    """Two hollow boxes in noise (none for even seeds): one sealed but for a gap at its
    corner that meets its inside only diagonally (face-to-face paths do not pass it), one
    with a tunnel to the grid's border. The fill is scipy's."""
    from scipy import ndimage

    from worker.pipeline.lift.sparse import fill_holes

    rng = np.random.default_rng(seed)
    occ = rng.random((30, 31, 29)) < 0.15 * (seed % 2)
    occ[3:15, 3:15, 3:15] = True
    occ[5:13, 5:13, 5:13] = False
    occ[3, 3, 3] = occ[4, 4, 4] = False  # the diagonal gap
    occ[16:28, 16:28, 2:27] = True
    occ[18:26, 18:26, 4:25] = False
    occ[20, 20, 25:] = False  # the tunnel
    filled = fill_holes(occ)
    np.testing.assert_array_equal(filled, ndimage.binary_fill_holes(occ))
    plane = occ[:, :, 10]  # any rank
    np.testing.assert_array_equal(fill_holes(plane), ndimage.binary_fill_holes(plane))
    if seed % 2 == 0:
        assert filled[8, 8, 8] and filled[4, 4, 4] and not filled[3, 3, 3]
        assert not filled[22, 22, 10]


def test_a_point_projects_the_same_alone_or_in_a_batch() -> None:
    """A matrix product rounds a batch of one differently: a cell centre on a pixel's edge
    fell on either side of it, so the carve's answer for a cell depended on which cells
    were tested with it."""
    ticks = (np.arange(17) + 0.5) / 17 - 0.5
    pts = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    for az, el in ((45.0, 0.0), (45.0, 35.26), (30.0, 0.0), (135.0, 0.0)):
        for projection in ("orthographic", "perspective"):
            cam = Camera(64, 64, az, el, projection)  # type: ignore[arg-type]
            px, depth = cam.project(pts)
            for i in range(0, len(pts), 7):
                one_px, one_depth = cam.project(pts[i : i + 1])
                assert one_px[0].tolist() == px[i].tolist() and one_depth[0] == depth[i]


def _rounding_edge(case: str) -> tuple[list[np.ndarray], list[Camera], int, np.ndarray, float]:
    """(masks, cameras, r, centre, side) of a carve that floating point decides."""
    if case == "lone cell on an image edge":
        lone = np.zeros((16, 16), bool)
        lone[3, 12] = True  # keeps one column of cells
        edge = (460.54833995938884, 0.0, -444.5483399593921)
        cams = [
            Camera(16, 16, 0.0, 0.0, ortho_scale=32.0, center=(-0.5, -0.5, 0.0)),
            Camera(64, 64, 45.0, 0.0, ortho_scale=1280.0, center=edge),
        ]
        return [lone, np.ones((64, 64), bool)], cams, 17, np.zeros(3), 17.0
    if case == "nearer the eye than the clamp":
        dot = np.zeros((64, 64), bool)
        dot[54, 62] = True
        eye = (-0.4682943377600839, 1.8531341380829762, -0.5887225827954191)
        az, el = 38.500193750643604, -67.90585454540974
        near = Camera(64, 64, az, el, "perspective", fov_deg=150.0, center=eye)
        centre = np.array([-8.016355968205764e-13, 1.7596552383867559e-12, -3.2796496860070653e-12])
        return [dot], [near], 16, centre, 3.951717352446625e-12
    wide = Camera(2048, 2048, 0.0, 0.0, "perspective", center=(0.0, 0.0, -2.0))  # eye at 0
    beyond = np.array([0.0, 0.0, np.nextafter(-4687.5, -np.inf)])  # nearest cells 1 ulp away
    return [np.ones((2048, 2048), bool)], [wide], 16, beyond, 1.0e4


@pytest.mark.parametrize(
    "case", ["lone cell on an image edge", "nearer the eye than the clamp", "pixels past 2^63"]
)
def test_the_block_carve_holds_at_rounding_edges(case: str) -> None:
    """Where floating point, not geometry, decides: a lone cell on an oblique view's image
    edge; a block nearer a perspective eye than the depth the projection clamps to; and a
    block whose corners project to pixels past 2⁶³ (an int64 cast made them negative, and
    the block, though mostly in the image, was dropped)."""
    from worker.pipeline.lift.visual_hull import carve

    masks, cameras, r, center, side = _rounding_edge(case)
    want = carve(masks, cameras, r, center, side, block=1)
    assert want.any()
    np.testing.assert_array_equal(carve(masks, cameras, r, center, side), want)


@pytest.mark.parametrize("block", [0, -16, 2.5, True])
def test_a_carve_block_is_a_whole_number(block: object) -> None:
    from worker.pipeline.lift.visual_hull import carve

    with pytest.raises(ValueError, match="block must be an integer"):
        carve([np.ones((8, 8), bool)], [Camera(8, 8)], 16, np.zeros(3), 1.0, block=block)  # type: ignore[arg-type]
