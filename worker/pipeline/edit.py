"""Incremental editing, the paper's flow, on arrays.

Given the base version's placed parts and a guidance cloud ``P_edited`` (lifted from images,
or given as points):

1. :func:`align_base` — the base mesh onto ``P_edited`` with the retrieval module: from the
   identity and from the box-to-box transform (non-uniform scale), each refined by
   point-to-plane ICP unless it already lies within the explained threshold (a lifted
   cloud is a little fat, and ICP would slide the base into the fat), each scored by the
   median distance of the base samples to the guidance. The box start wins only when it
   halves the identity's score: the base is usually a *part* of the edited object, so the
   box step alone can stretch it, while the identity is right whenever the guidance is in
   the asset's frame (a point cloud, or views with explicit cameras).
2. :func:`explained` — guidance points within ``threshold`` (a fraction of the guidance's
   box diagonal; the request's ``explained``, default 0.02) of the aligned base's surface
   are what the base already explains.
3. :func:`drop_specks` — of the rest, clusters (points joined within a radius of a few
   sample spacings) smaller than ``min_points`` are noise along the base's boundary, not
   new geometry.
4. What remains is the residual ``P_res``: it is segmented and generated like a prompt.

Guidance lifted from silhouettes (the ``visual_hull`` lifter) holds more than the edited
object: silhouettes cannot carve a concavity no view sees through (under a table top,
between a teapot's spout and body), so such a hull is fat where the object is hollow, and
that fat is not near the base's surface. :func:`base_hull` carves the *base's* own
silhouettes from the same view directions with the same lifter; what that hull covers is
what the views cannot tell from the base, so step 2 counts it as explained too. What the
views do show differently (a part added, seen in at least one silhouette) lies outside it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.assemble import place
from worker.pipeline.retrieve import (
    aabb,
    apply_transform,
    coarse_transform,
    icp_point_to_plane,
    transform_normals,
)
from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import FloatArray, MeshData, PointCloud

if TYPE_CHECKING:
    from worker.pipeline.lift import ImageView, LiftResult

BoolArray = NDArray[np.bool_]

#: the box-to-box start must halve the identity start's residual to be taken
IDENTITY_MARGIN = 0.5


def sample_parts(parts: list[MeshData], n: int, seed: int) -> PointCloud:
    """n points with normals on the union of placed parts, area-weighted across parts."""
    if not parts:
        raise ValueError("the base has no parts to sample")
    pts, nrm = sample_mesh(union(parts), n, np.random.default_rng(seed))
    return PointCloud(pts, nrm)


def union(parts: list[MeshData]) -> MeshData:
    """One mesh of the (non-empty list of) parts: their vertices, their faces renumbered."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return MeshData(
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)]),
    )


@dataclass(frozen=True)
class Alignment:
    """transform : (4,4) base frame -> guidance frame; residual : median distance of the
    aligned base samples to the guidance, in guidance units; start : which start won."""

    transform: FloatArray
    residual: float
    start: str


def _one_sided(points: FloatArray, tree: object) -> float:
    d, _ = tree.query(points, k=1)  # type: ignore[attr-defined]
    return float(np.median(d))


def align_base(
    base: PointCloud,
    guidance: PointCloud,
    *,
    max_distance: float = 0.05,
    icp: bool = True,
    settled: float = 0.0,
) -> Alignment:
    """Align the base samples (m,3 with normals) onto the guidance cloud (n,3 with normals).

    ``max_distance``: ICP correspondence radius, a fraction of the guidance's box diagonal.
    ``settled``: a start whose residual is already at most this (guidance units) is not
    refined: against a lifted cloud (a visual hull is a little fat all round) ICP would
    lower the residual by sliding the base into the fat, away from where it belongs.
    """
    from scipy.spatial import cKDTree

    if base.normals is None or guidance.normals is None:
        raise ValueError("alignment needs normals on both clouds (point-to-plane ICP)")
    tree = cKDTree(guidance.points)
    diag = float(np.linalg.norm(aabb(guidance.points)[1]))
    starts = {"identity": np.eye(4), "box": coarse_transform(guidance.points, base.points)}
    found: dict[str, Alignment] = {}
    for name, start in starts.items():
        pts = apply_transform(base.points, start)
        candidates = [(start, _one_sided(pts, tree))]
        if icp and candidates[0][1] > settled:
            nrm = transform_normals(base.normals, start)
            t, _, _ = icp_point_to_plane(
                pts, nrm, guidance.points, guidance.normals, max(max_distance * diag, 1e-9)
            )
            refined = t @ start
            candidates.append((refined, _one_sided(apply_transform(base.points, refined), tree)))
        transform, residual = min(candidates, key=lambda c: c[1])
        found[name] = Alignment(transform, residual, name)
    # The base is usually part of the edited object and the guidance (a visual hull) a
    # little fat, so stretching the base to the guidance's box always fits it a little
    # better; the box start wins only when the identity is clearly wrong (the guidance in
    # another frame: named views of unknown scale).
    identity, box = found["identity"], found["box"]
    return box if box.residual < IDENTITY_MARGIN * identity.residual else identity


def explained(guidance: FloatArray, base_surface: FloatArray, threshold: float) -> BoolArray:
    """guidance : (n,3); base_surface : (m,3) dense samples of the aligned base ->
    (n,) bool, True where a guidance point lies within ``threshold`` × the guidance's box
    diagonal of the base."""
    from scipy.spatial import cKDTree

    if len(base_surface) == 0:
        return np.zeros(len(guidance), dtype=bool)
    diag = float(np.linalg.norm(aabb(guidance)[1]))
    d, _ = cKDTree(base_surface).query(guidance, k=1)
    out: BoolArray = d <= threshold * diag
    return out


def drop_specks(points: FloatArray, keep: BoolArray, min_points: int) -> BoolArray:
    """Of the points where ``keep`` is True, only clusters of at least ``min_points``.

    Clusters join points within 2.5 × the median nearest-neighbour spacing of the whole
    cloud (points : (n,3)); returns the new (n,) mask.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(keep)
    out = np.zeros(len(points), dtype=bool)
    if len(idx) < min_points:
        return out
    spacing, _ = cKDTree(points).query(points, k=2)
    radius = 2.5 * float(np.median(spacing[:, 1]))
    sub = points[idx]
    pairs = cKDTree(sub).query_pairs(radius, output_type="ndarray")
    n = len(sub)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    out[idx[sizes[labels] >= min_points]] = True
    return out


def silhouette_views(
    parts: list[MeshData], directions: list[tuple[float, float]], size: int = 256
) -> list[ImageView]:
    """The placed ``parts`` seen along each (azimuth, elevation) of ``directions``
    (degrees, each once): their silhouettes rendered orthographically into (size,size)
    RGBA (alpha 255 on them), each with its explicit camera, all framed on the parts'
    box (one scale, one centre): views a lifter reads in the parts' own frame."""
    from dataclasses import replace

    from worker.pipeline.cameras import framing_camera
    from worker.pipeline.lift import ImageView
    from worker.pipeline.render import render

    if not parts:
        return []
    mesh = union(parts)
    middle, sides = aabb(mesh.vertices)
    extent = float(np.max(sides))
    if not extent > 0:
        return []
    centre = (float(middle[0]), float(middle[1]), float(middle[2]))
    views = []
    for az, el in dict.fromkeys(directions):
        camera = replace(framing_camera((az, el), size, extent=extent), center=centre)
        rgba = np.zeros((size, size, 4), np.uint8)
        rgba[render(mesh, camera, "silhouette")] = 255
        views.append(ImageView(rgba, camera, "camera", True))
    return views


def base_hull(
    parts: list[MeshData],
    directions: list[tuple[float, float]],
    lift: Callable[[list[ImageView]], LiftResult],
    *,
    size: int = 256,
    samples: int = 16384,
    seed: int = 0,
) -> PointCloud | None:
    """The visual hull of the placed ``parts``, in their frame: their
    :func:`silhouette_views` along ``directions`` carved (or, from one view, inflated) by
    ``lift``, the lifter that lifted the guidance; ``samples`` points with normals,
    area-weighted. None when there is no direction or nothing to carve."""
    views = silhouette_views(parts, directions, size)
    if not views:
        return None
    try:
        surface = lift(views).world_surface()
        points, normals = sample_mesh(surface, samples, np.random.default_rng(seed))
    except ValueError:  # silhouettes too thin to carve, or nothing left: no hull
        return None
    return PointCloud(points, normals)


@dataclass(frozen=True)
class Residual:
    """alignment; explained, residual : (n,) bool over the guidance points; hull_used:
    whether the base's hull explained guidance (and gave the alignment)."""

    alignment: Alignment
    explained: BoolArray
    residual: BoolArray
    hull_used: bool = False

    @property
    def residual_share(self) -> float:
        return float(self.residual.mean()) if len(self.residual) else 0.0


def to_frame(cloud: PointCloud, transform: FloatArray) -> PointCloud:
    """``cloud`` (n points, normals optional) moved by the affine ``transform`` (4, 4);
    normals by its inverse transpose, unit length."""
    normals = None if cloud.normals is None else transform_normals(cloud.normals, transform)
    return PointCloud(apply_transform(cloud.points, transform), normals)


def residual_of(
    placed_parts: list[MeshData],
    guidance: PointCloud,
    *,
    threshold: float = 0.02,
    min_points: int = 48,
    seed: int = 0,
    samples: int = 4096,
    hull: PointCloud | None = None,
) -> Residual:
    """The paper's steps 1–3: align the base (its placed parts) to the guidance, mask what
    it explains, drop specks. The base's dense surface samples are 4 × ``samples``.

    ``hull``: the base's own visual hull (:func:`base_hull`, in the base's frame), for
    guidance that is a visual hull too. Then like is aligned with like: the hull onto the
    guidance (a fat lift pulled the base's surface, by ICP, into its fat, and the hull
    with it). Only when the hull then lies within ``threshold`` of the guidance (median)
    does it explain guidance as well; a hull that does not fit would hide what the
    guidance adds, so the base's surface alone is used, as without one."""
    base = sample_parts(placed_parts, samples, seed)
    diag = float(np.linalg.norm(aabb(guidance.points)[1]))
    settled = threshold * diag
    fit: Alignment | None = None
    if hull is not None and len(hull):
        some = hull.subset(np.arange(min(len(hull), samples)))  # sample_mesh's order: random
        fit = align_base(some, guidance, settled=settled)
        if fit.residual > settled:  # the hull does not fit the guidance: not used
            fit = None
    alignment = fit if fit is not None else align_base(base, guidance, settled=settled)
    aligned = [place(p, alignment.transform) for p in placed_parts]
    dense = sample_parts(aligned, 4 * samples, seed + 1).points
    if fit is not None and hull is not None:
        dense = np.concatenate([dense, apply_transform(hull.points, alignment.transform)])
    mask = explained(guidance.points, dense, threshold)
    residual = drop_specks(guidance.points, ~mask, min_points)
    return Residual(alignment, mask, residual, hull_used=fit is not None)
