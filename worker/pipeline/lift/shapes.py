"""Primitive solids for the text library's templates, and the surface they make together.

Each primitive (box, cylinder or cone frustum, ellipsoid, capsule, torus, lathed profile,
convex hull) is a :class:`Solid`: a closed outward-wound triangle mesh with an exact inside
test. :func:`visible_surface` joins solids into one mesh, dropping the faces hidden inside
another solid (as ``samples.box_union_surface`` does for boxes), so a sampler sees what a
scanner would and the parts meet at creases for the segmenter. Metres, Y up.

Only numpy is imported at module level; trimesh (for the primitives' meshes) is imported
where it is used, so :mod:`text_library` can rank texts without the geometry stack.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from itertools import pairwise
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.types import FloatArray, IntArray, MeshData

__all__ = [
    "LONGEST_SIDE",
    "Kit",
    "Solid",
    "box",
    "capsule",
    "clamp_count",
    "convex",
    "cylinder",
    "ellipsoid",
    "frame",
    "jitter",
    "lathe",
    "normalize",
    "rot_y",
    "slab",
    "solid",
    "torus",
    "visible_surface",
]

LONGEST_SIDE = 0.9

Inside = Callable[[FloatArray], NDArray[np.bool_]]
Vec = Sequence[float]


class Solid(NamedTuple):
    """A closed mesh wound outward: vertices (v,3) float, faces (f,3) int, and ``inside``,
    which maps points (n,3) to (n,) bool."""

    vertices: FloatArray
    faces: IntArray
    inside: Inside


def solid(vertices: FloatArray, faces: NDArray[np.integer], inside: Inside) -> Solid:
    """The solid of vertices (v,3) and faces (f,3), faces flipped if wound inward."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    if volume < 0:  # wind outward
        f = f[:, ::-1].copy()
    return Solid(v, f, inside)


def frame(axis: FloatArray) -> FloatArray:
    """(3,3) rotation whose third column is the unit vector along ``axis`` (3,)."""
    u = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, u)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(u, x), u])


def rot_y(angle: float) -> FloatArray:
    """(3,3) rotation by ``angle`` radians about the y axis."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# -- primitives -----------------------------------------------------------------------------


def box(center: Vec, extents: Vec, rot: FloatArray | None = None) -> Solid:
    """A box: center (3,), full extents (3,), optional (3,3) rotation about its centre."""
    import trimesh

    c, half = np.asarray(center, float), np.asarray(extents, float) / 2.0
    r = np.eye(3) if rot is None else rot
    m = trimesh.creation.box(extents=np.asarray(extents, float))
    return solid(
        m.vertices @ r.T + c,
        m.faces,
        lambda p: np.all(np.abs((p - c) @ r) <= half, axis=1),
    )


def slab(lo: Vec, hi: Vec) -> Solid:
    """An axis-aligned box from its min and max corners, each (3,)."""
    lo_, hi_ = np.asarray(lo, float), np.asarray(hi, float)
    return box((lo_ + hi_) / 2.0, hi_ - lo_)


def cylinder(p0: Vec, p1: Vec, r0: float, r1: float | None = None, sections: int = 32) -> Solid:
    """A cylinder (or cone frustum, radius r0 at p0 to r1 at p1) between two points (3,)."""
    import trimesh

    a, b = np.asarray(p0, float), np.asarray(p1, float)
    axis = b - a
    h = float(np.linalg.norm(axis))
    top = r0 if r1 is None else r1
    m = trimesh.creation.cylinder(radius=1.0, height=h, sections=sections)
    v = np.array(m.vertices, dtype=np.float64)
    t = v[:, 2] / h + 0.5
    v[:, :2] *= (r0 + (top - r0) * t)[:, None]
    r, u = frame(axis), axis / h

    def inside(p: FloatArray) -> NDArray[np.bool_]:
        d = p - a
        s = d @ u
        radial = np.linalg.norm(d - np.outer(s, u), axis=1)
        return (s >= 0) & (s <= h) & (radial <= r0 + (top - r0) * np.clip(s / h, 0, 1))

    return solid(v @ r.T + (a + b) / 2.0, m.faces, inside)


def ellipsoid(center: Vec, radii: Vec, subdivisions: int = 2) -> Solid:
    """An axis-aligned ellipsoid: center (3,), radii (3,), an icosphere scaled."""
    import trimesh

    c, rad = np.asarray(center, float), np.asarray(radii, float)
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return solid(
        m.vertices * rad + c,
        m.faces,
        lambda p: (((p - c) / rad) ** 2).sum(axis=1) <= 1.0,
    )


def capsule(p0: Vec, p1: Vec, radius: float) -> Solid:
    """A capsule whose axis runs between the points p0 and p1 (3,)."""
    import trimesh

    a, b = np.asarray(p0, float), np.asarray(p1, float)
    axis = b - a
    h = float(np.linalg.norm(axis))
    m = trimesh.creation.capsule(height=h, radius=radius, count=[16, 16])
    r = frame(axis)

    def inside(p: FloatArray) -> NDArray[np.bool_]:
        s = np.clip((p - a) @ axis / (h * h), 0.0, 1.0)
        return np.linalg.norm(p - (a + np.outer(s, axis)), axis=1) <= radius

    return solid(m.vertices @ r.T + (a + b) / 2.0, m.faces, inside)


def torus(center: Vec, axis: Vec, major: float, minor: float) -> Solid:
    """A torus about ``axis`` (3,) through ``center`` (3,)."""
    import trimesh

    c = np.asarray(center, float)
    r = frame(np.asarray(axis, float))
    m = trimesh.creation.torus(
        major_radius=major, minor_radius=minor, major_sections=32, minor_sections=12
    )

    def inside(p: FloatArray) -> NDArray[np.bool_]:
        q = (p - c) @ r
        rho = np.hypot(q[:, 0], q[:, 1])
        return (rho - major) ** 2 + q[:, 2] ** 2 <= minor * minor

    return solid(m.vertices @ r.T + c, m.faces, inside)


def lathe(profile: Sequence[tuple[float, float]], sections: int = 32) -> Solid:
    """A solid of revolution about the y axis: profile (n,2) of (radius, y), first and
    last points on the axis (radius 0), as a closed polygon in the (r, y) half-plane."""
    prof = np.asarray(profile, dtype=np.float64)
    ang = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ids: list[NDArray[np.int64]] = []
    verts: list[FloatArray] = []
    count = 0
    for rad, y in prof:
        if rad <= 0:
            verts.append(np.array([[0.0, y, 0.0]]))
            ids.append(np.full(sections, count, dtype=np.int64))
            count += 1
        else:
            ring = np.column_stack([rad * np.cos(ang), np.full(sections, y), rad * np.sin(ang)])
            verts.append(ring)
            ids.append(np.arange(count, count + sections, dtype=np.int64))
            count += sections
    faces = []
    nxt = np.roll(np.arange(sections), -1)
    for lo, hi in pairwise(ids):
        quads = np.column_stack([lo, lo[nxt], hi[nxt], hi])
        for tri in (quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]):
            keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
            faces.append(tri[keep])
    r0, y0 = prof[:, 0], prof[:, 1]
    r1, y1 = np.roll(r0, -1), np.roll(y0, -1)

    def inside(p: FloatArray) -> NDArray[np.bool_]:
        rho, y = np.hypot(p[:, 0], p[:, 2])[:, None], p[:, 1][:, None]
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            at = r0 + (y - y0) * (r1 - r0) / (y1 - y0)
        return np.count_nonzero(crosses & (rho < at), axis=1) % 2 == 1

    return solid(np.concatenate(verts), np.concatenate(faces), inside)


def convex(points: Sequence[Vec]) -> Solid:
    """The convex hull of a few points (n,3) (a boat hull, an axe head, a sail)."""
    import trimesh

    m = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    normals = np.asarray(m.face_normals)
    offsets = np.einsum("ij,ij->i", normals, np.asarray(m.triangles)[:, 0])
    return solid(m.vertices, m.faces, lambda p: np.all(p @ normals.T <= offsets + 1e-12, axis=1))


# -- joining --------------------------------------------------------------------------------


def visible_surface(solids: Sequence[Solid]) -> MeshData:
    """The faces of all solids not inside another one: vertices (v,3), faces (f,3), and
    ``meta["components"]``, the number of solids with a visible face."""
    allv = np.concatenate([s.vertices for s in solids])
    eps = 1e-5 * float(np.linalg.norm(allv.max(axis=0) - allv.min(axis=0)))
    out_v, out_f, offset, parts = [], [], 0, 0
    for i, (v, f, _) in enumerate(solids):
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1)
        keep = length > 0
        probe = tri.mean(axis=1) + eps * n / np.maximum(length, 1e-300)[:, None]
        for j, (_, _, inside) in enumerate(solids):
            if j != i and keep.any():
                keep[keep] &= ~inside(probe[keep])
        if keep.any():
            out_v.append(v)
            out_f.append(f[keep] + offset)
            offset += len(v)
            parts += 1
    return MeshData(np.concatenate(out_v), np.concatenate(out_f), meta={"components": float(parts)})


def normalize(mesh: MeshData, longest: float = LONGEST_SIDE) -> MeshData:
    """The mesh with its box centred at the origin and its longest side ``longest``."""
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    scale = longest / float(np.max(hi - lo))
    vertices = (mesh.vertices - (lo + hi) / 2.0) * scale
    return MeshData(vertices, mesh.faces, dict(mesh.meta))


class Kit:
    """The solids of one object, added in order; :meth:`mesh` is their visible surface.
    One component per solid."""

    def __init__(self) -> None:
        self.solids: list[Solid] = []

    def box(self, center: Vec, extents: Vec, rot: FloatArray | None = None) -> None:
        self.solids.append(box(center, extents, rot))

    def slab(self, lo: Vec, hi: Vec) -> None:
        self.solids.append(slab(lo, hi))

    def cylinder(
        self, p0: Vec, p1: Vec, r0: float, r1: float | None = None, sections: int = 32
    ) -> None:
        self.solids.append(cylinder(p0, p1, r0, r1, sections))

    def ellipsoid(self, center: Vec, radii: Vec, subdivisions: int = 2) -> None:
        self.solids.append(ellipsoid(center, radii, subdivisions))

    def capsule(self, p0: Vec, p1: Vec, radius: float) -> None:
        self.solids.append(capsule(p0, p1, radius))

    def torus(self, center: Vec, axis: Vec, major: float, minor: float) -> None:
        self.solids.append(torus(center, axis, major, minor))

    def lathe(self, profile: Sequence[tuple[float, float]], sections: int = 32) -> None:
        self.solids.append(lathe(profile, sections))

    def convex(self, points: Sequence[Vec]) -> None:
        self.solids.append(convex(points))

    def mesh(self) -> MeshData:
        """The visible surface of the solids so far: vertices (v,3), faces (f,3)."""
        return visible_surface(self.solids)


# -- seeded variation -----------------------------------------------------------------------


def jitter(rng: np.random.Generator, value: float, spread: float = 0.06) -> float:
    """``value`` varied by ±spread (relative), for small seeded differences."""
    return float(value * rng.uniform(1.0 - spread, 1.0 + spread))


def clamp_count(value: int | None, default: int, lo: int, hi: int) -> int:
    """A count the text gave (or ``default`` if none), clamped to [lo, hi]."""
    return default if value is None else min(hi, max(lo, value))
