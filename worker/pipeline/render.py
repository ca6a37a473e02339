"""A small z-buffer software renderer: meshes to silhouettes, depth maps and grey shading.

Pure numpy. Triangles are projected with :meth:`Camera.project` (so every render follows
the view convention of :mod:`worker.pipeline.cameras`), expanded to the pixels of their
bounding boxes in bounded chunks, tested at pixel centres (integer + 0.5) with
barycentric coordinates, and the nearest depth wins. Triangles are double-sided.

Perspective renders interpolate ``1/depth`` linearly in the image (perspective-correct)
and clip triangles against a near plane just in front of the eye. Orthographic renders
draw everything along the view axis, including what lies behind the camera's ``eye``
(depth ≤ 0 there): an orthographic camera has no near plane.

Images: silhouette (h,w) bool; depth (h,w) float32, camera-space depth of the nearest
surface (distance from the eye along the view direction), ``inf`` on the background;
shaded (h,w,4) uint8 RGBA, Lambertian grey under a headlight, alpha 255 on the object and
transparent black (0, 0, 0, 0) elsewhere.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.cameras import Camera, Projection, framing_camera
from worker.pipeline.metrics import normalize_pair
from worker.pipeline.types import FloatArray, IntArray, MeshData

__all__ = ["RenderMode", "normalize_mesh", "render", "render_views", "to_png"]

RenderMode = Literal["silhouette", "depth", "shaded"]
MODES: tuple[str, ...] = ("silhouette", "depth", "shaded")

#: candidate pixels processed at once (bounds memory: some 20 arrays of this length, ~40 MB)
CHUNK_PIXELS = 1 << 18
#: shading: ambient share of the grey; the rest is |n·l|
AMBIENT = 0.15
#: shading: grey of a surface facing the light (below white, so it stands out on white)
ALBEDO = 0.8
#: perspective near plane, as a fraction of the camera's distance to its centre
NEAR_FRACTION = 1e-3
#: barycentric slack at pixel centres, so shared edges leave no cracks
_EPS = 1e-9


def normalize_mesh(mesh: MeshData) -> MeshData:
    """Move ``mesh`` so its bounding-box centre is the origin and its longest side is 1.

    The frame the evaluation renders in. Raises ValueError for a mesh without vertices or
    with a zero-size box.
    """
    if len(mesh.vertices) == 0:
        raise ValueError("mesh has no vertices to normalize")
    return normalize_pair(mesh, mesh)[1]


def render(mesh: MeshData, camera: Camera, mode: RenderMode = "shaded") -> np.ndarray:
    """Render ``mesh`` (vertices (v,3), faces (f,3)) seen by ``camera``.

    Returns, for an image of ``camera.height`` × ``camera.width`` (h,w):

    - ``"silhouette"``: (h,w) bool, True where a triangle covers the pixel centre;
    - ``"depth"``: (h,w) float32, camera-space depth of the nearest surface, ``np.inf``
      on the background;
    - ``"shaded"``: (h,w,4) uint8 RGBA, grey ``255·ALBEDO·(AMBIENT + (1−AMBIENT)·|n·l|)`` from
      face normals under a headlight (``l`` towards the eye), alpha 255 on the object,
      (0, 0, 0, 0) elsewhere.

    A mesh without faces renders as all background.
    """
    if mode not in MODES:
        raise ValueError(f"unknown render mode {mode!r}; known modes: {', '.join(MODES)}")
    vertices, faces = mesh.vertices, mesh.faces
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"faces index vertices out of range [0, {len(vertices)})")
    h, w = camera.height, camera.width
    tris = vertices[faces]  # (f,3,3) world corners
    face_id = np.arange(len(faces), dtype=np.int64)
    if camera.projection == "perspective":
        tris, face_id = _clip_near(tris, face_id, camera)
    zbuf, fbuf = _rasterize(tris, face_id, camera)

    if mode == "silhouette":
        return (fbuf >= 0).reshape(h, w)
    if mode == "depth":
        return zbuf.reshape(h, w).astype(np.float32)
    return _shade(vertices, faces, camera, zbuf, fbuf)


def render_views(
    mesh: MeshData,
    labels: Sequence[str | tuple[float, float]] = ("front", "top", "left"),
    size: int = 256,
    projection: Projection = "orthographic",
    mode: RenderMode = "shaded",
) -> dict[str, tuple[np.ndarray, Camera]]:
    """Render the normalized ``mesh`` from each view: label -> (image, camera).

    A label is a view name (front, back, left, right, top, bottom) or an (azimuth,
    elevation) pair in degrees, keyed as ``"az{A}_el{E}"``. The mesh is normalized first
    (:func:`normalize_mesh`) and framed by :func:`framing_camera`, so all orthographic
    views along an axis share one scale and centre: a pixel is the same world size in
    every view and the origin projects to the image centre (oblique views span √2 more).
    """
    normalized = normalize_mesh(mesh)
    out: dict[str, tuple[np.ndarray, Camera]] = {}
    for label in labels:
        camera = framing_camera(label, size, projection=projection)
        key = label if isinstance(label, str) else f"az{label[0]:g}_el{label[1]:g}"
        out[key] = (render(normalized, camera, mode), camera)
    return out


def to_png(image: np.ndarray) -> bytes:
    """Encode a render as PNG bytes.

    (h,w) bool -> 8-bit grey 0/255; (h,w) float depth -> 16-bit grey, nearest surface
    65535, farthest 1, background (non-finite) 0; (h,w) uint8 -> grey; (h,w,3) uint8 ->
    RGB; (h,w,4) uint8 -> RGBA.
    """
    from PIL import Image

    image = np.asarray(image)
    if image.ndim == 2 and image.dtype == np.bool_:
        pil = Image.fromarray(np.where(image, 255, 0).astype(np.uint8), mode="L")
    elif image.ndim == 2 and np.issubdtype(image.dtype, np.floating):
        pil = Image.fromarray(_depth_to_uint16(image))
    elif image.dtype == np.uint8 and (image.ndim == 2 or image.shape[2:] in ((3,), (4,))):
        pil = Image.fromarray(image)
    else:
        raise ValueError(
            "image must be (h,w) bool, (h,w) float or (h,w)/(h,w,3)/(h,w,4) uint8, "
            f"got {image.shape} {image.dtype}"
        )
    buf = io.BytesIO()
    pil.save(buf, format="PNG")
    return buf.getvalue()


# --------------------------------------------------------------------------- internals


def _depth_to_uint16(depth: np.ndarray) -> NDArray[np.uint16]:
    """(h,w) float depth -> (h,w) uint16: near 65535 … far 1, background 0."""
    finite = np.isfinite(depth)
    out = np.zeros(depth.shape, dtype=np.uint16)
    if finite.any():
        d = depth[finite].astype(np.float64)
        lo, hi = float(d.min()), float(d.max())
        scaled = (hi - d) / (hi - lo) if hi > lo else np.ones_like(d)
        out[finite] = np.round(1 + scaled * 65534).astype(np.uint16)
    return out


def _clip_near(tris: FloatArray, face_id: IntArray, camera: Camera) -> tuple[FloatArray, IntArray]:
    """Clip world triangles (t,3,3) against the near plane; returns the pieces in front.

    A triangle with one corner behind becomes two, with two corners behind one smaller
    one; one wholly behind is dropped. ``face_id`` (t,) follows the pieces.
    """
    near = NEAR_FRACTION * camera.distance
    _, _, d = camera.basis()
    z = (tris - camera.eye) @ (-d)  # (t,3) depth of each corner
    behind = z < near
    n_behind = behind.sum(axis=1)
    keep = [tris[n_behind == 0]]
    ids = [face_id[n_behind == 0]]

    for count in (1, 2):
        sel = np.flatnonzero(n_behind == count)
        if len(sel) == 0:
            continue
        # roll corners so that the odd one out (behind for 1, in front for 2) is corner 0
        odd = behind[sel] if count == 1 else ~behind[sel]
        first = np.argmax(odd, axis=1)
        order = (first[:, None] + np.arange(3)) % 3
        t = np.take_along_axis(tris[sel], order[:, :, None], axis=1)
        zt = np.take_along_axis(z[sel], order, axis=1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        ab = a + ((near - zt[:, 0]) / (zt[:, 1] - zt[:, 0]))[:, None] * (b - a)
        ac = a + ((near - zt[:, 0]) / (zt[:, 2] - zt[:, 0]))[:, None] * (c - a)
        if count == 1:  # a behind: the quad ab, b, c, ac in front
            keep += [np.stack([ab, b, c], axis=1), np.stack([ab, c, ac], axis=1)]
            ids += [face_id[sel], face_id[sel]]
        else:  # only a in front
            keep.append(np.stack([a, ab, ac], axis=1))
            ids.append(face_id[sel])
    return np.concatenate(keep), np.concatenate(ids)


def _rasterize(tris: FloatArray, face_id: IntArray, camera: Camera) -> tuple[FloatArray, IntArray]:
    """Z-buffer world triangles (t,3,3): (zbuf (h·w,) float64 inf-filled, fbuf (h·w,) face
    id or −1), both row-major."""
    h, w = camera.height, camera.width
    zbuf = np.full(h * w, np.inf)
    fbuf = np.full(h * w, -1, dtype=np.int64)
    if len(tris) == 0:
        return zbuf, fbuf
    pix, z = camera.project(tris.reshape(-1, 3))
    x = pix[:, 0].reshape(-1, 3)
    y = pix[:, 1].reshape(-1, 3)
    z = z.reshape(-1, 3)
    perspective = camera.projection == "perspective"

    # barycentrics b1, b2 as affine functions of the pixel position
    e1x, e1y = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    e2x, e2y = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    det = e1x * e2y - e2x * e1y
    ok = np.isfinite(det) & (np.abs(det) > 1e-12) & np.isfinite(z).all(axis=1)
    # bounding boxes in pixel indices (a centre c + 0.5 lies in [min, max])
    with np.errstate(invalid="ignore"):
        c0 = np.ceil(np.clip(x.min(axis=1), -1, w + 1) - 0.5)
        c1 = np.floor(np.clip(x.max(axis=1), -1, w + 1) - 0.5)
        r0 = np.ceil(np.clip(y.min(axis=1), -1, h + 1) - 0.5)
        r1 = np.floor(np.clip(y.max(axis=1), -1, h + 1) - 0.5)
    c0, r0 = np.maximum(c0, 0), np.maximum(r0, 0)
    c1, r1 = np.minimum(c1, w - 1), np.minimum(r1, h - 1)
    ok &= (c1 >= c0) & (r1 >= r0)
    sel = np.flatnonzero(ok)
    if len(sel) == 0:
        return zbuf, fbuf

    inv = 1.0 / det[sel]
    a1, b1 = e2y[sel] * inv, -e2x[sel] * inv
    a2, b2 = -e1y[sel] * inv, e1x[sel] * inv
    x0, y0 = x[sel, 0], y[sel, 0]
    k1 = -(a1 * x0 + b1 * y0)
    k2 = -(a2 * x0 + b2 * y0)
    q = 1.0 / z[sel] if perspective else z[sel]  # interpolated linearly in the image
    q0, dq1, dq2 = q[:, 0], q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    fid = face_id[sel]

    # tiles: a triangle's box, split into bands of rows so no tile exceeds one chunk
    col0 = c0[sel].astype(np.int64)
    row0 = r0[sel].astype(np.int64)
    bw = c1[sel].astype(np.int64) - col0 + 1
    bh = r1[sel].astype(np.int64) - row0 + 1
    band = np.maximum(1, CHUNK_PIXELS // bw)
    n_bands = -(-bh // band)
    tri = np.repeat(np.arange(len(sel)), n_bands)
    first_band = np.cumsum(n_bands) - n_bands
    k = np.arange(len(tri)) - np.repeat(first_band, n_bands)
    tile_row0 = row0[tri] + k * band[tri]
    tile_rows = np.minimum(band[tri], row0[tri] + bh[tri] - tile_row0)
    tile_w = bw[tri]
    counts = tile_rows * tile_w
    ends = np.cumsum(counts)

    start = 0
    while start < len(tri):
        base = ends[start] - counts[start]
        stop = max(int(np.searchsorted(ends, base + CHUNK_PIXELS, side="right")), start + 1)
        t_sel = slice(start, stop)
        cnt = counts[t_sel]
        local = np.repeat(tri[t_sel], cnt)
        offset = np.arange(int(cnt.sum())) - np.repeat(ends[t_sel] - cnt - base, cnt)
        tw = np.repeat(tile_w[t_sel], cnt)
        rows = np.repeat(tile_row0[t_sel], cnt) + offset // tw
        cols = col0[local] + offset % tw
        px, py = cols + 0.5, rows + 0.5
        u = a1[local] * px + b1[local] * py + k1[local]
        v = a2[local] * px + b2[local] * py + k2[local]
        inside = (u >= -_EPS) & (v >= -_EPS) & (u + v <= 1 + _EPS)
        local, u, v = local[inside], u[inside], v[inside]
        pixel = rows[inside] * w + cols[inside]
        depth = q0[local] + u * dq1[local] + v * dq2[local]
        if perspective:
            depth = 1.0 / depth
        np.minimum.at(zbuf, pixel, depth)
        won = depth <= zbuf[pixel]
        fbuf[pixel[won]] = fid[local[won]]
        start = stop
    return zbuf, fbuf


def _shade(
    vertices: FloatArray, faces: IntArray, camera: Camera, zbuf: FloatArray, fbuf: IntArray
) -> NDArray[np.uint8]:
    """Grey Lambertian RGBA (h,w,4) from the z-buffer: face normals, headlight, ambient."""
    h, w = camera.height, camera.width
    out = np.zeros((h * w, 4), dtype=np.uint8)
    hit = np.flatnonzero(fbuf >= 0)
    if len(hit) == 0:
        return out.reshape(h, w, 4)
    corners = vertices[faces[fbuf[hit]]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    _, _, d = camera.basis()
    if camera.projection == "perspective":  # light from the eye towards each point
        pixels = np.stack([hit % w + 0.5, hit // w + 0.5], axis=1)
        light = camera.eye - camera.unproject(pixels, zbuf[hit])
        light /= np.maximum(np.linalg.norm(light, axis=1, keepdims=True), 1e-12)
    else:
        light = d[None, :]
    lambert = np.abs(np.sum(normals * light, axis=1))
    grey = np.round(255.0 * ALBEDO * (AMBIENT + (1.0 - AMBIENT) * lambert)).astype(np.uint8)
    out[hit, :3] = grey[:, None]
    out[hit, 3] = 255
    return out.reshape(h, w, 4)
