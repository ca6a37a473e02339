"""A geometric mask decoder for Algorithm 1: three candidate part masks per prompt point, on
the CPU, from points and outward normals alone.

Why this geometry. The parts we want are the pieces the hull generator can render, so a part
is a region that is (nearly) convex, and it ends where the surface stops being convex: at the
concave crease where a leg meets a seat, or a handle a mug. Convexity is tested with the
tangent planes the normals give: a surface patch is convex when every point of it lies behind
(or on) every other point's tangent plane. For two points

    V[i, j] = max((p_j - p_i)·n_i, (p_i - p_j)·n_j)

is how far either lies in front of the other's tangent plane, and a region R is τ-convex when
V ≤ τ on all of R × R. This works where a crease detector does not: a leg flush with the
seat's edge continues the seat's side face without any crease, yet every leg point lies in
front of the seat's underside, so the seat cannot grow down the leg (nor the leg up into the
seat) by more than τ.

Masks. From the prompt, a region grows breadth-first on the kNN graph, one ring at a time,
taking every neighbour that is τ-compatible with the whole region so far (and with the rest of
its ring); it stops when no neighbour is. Points on a concave crease go last, so that the
order of growth cannot wall a region off from the rest of its part (see :func:`grow_regions`).
It grows at three tolerances in turn, τ0 < τ1 < τ2 (fractions of the object's box diagonal),
each continuing from the last, so the three masks are nested: the tight one follows sharp
parts exactly, the loose ones absorb sampling noise, bent parts (a curved backrest) and
rounded joints. The growth is order-dependent where a shape is ambiguous (a rear leg, a post
and the backrest's edge flush with one another form one convex column); Algorithm 1's voting
over prompts is what settles those cases.

Scores. A mask is a good part when its boundary lies on creases and it is convex. Crease
strength of an edge is 1 - :func:`~worker.pipeline.segment.convex.crease_factor` (1 on a
sharp concave crease, 0 on flat or convex surface); the score is its mean over the kNN edges
leaving the mask (1 for a separate piece, which no edge leaves), times 1 - the mask's
non-convexity, the mean of clip(V / τ2, 0, 1) over its point pairs. A region that stopped on
smooth surface (halfway along a bent handle) scores low on the first factor; one that a loose
τ let spread over several parts (the slats of a backrest) on the second. Ties go to the
tighter mask.

Cost. ``prepare`` builds the kNN graph, the crease strength of its edges and V (n×n float32:
16 MiB at 2048 points), once per cloud. ``masks`` grows all prompts together: each ring is a
few sparse products over (prompts × n) indicator matrices, the "conflicts with the region"
test is updated only by the points a ring adds (O(|mask| · n) per prompt in all), and prompts
whose regions coincide after a stage grow on as one.

Normals must point outward (the pipeline's ``ensure_normals`` orients estimated ones). A
flipped normal makes its point conflict with its neighbours: it is taken last or not at all,
and the point then takes its nearest labelled neighbour's part.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from worker.pipeline.segment import GeoDecoderConfig
from worker.pipeline.segment.convex import crease_factor, knn_graph
from worker.pipeline.types import FloatArray

Index = NDArray[np.int64]
Mask = NDArray[np.bool_]

# Points the non-convexity of a mask is averaged against: enough for a stable mean.
_CONVEXITY_SAMPLE = 256


def violation_matrix(points: FloatArray, normals: FloatArray) -> NDArray[np.float32]:
    """V[i, j] = max((p_j - p_i)·n_i, (p_i - p_j)·n_j): how far either point lies in front of
    the other's tangent plane (≤ 0 for points of one convex surface).

    points, normals : (n,3) float, normals unit and outward.  Returns (n,n) float32, symmetric.
    """
    p = np.asarray(points, dtype=np.float32)
    nrm = np.asarray(normals, dtype=np.float32)
    offset = np.einsum("ij,ij->i", nrm, p)
    # Homogeneous coordinates turn n_i·p_j - n_i·p_i into one product, and the transpose
    # into a second one: both run in BLAS, where a strided v.T would not.
    planes = np.hstack([nrm, -offset[:, None]])
    homog = np.hstack([p, np.ones((len(p), 1), dtype=np.float32)])
    v = planes @ homog.T
    np.maximum(v, homog @ planes.T, out=v)
    return v


def boundary_crease_scores(
    masks: Mask, rows: Index, cols: Index, strength: FloatArray
) -> FloatArray:
    """Mean crease strength over the edges leaving each mask.

    masks : (m,n) bool; rows, cols : (e,) int, each undirected edge once; strength : (e,)
    float in [0,1].  Returns (m,) float in [0,1]; a mask no edge leaves scores 1.
    """
    crossing = masks[:, rows] != masks[:, cols]  # (m,e)
    count = crossing.sum(axis=1)
    total = crossing.astype(np.float64) @ strength
    return np.asarray(np.where(count > 0, total / np.maximum(count, 1), 1.0), dtype=np.float64)


def nonconvexity(
    masks: Mask, violation: NDArray[np.float32], scale: float, sample: Index
) -> FloatArray:
    """Mean over each mask's point pairs of clip(V / scale, 0, 1): 0 for a convex patch, near
    1 for one whose points lie far in front of each other's tangent planes.

    masks : (m,n) bool; violation : (n,n); scale > 0 in V's units; sample : (s,) int, the
    columns the mean is taken over (a fixed subset keeps this O(m·n·s)).
    Returns (m,) float in [0,1]; 0 for a mask that misses the sample.
    """
    if scale <= 0.0 or len(sample) == 0:
        return np.zeros(len(masks))
    excess = np.clip(violation[:, sample] / np.float32(scale), 0.0, 1.0)  # (n,s)
    fm = masks.astype(np.float32)
    per_column = fm @ excess  # (m,s): summed excess of each sample point against the mask
    inside = fm[:, sample]  # (m,s)
    pairs = fm.sum(axis=1) * inside.sum(axis=1)
    total = (per_column * inside).sum(axis=1)
    return np.asarray(np.where(pairs > 0, total / np.maximum(pairs, 1.0), 0.0), np.float64)


def _rows_as_sparse(mask: Mask) -> sp.csr_matrix:
    """A (p,n) bool matrix as float32 CSR, built from its nonzeros without a COO detour."""
    rows, cols = np.nonzero(mask)
    indptr = np.zeros(mask.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=mask.shape[0]), out=indptr[1:])
    data = np.ones(len(cols), dtype=np.float32)
    return sp.csr_matrix((data, cols, indptr), shape=mask.shape)


def _nearest_candidate(cand: Mask, points: FloatArray, origin: FloatArray) -> int:
    """Index of the candidate (True in ``cand``, (n,)) nearest to ``origin`` (3,)."""
    js = np.flatnonzero(cand)
    gap = points[js] - origin
    return int(js[int(np.argmin(np.einsum("ij,ij->i", gap, gap)))])


def _unique_rows(mask: Mask) -> tuple[Mask, Index, Index]:
    """Distinct rows of a (p,n) bool matrix: (unique (u,n), first (u,) the first row of
    each, inverse (p,) the unique row of each), in order of first appearance."""
    keys = [row.tobytes() for row in np.packbits(mask, axis=1)]
    index: dict[bytes, int] = {}
    first: list[int] = []
    inverse = np.empty(len(keys), dtype=np.int64)
    for i, key in enumerate(keys):
        if key not in index:
            index[key] = len(first)
            first.append(i)
        inverse[i] = index[key]
    firsts = np.asarray(first, dtype=np.int64)
    return mask[firsts].copy(), firsts, inverse


def _neighbours_of(mask: Mask, adjacency: sp.csr_matrix) -> Mask:
    """(p,n) bool: the graph neighbours of each row's True points (mask (p,n) bool)."""
    rows, cols = np.nonzero(mask)
    starts, stops = adjacency.indptr[cols], adjacency.indptr[cols + 1]
    counts = stops - starts
    out = np.zeros(mask.shape, dtype=bool)
    if counts.sum() == 0:
        return out
    # Concatenated ranges indptr[c]:indptr[c+1] for every True point, without a Python loop.
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(counts)[:-1])), counts)
    out[np.repeat(rows, counts), adjacency.indices[np.arange(counts.sum()) + offsets]] = True
    return out


def _grow(
    region: Mask,
    anchors: FloatArray,
    bad: NDArray[np.float32],
    adjacency: sp.csr_matrix,
    smooth: Mask,
    points: FloatArray,
) -> None:
    """Grow ``region`` (p,n) in place until no region can take a neighbour (see
    :func:`grow_regions`); ``anchors`` (p,3) break ties, ``bad`` (n,n) is 1 on conflicts,
    ``smooth`` (n,) marks the crease-free points taken first."""
    if region.sum() * 16 < region.size:  # single prompts: a sparse product is cheaper
        conflict = np.asarray(_rows_as_sparse(region) @ bad) > 0.0  # (p,n)
    else:  # grown regions: a dense BLAS product is
        conflict = (region.astype(np.float32) @ bad) > 0.0
    frontier = _neighbours_of(region, adjacency) & ~region
    for allowed in (smooth, None):
        while True:
            cand = frontier & ~conflict
            if allowed is not None:
                cand &= allowed
            if not cand.any():
                break
            hits = np.asarray(_rows_as_sparse(cand) @ bad)  # (p,n) conflicts with the ring
            ok = cand & (hits == 0.0)
            for p in np.flatnonzero(cand.any(axis=1) & ~ok.any(axis=1)):
                ok[p, _nearest_candidate(cand[p], points, anchors[p])] = True
            rejected = cand & ~ok
            if rejected.any():  # few: cheaper to take them out than to redo the product
                hits -= np.asarray(_rows_as_sparse(rejected) @ bad)
            region |= ok
            conflict |= hits > 0.5
            frontier |= _neighbours_of(ok, adjacency)
            frontier &= ~region


def grow_regions(
    adjacency: sp.csr_matrix,
    violation: NDArray[np.float32],
    points: FloatArray,
    prompts: Index,
    tolerances: tuple[float, ...],
) -> Mask:
    """Grow one region per prompt, breadth-first, keeping each region τ-convex, at each
    tolerance in turn; the regions after each stage are the nested masks.

    adjacency : (n,n) symmetric CSR (nonzero = edge); violation : (n,n) from
    :func:`violation_matrix`; points : (n,3) float; prompts : (p,) int; tolerances :
    ascending, in V's units.  Returns (p, len(tolerances), n) bool.

    A ring takes the neighbours that conflict (V > τ) with no region point and no other
    candidate of the ring; when all of a region's candidates conflict with one another, the
    one nearest its prompt goes in alone, so growth never stalls on a tie. Points on a
    concave crease (in conflict with a graph neighbour) are taken only once a region cannot
    grow otherwise: taken early, a leg's top reached from the seat's underside would wall the
    region off from the underside beyond the leg's face. Prompts whose regions coincide after
    a stage (most prompts on one part) grow on as one.
    """
    p_count, n = len(prompts), adjacency.shape[0]
    region = np.zeros((p_count, n), dtype=bool)
    region[np.arange(p_count), prompts] = True
    out = np.zeros((p_count, len(tolerances), n), dtype=bool)
    for level, tol in enumerate(tolerances):
        bad = (violation > tol).astype(np.float32)  # (n,n) conflict indicator
        smooth = np.asarray(adjacency.multiply(bad).sum(axis=1)).ravel() == 0.0
        unique, first, inverse = _unique_rows(region)
        anchors = points[prompts[first]]  # each group's tie-break point: its first prompt's
        _grow(unique, anchors, bad, adjacency, smooth, points)
        region = unique[inverse.ravel()]
        out[:, level] = region
    return out


class GeometricMaskDecoder:
    """Three nested τ-convex regions per prompt, scored by how crease-bounded and convex they
    are (see the module doc)."""

    def __init__(self, config: GeoDecoderConfig) -> None:
        self.config = config
        self._points: FloatArray | None = None
        self._adjacency: sp.csr_matrix | None = None
        self._violation: NDArray[np.float32] | None = None
        self._edges: tuple[Index, Index, FloatArray] | None = None
        self._tolerances: tuple[float, ...] = ()

    def prepare(self, points: FloatArray, normals: FloatArray) -> None:
        """points, normals : (n,3) float, normals unit and outward.  Builds the kNN graph, its
        edges' crease strength and the violation matrix V."""
        points = np.asarray(points, dtype=np.float64)
        normals = np.asarray(normals, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
            raise ValueError(
                f"points and normals must be (n,3), got {points.shape}, {normals.shape}"
            )
        graph = knn_graph(points, self.config.neighbours, normals)
        upper = sp.triu(graph, k=1).tocoo()
        rows, cols = upper.row.astype(np.int64), upper.col.astype(np.int64)
        strength = 1.0 - crease_factor(points, normals, rows, cols, oriented=True)
        diagonal = (
            float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) if len(points) else 0.0
        )
        self._points = points
        self._adjacency = graph
        self._violation = violation_matrix(points, normals)
        self._edges = (rows, cols, strength)
        self._tolerances = tuple(t * diagonal for t in self.config.tolerances)

    def masks(self, prompts: Index) -> tuple[Mask, FloatArray]:
        """prompts : (p,) int indices into the prepared points.  Returns masks (p,3,n) bool,
        nested, and scores (p,3) float in [0,1]."""
        if self._points is None or self._adjacency is None or self._violation is None:
            raise RuntimeError("call prepare(points, normals) before masks(prompts)")
        assert self._edges is not None
        prompts = np.asarray(prompts, dtype=np.int64)
        grown = grow_regions(
            self._adjacency, self._violation, self._points, prompts, self._tolerances
        )
        p_count, levels, n = grown.shape
        rows, cols, strength = self._edges
        flat = grown.reshape(p_count * levels, n)
        crease = boundary_crease_scores(flat, rows, cols, strength)
        sample = np.arange(0, n, max(1, n // _CONVEXITY_SAMPLE), dtype=np.int64)
        bent = nonconvexity(flat, self._violation, self._tolerances[-1], sample)
        return grown, (crease * (1.0 - bent)).reshape(p_count, levels)
