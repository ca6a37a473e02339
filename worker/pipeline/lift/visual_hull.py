"""The CPU image lifter: silhouettes carved through a voxel grid (a visual hull).

1. **Silhouettes.** From the alpha channel where the image has one (alpha ≥ the
   threshold); otherwise the background is the median colour of the image border and a
   pixel is the object when its colour is farther from it than the tolerance. Specks
   (components under 0.05 % of the image) are dropped.
2. **Cameras.** Named views and explicit cameras are *known*. Orthographic views without
   a scale share one: the pixel size of the first view that states an ``ortho_scale``, else
   an arbitrary common unit (the result is normalized anyway), and they share the image
   centre as the world origin's image (see :mod:`worker.pipeline.cameras`).
3. **Carving** (two or more known views that do not all look along one axis): each cell of
   a grid over the visible region stays when its centre projects within half a cell's
   footprint of the silhouette in every view (conservative, so legs a cell thin survive).
   The carve runs twice: once over the whole visible region to find the object's box,
   then at full resolution over the cube around that box. Cells are decided a block at a
   time where bounds on the block's projection settle them all (the same cells as one by
   one; at 256³, about a tenth of the time: ``benchmarks/carve.py``).
4. **Inflation** (a single view, views all along one axis, or a view of unknown camera,
   taken as a front view): the silhouette gets depth from its distance field. With
   ``round`` each pixel at distance D from the outline (R the largest D within about R of
   it) spans ±√(D(2R − D)) in depth — a disc becomes a ball, a bar a rod; with ``extrude``
   every pixel spans the same depth, the silhouette's smaller side. ``auto`` (the default)
   extrudes when most of the outline runs along the image axes (chairs, tables, trucks,
   boxes: made things, whose depth profile is a prism) and rounds otherwise (animals,
   figures, vessels).

The structure is returned in the normalized grid: the object's box centred, its longest
side spanning the grid minus one cell each side. Everything is numpy + scipy.ndimage.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.cameras import Camera
from worker.pipeline.lift import ImageView, LiftResult, VisualHullConfig
from worker.pipeline.lift.sparse import SparseStructure, surface_mesh
from worker.pipeline.types import FloatArray

Mask = NDArray[np.bool_]

#: silhouettes are carved at most this many pixels a side (finer adds time, not accuracy,
#: at a 64³ grid)
WORK_SIDE = 256


def object_pixels(
    rgba: NDArray[np.uint8], alpha_threshold: int = 128, background_tolerance: float = 0.08
) -> Mask:
    """rgba : (h,w,4) uint8 -> (h,w) bool, True where a pixel is the object: by alpha
    (at least ``alpha_threshold``) when the image has transparency, else by colour (farther
    than ``background_tolerance``, 0..1, from the border's median colour)."""
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"rgba must be (h,w,4), got {rgba.shape}")
    alpha = rgba[..., 3]
    if alpha.min() < 255:
        return np.asarray(alpha >= alpha_threshold)
    rgb = rgba[..., :3].astype(np.float64) / 255.0
    distance = np.linalg.norm(rgb - _border_colour(rgba) / 255.0, axis=-1) / math.sqrt(3)
    return np.asarray(distance > background_tolerance)


def _border_colour(rgba: NDArray[np.uint8]) -> FloatArray:
    """The median colour (3,) of the image's border pixels, 0..255."""
    rgb = rgba[..., :3]
    border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]]).astype(np.float64)
    out: FloatArray = np.median(border, axis=0)
    return out


#: rows of an image looked at in one step when searching it for an object pixel
_ROWS_PER_STEP = 64


def empty_view_problem(rgba: NDArray[np.uint8], config: VisualHullConfig) -> str | None:
    """Why a view shows no object to carve with ``config``, or None: no pixel of it is
    the object (:func:`object_pixels`). numpy only, and cheap: the client checks views
    with it at submit. It stops at the first object pixel, and compares colours as
    integers a few rows at a time (a 4096² image is not copied as floats)."""
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"rgba must be (h,w,4), got {rgba.shape}")
    alpha = rgba[..., 3]
    if alpha.min() < 255:
        if bool((alpha >= config.alpha_threshold).any()):
            return None
        return f"every pixel is more transparent than alpha_threshold={config.alpha_threshold}"
    background = _border_colour(rgba)
    # distance > tolerance  <=>  squared distance (0..255 units) > (tolerance·255·√3)²
    limit = (config.background_tolerance * 255.0 * math.sqrt(3)) ** 2
    for top in range(0, rgba.shape[0], _ROWS_PER_STEP):
        rows = rgba[top : top + _ROWS_PER_STEP, :, :3].astype(np.float32) - background
        if bool((np.einsum("hwc,hwc->hw", rows, rows) > limit).any()):
            return None
    return (
        "no pixel differs from the border colour by more than "
        f"background_tolerance={config.background_tolerance:g} (a blank image?)"
    )


def silhouette(
    rgba: NDArray[np.uint8], alpha_threshold: int = 128, background_tolerance: float = 0.08
) -> Mask:
    """rgba : (h,w,4) uint8 -> (h,w) bool, True on the object: :func:`object_pixels`,
    less specks (components under 0.05% of the image) when there are several."""
    from scipy import ndimage

    mask = object_pixels(rgba, alpha_threshold, background_tolerance)
    labels, n = ndimage.label(mask)
    if n > 1:
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        keep = sizes >= max(1, int(0.0005 * mask.size))
        keep[0] = False
        mask = keep[labels]
    return np.asarray(mask, dtype=bool)


def _shrink(mask: Mask, camera: Camera) -> tuple[Mask, Camera]:
    """The mask at most WORK_SIDE pixels a side (area-averaged), with its camera."""
    h, w = mask.shape
    factor = max(h, w) / WORK_SIDE
    if factor <= 1.0:
        return mask, camera
    from PIL import Image

    nw, nh = max(1, round(w / factor)), max(1, round(h / factor))
    img = Image.fromarray(mask.astype(np.uint8) * 255, "L").resize((nw, nh), Image.Resampling.BOX)
    return np.asarray(img) >= 128, camera.with_size(nw, nh)


def shared_scale(cameras: list[Camera]) -> list[Camera]:
    """Give orthographic cameras without a scale the prompt's common pixel size."""
    pixel: float | None = None
    for cam in cameras:
        if cam.projection == "orthographic" and cam.ortho_scale is not None:
            pixel = cam.ortho_scale / cam.height
            break
    if pixel is None:
        pixel = 1.0 / max(c.height for c in cameras)
    return [
        replace(c, ortho_scale=pixel * c.height)
        if c.projection == "orthographic" and c.ortho_scale is None
        else c
        for c in cameras
    ]


def _outside_distance(mask: Mask) -> FloatArray:
    """(h,w) distance in pixels from each pixel to the silhouette (0 inside)."""
    from scipy import ndimage

    if not mask.any():
        raise ValueError("a view shows no object (its silhouette is empty)")
    out: FloatArray = ndimage.distance_transform_edt(~mask)
    return out


def _inside_distance(mask: Mask) -> FloatArray:
    """(h,w) distance in pixels from each silhouette pixel to the nearest pixel off it (0
    off it). Only pixels of the image count as off it (a mask with none is measured to one
    scipy places beyond the image): a caller checks the image's edge itself."""
    from scipy import ndimage

    out: FloatArray = ndimage.distance_transform_edt(mask)
    return out


def distance_fields(masks: list[Mask]) -> list[tuple[FloatArray, FloatArray]]:
    """Each mask's (distance to it, distance off it) (:func:`_outside_distance`,
    :func:`_inside_distance`): what :func:`carve` reads of the masks, made once for masks
    carved more than once."""
    return [(_outside_distance(m), _inside_distance(m)) for m in masks]


#: :func:`carve` decides cells a block of at most this many a side at a time
CARVE_BLOCK = 16
#: slack (pixels) for rounding where a block's bound meets a pixel's edge or a threshold
_SLACK = 1e-6
#: :meth:`Camera.project` divides by at least this depth: nearer, it is no perspective map
_NEAR = 1e-12


def carve(
    masks: list[Mask],
    cameras: list[Camera],
    resolution: int,
    center: FloatArray,
    side: float,
    block: int = CARVE_BLOCK,
    *,
    fields: list[tuple[FloatArray, FloatArray]] | None = None,
) -> NDArray[np.bool_]:
    """Cells of the cube (centre ``center``, edge ``side``) inside every silhouette.

    masks : k × (h,w) bool; cameras : k cameras of those sizes; ``fields``: the masks'
    :func:`distance_fields`, when the caller has them already. Returns (r,r,r) bool,
    index (i,j,k) along world (x,y,z). A cell stays when, in every view, its centre
    projects into the image (and, perspective, in front of the eye: an orthographic
    camera has no near plane, as :mod:`worker.pipeline.render` draws it) onto a pixel
    within ``reach`` of the silhouette: half the cell's diagonal in that view's pixels,
    plus half a pixel.

    The cells are decided a block at a time (``block`` a side, halved down to single
    cells), and the answer is exactly the cell-by-cell one: a block is dropped whole when
    in one view every cell centre in it lands off the image or beyond its reach of the
    silhouette, kept whole when in every view every centre lands on the silhouette, and
    split otherwise. The bounds: with every centre in front of the eye, the block's
    centres project inside the box of its corners' projections; the distance to the
    silhouette (or off it) changes by at most the distance between pixels; the reach
    is largest at the block's nearest depth. (Rounding is met by a slack of a millionth
    of a pixel, and by a projection whose answer for a point does not depend on the
    points projected with it.) ``block=1`` tests every cell.
    """
    if isinstance(block, bool) or not isinstance(block, int) or block < 1:
        raise ValueError(f"block must be an integer ≥ 1, not {block!r}")
    r = resolution
    ticks = (np.arange(r) + 0.5) / r - 0.5
    center = np.asarray(center, dtype=np.float64)
    half_diag = 0.5 * math.sqrt(3) * side / r
    size = 1 << (min(block, r).bit_length() - 1)  # a power of two ≤ block
    if size == 1:  # every cell, as a grid: only the distance to each mask is read
        outside = [f[0] for f in fields] if fields else [_outside_distance(m) for m in masks]
        gx, gy, gz = np.meshgrid(ticks, ticks, ticks, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1) * side + center
        return _cells_kept(cameras, outside, pts, half_diag).reshape(r, r, r)
    fields = distance_fields(masks) if fields is None else fields
    outside = [f[0] for f in fields]
    views = [(cam, off, on) for cam, (off, on) in zip(cameras, fields, strict=True)]
    occ = np.zeros((r, r, r), dtype=bool)
    axis = np.arange(0, r, size)
    lo = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    while size > 1 and len(lo):
        hi = np.minimum(lo + size, r) - 1  # the block's last cell per axis (clipped at r)
        keep_all = np.zeros(len(lo), dtype=bool)
        live = np.arange(len(lo))  # the blocks no view has dropped yet
        if size > 2:  # a block of 2³ has as many corners as cells: test the cells
            keep_all[:] = True
            for cam, off_mask, on_mask in views:
                k, d = _block_verdicts(
                    cam, off_mask, on_mask, ticks, lo[live], hi[live], side, center, half_diag
                )
                keep_all[live] &= k
                live = live[~d]
        whole = live[keep_all[live]]
        for a, b in zip(lo[whole], hi[whole], strict=True):
            occ[a[0] : b[0] + 1, a[1] : b[1] + 1, a[2] : b[2] + 1] = True
        split = lo[live[~keep_all[live]]]
        size //= 2
        offsets = np.array([(i, j, k) for i in (0, size) for j in (0, size) for k in (0, size)])
        lo = (split[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
        lo = lo[(lo < r).all(axis=1)]
    if len(lo):  # single cells: the test itself
        keep = _cells_kept(cameras, outside, ticks[lo] * side + center, half_diag)
        occ[tuple(lo[keep].T)] = True
    return occ


def _cells_kept(
    cameras: list[Camera], outside: list[FloatArray], pts: FloatArray, half_diag: float
) -> NDArray[np.bool_]:
    """The cell test of :func:`carve`: cell centres (n,3) -> (n,) bool, True where every
    view puts the centre in its image (perspective: in front of the eye) within reach of
    its silhouette (``outside``: each view's distance to it)."""
    keep = np.ones(len(pts), dtype=bool)
    for cam, dist in zip(cameras, outside, strict=True):
        idx = np.flatnonzero(keep)
        px, depth = cam.project(pts[idx])
        px = np.clip(px, -2.0, [cam.width + 2.0, cam.height + 2.0])  # off the image either way
        col, row = np.floor(px[:, 0]).astype(np.int64), np.floor(px[:, 1]).astype(np.int64)
        inside = (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
        if cam.projection == "perspective":
            inside &= depth > 0
        reach = half_diag / np.maximum(cam.pixel_footprint(depth), 1e-12) + 0.5
        ok = np.zeros(len(idx), dtype=bool)
        ok[inside] = dist[row[inside], col[inside]] <= reach[inside]
        keep[idx[~ok]] = False
    return keep


def _block_verdicts(
    cam: Camera,
    outside: FloatArray,
    inside: FloatArray,
    ticks: FloatArray,
    lo: NDArray[np.int64],
    hi: NDArray[np.int64],
    side: float,
    center: FloatArray,
    half_diag: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """For blocks of cells ``lo``..``hi`` (n,3) index, inclusive, in one view: (every cell
    passes, every cell fails), each (n,) bool; both False where the bounds cannot tell."""
    n = len(lo)
    corners = np.stack(
        [np.where(np.array(c, dtype=bool), hi, lo) for c in np.ndindex(2, 2, 2)], axis=1
    )  # (n,8,3)
    px, depth = cam.project((ticks[corners] * side + center).reshape(-1, 3))
    px, depth = px.reshape(n, 8, 2), depth.reshape(n, 8)
    nearest = depth.min(axis=1)
    # depth is linear, so the corners bound it; in front of the eye (beyond the depth
    # project clamps to), a convex set projects into the hull of its corners' projections
    # (orthographic: always)
    front = nearest > _NEAR if cam.projection == "perspective" else np.ones(n, dtype=bool)
    size = np.array([cam.width, cam.height])
    # pixels far off the image, clipped first: the box is the same where it meets the
    # image, and an int64 cast of 1e19 is no pixel
    px = np.clip(px, -2.0, size + 2.0)
    first = np.floor(px.min(axis=1) - _SLACK).astype(np.int64)  # (n,2) col,row
    last = np.floor(px.max(axis=1) + _SLACK).astype(np.int64)
    in_image = (first >= 0).all(axis=1) & (last < size).all(axis=1)
    a, b = np.maximum(first, 0), np.minimum(last, size - 1)  # the part in the image
    seen = (a <= b).all(axis=1)
    mid = (a + b) // 2  # in the box where it is seen (elsewhere only clipped to index)
    radius = np.sqrt((np.maximum(mid - a, b - mid) ** 2).sum(axis=1))
    col, row = np.clip(mid[:, 0], 0, cam.width - 1), np.clip(mid[:, 1], 0, cam.height - 1)
    footprint = np.maximum(cam.pixel_footprint(np.where(front, nearest, 1.0)), 1e-12)
    reach = half_diag / footprint + 0.5
    off = outside[row, col] - radius > reach + _SLACK
    on = inside[row, col] - radius > _SLACK
    return front & in_image & on, front & (~seen | off)


def _visible_half_extent(cam: Camera) -> float:
    """Half the edge of a cube around the camera's centre that its image covers."""
    aspect = max(cam.width / cam.height, 1.0)
    if cam.projection == "orthographic":
        assert cam.ortho_scale is not None
        return 0.5 * cam.ortho_scale * aspect
    return cam.distance * math.tan(math.radians(cam.fov_deg) / 2) * aspect


def _box_of(occ: NDArray[np.bool_], center: FloatArray, side: float) -> tuple[FloatArray, float]:
    """World box (centre, longest edge) of the occupied cells of a carve."""
    r = occ.shape[0]
    idx = np.argwhere(occ)
    if not len(idx):
        raise ValueError("the views' silhouettes do not intersect: nothing is left after carving")
    lo = (idx.min(axis=0) / r - 0.5) * side + center
    hi = ((idx.max(axis=0) + 1) / r - 0.5) * side + center
    return (lo + hi) / 2, float((hi - lo).max())


def _parallel(cameras: list[Camera]) -> bool:
    dirs = np.array([c.basis()[2] for c in cameras])
    return bool(np.all(np.abs(dirs @ dirs.T) > 0.99))


def rectilinearity(mask: Mask) -> float:
    """Share of the outline (weighted by edge strength) within 8° of the image axes."""
    from scipy import ndimage

    blurred = ndimage.gaussian_filter(mask.astype(np.float64), 1.0)
    gx, gy = ndimage.sobel(blurred, 1), ndimage.sobel(blurred, 0)
    mag = np.hypot(gx, gy)
    if mag.max() <= 0:
        return 0.0
    edge = mag > 0.1 * mag.max()
    theta = np.arctan2(gy[edge], gx[edge])
    aligned = np.minimum(np.abs(np.sin(theta)), np.abs(np.cos(theta))) < math.sin(math.radians(8))
    w = mag[edge]
    return float((w * aligned).sum() / w.sum())


def inflate(
    mask: Mask, camera: Camera, resolution: int, mode: str = "round"
) -> tuple[NDArray[np.bool_], tuple[tuple[float, float, float], float]]:
    """One view's silhouette given depth -> ((r,r,r) bool in the normalized grid, its
    placement (centre, scale) in the camera's world).

    The view is taken as orthographic; the grid is laid out so the silhouette's box (and
    the depth the inflation gives it) fills it, longest side spanning ``r − 2`` cells,
    centred on the camera's axis plane through the view's centre.
    """
    from scipy import ndimage

    rows, cols = np.nonzero(mask)
    if not len(rows):
        raise ValueError("the view shows no object (its silhouette is empty)")
    crop = mask[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    inner: FloatArray = ndimage.distance_transform_edt(np.pad(crop, 1))[1:-1, 1:-1]
    h_px, w_px = crop.shape
    if mode == "extrude":
        half = np.where(crop, 0.5 * min(h_px, w_px), 0.0)
    elif mode == "round":
        big = float(inner.max())
        size = int(2 * math.ceil(big) + 1)
        local_r = ndimage.maximum_filter(inner, size=min(size, 2 * max(h_px, w_px) + 1))
        local_r = np.maximum(local_r, inner)
        half = np.sqrt(np.clip(inner * (2 * local_r - inner), 0.0, None))
    else:
        raise ValueError(f"unknown inflation {mode!r}; known: round, extrude")
    depth_px = 2 * float(half.max())
    longest = max(h_px, w_px, depth_px)
    r = resolution
    cells = r - 2
    px_per_cell = longest / cells
    # world frame of the view: image right, image up, towards the camera (cell units)
    ticks = (np.arange(r) + 0.5) - r / 2  # cell centres, in cells, centred
    # a cell (a, b, c) along (right, up, towards) of the view: its pixel is (a, b)'s, its
    # depth c; so the grid is the (r,r) image of depths, swept along c
    a, b = np.meshgrid(ticks, ticks, indexing="ij")
    col = np.floor(a * px_per_cell + w_px / 2).astype(np.int64)
    row = np.floor(h_px / 2 - b * px_per_cell).astype(np.int64)
    valid = (col >= 0) & (col < w_px) & (row >= 0) & (row < h_px)
    depth_here = np.zeros(a.shape)
    depth_here[valid] = half[row[valid], col[valid]]
    seen = valid & (depth_here > 0)
    # (right, up, towards) axes of the view -> world (x, y, z): a signed permutation
    right, up, d = camera.basis()
    basis = np.round(np.stack([right, up, d])).astype(np.int64)  # rows: view axes in world
    if not ((np.abs(basis).sum(axis=1) == 1).all() and (np.abs(basis).sum(axis=0) == 1).all()):
        raise ValueError("inflation needs a view along a world axis")
    world = np.abs(basis).argmax(axis=1)  # view axis v is world axis world[v]
    sign = basis[np.arange(3), world]
    # the image's two axes turned to their world axes, then the depth swept along the third
    flip = tuple(v for v in (0, 1) if sign[v] < 0)
    seen, depth_here = (np.flip(x, axis=flip) if flip else x for x in (seen, depth_here))
    if world[0] > world[1]:  # contiguous again, so the grid swept from them is too
        seen, depth_here = np.ascontiguousarray(seen.T), np.ascontiguousarray(depth_here.T)
    along = np.abs(ticks * px_per_cell)[:: int(sign[2])]
    shape = [1, 1, 1]
    shape[world[2]] = r
    out = np.expand_dims(seen, int(world[2])) & (
        along.reshape(shape) <= np.expand_dims(depth_here, int(world[2]))
    )
    # the grid's centre sits on the crop's centre pixel, in the plane through camera.center
    centre_px = np.array([[cols.min() + w_px / 2, rows.min() + h_px / 2]])
    centre = camera.unproject(centre_px, np.array([camera.distance]))[0]
    scale = float(r * px_per_cell * camera.pixel_footprint(camera.distance))
    return out, (tuple(float(c) for c in centre), scale)  # type: ignore[return-value]


def _size_hint(views: list[ImageView]) -> str:
    """Why carving may have failed when named views differ in size: they share one pixel
    scale (a pixel is as wide in each), so the same object drawn at 512 and at 256 pixels
    reads as two sizes."""
    shared = [v for v in views if v.camera.projection == "orthographic"]
    shared = [v for v in shared if v.camera.ortho_scale is None]
    if len({v.camera.height for v in shared}) < 2:  # the shared pixel size is by height
        return ""
    sizes = sorted({(v.camera.width, v.camera.height) for v in shared})
    listed = ", ".join(f"{w}×{h}" for w, h in sizes)
    return (
        f" (the views are {listed} pixels: views without an explicit scale share one pixel "
        "size, so resize them to one size, or give each camera its ortho_scale)"
    )


class VisualHullLifter:
    """The ``visual_hull`` lifter (see the module docstring)."""

    def __init__(self, config: VisualHullConfig) -> None:
        self.config = config

    def lift_text(self, text: str, seed: int) -> LiftResult:
        raise ValueError("visual_hull lifts image prompts only; use text_library for text")

    def lift_images(self, views: list[ImageView], seed: int) -> LiftResult:
        cfg = self.config
        if not views:
            raise ValueError("an image prompt needs at least one view")
        masks, cams = [], []
        for n, view in enumerate(views):
            mask = silhouette(view.rgba, cfg.alpha_threshold, cfg.background_tolerance)
            if not mask.any():
                raise ValueError(f"view {n + 1} ({view.label}) shows no object")
            masks.append(mask)
            cams.append(view.camera)
        cams = shared_scale(cams)
        shrunk = [_shrink(m, c) for m, c in zip(masks, cams, strict=True)]
        known = [i for i, v in enumerate(views) if v.known]
        carve_views = known if len(known) >= 2 and not _parallel([cams[i] for i in known]) else []
        r = cfg.resolution
        if carve_views:
            ms = [shrunk[i][0] for i in carve_views]
            cs = [shrunk[i][1] for i in carve_views]
            half = max(_visible_half_extent(c) for c in cs)
            origin = np.mean([np.asarray(c.center, dtype=np.float64) for c in cs], axis=0)
            fields = distance_fields(ms)  # both carves read them
            coarse = carve(ms, cs, r, origin, 2 * half, fields=fields)
            if not coarse.any():
                raise ValueError(
                    "the views' silhouettes do not intersect: nothing is left after carving"
                    + _size_hint([views[i] for i in carve_views])
                )
            center, longest = _box_of(coarse, origin, 2 * half)
            side = longest * r / (r - 2)  # one free cell each side
            occ = carve(ms, cs, r, center, side, fields=fields)
            method = "carve"
            placement = (tuple(float(c) for c in center), side)
        else:
            pick = known[0] if known else 0
            mask, cam = shrunk[pick]
            mode = cfg.inflation
            if mode == "auto":
                mode = "extrude" if rectilinearity(mask) >= cfg.rectilinear else "round"
            occ, placement = inflate(
                mask, cam if views[pick].known else Camera.view("front", 1), r, mode
            )
            method = f"inflate-{mode}"
            carve_views = [pick]
        if not occ.any():
            raise ValueError(
                "the views' silhouettes do not intersect: nothing is left after carving"
                + _size_hint([views[i] for i in carve_views])
            )
        structure = SparseStructure.from_occupancy(occ)
        used = [views[i] for i in carve_views]
        # a frame is absolute when every view used knows its scale (not a shared guess)
        absolute = all(
            v.known and (v.camera.projection == "perspective" or v.camera.ortho_scale is not None)
            for v in used
        )
        return LiftResult(
            structure=structure,
            surface=surface_mesh(structure),
            meta={"method": method, "views_used": len(carve_views), "voxels": len(structure)},
            to_world=placement if absolute else None,  # type: ignore[arg-type]
        )
