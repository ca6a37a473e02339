"""Approximate convex decomposition of a point cloud, from the points alone.

Why this geometry: the first generator (``hull``) turns each part into its convex hull, so a
part is only rendered faithfully when it is nearly convex. Concavity is therefore the splitting
criterion, and the cuts are drawn to the concave creases, where legs meet seats and posts meet
backrests, by weakening the graph edges that cross them.

Steps, all deterministic for a seed:

1. subsample to ``work_points`` by farthest point sampling (even spacing makes the kNN graph
   uniform, so graph cuts measure shape and not sampling density);
2. build a symmetric kNN graph, weights a Gaussian of edge length times a crease factor from
   the normals, dropping edges much longer than the typical spacing so that separate pieces
   stay separate; its connected components are the first parts;
3. while some part is too concave (and there are fewer than ``max_parts``), bisect the worst
   one along the Fiedler vector of its normalized graph Laplacian, at the sweep threshold with
   the lowest normalized cut, then snap that cut to the minimum cut near it (max-flow), which
   puts it on the crease rather than a little way down the leg;
4. fold parts under ``min_points`` into the neighbour they share most graph edge weight with,
   then merge adjacent parts whose union is still convex enough (spectral cuts are balanced,
   so they sometimes halve a convex slab);
5. give every input point the label of its nearest work point, labels 0..k-1 by size.

Concavity of a part is the 95th percentile, over samples on its convex hull, of the distance
to the nearest point of the object, over the object's box diagonal; :func:`concavity` says
why the object's points and not only the part's.

Normals: with outward normals (a scanner's, a mesh's, the prompt's) only concave creases are
weakened, and the parts come out clean. Without them PCA normals are estimated, which cannot
tell concave from convex, so every crease is weakened and parts are coarser. Normals
estimated upstream are blurred across creases, which weakens the crease signal too.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import breadth_first_order, connected_components, maximum_flow
from scipy.sparse.linalg import ArpackNoConvergence, eigsh
from scipy.spatial import ConvexHull, QhullError, cKDTree

from worker.pipeline.normals import plane_normals
from worker.pipeline.sampling import farthest_point_indices
from worker.pipeline.segment import ConvexConfig
from worker.pipeline.types import FloatArray, IntArray, PointCloud

Index = NDArray[np.int64]

# Edges longer than this many typical spacings are not surface neighbours but jumps across
# gaps (between separate pieces, or across a thin slot); they are dropped.
_PRUNE_FACTOR = 3.0
# Normal turn (1 - cos) over which a crease edge's weight falls by e: a 90° crease keeps
# e^-5 of its weight, a 20° bend about 3/4.
_CREASE_SCALE = 0.2
# Samples on each hull surface for the concavity percentile; enough for a stable p95.
_HULL_SAMPLES = 768
# Distance from a spectral cut, over the object's diagonal, within which the min-cut
# refinement may move it: about a leg's stub on furniture-like objects.
_BAND = 0.08
# Up to this size a dense eigensolver is cheaper than factorizing for shift-invert.
_DENSE_EIG_LIMIT = 64


def estimate_normals(points: FloatArray, neighbours: Index) -> FloatArray:
    """Unoriented unit normals by PCA of each point's neighbourhood.

    points : (n,3) float; neighbours : (n,k) int, each row the point's kNN (self excluded).
    Returns (n,3) float: the eigenvector of the local covariance with the least variance.
    """
    return plane_normals(np.concatenate([points[:, None, :], points[neighbours]], axis=1))


def crease_factor(
    points: FloatArray, normals: FloatArray, rows: Index, cols: Index, oriented: bool
) -> FloatArray:
    """Edge-weight multiplier in (0,1]: small across creases, 1 on smooth surface.

    points, normals : (n,3) float; rows, cols : (e,) int edge endpoints.  With oriented
    (outward) normals only concave creases are weakened, since convex ones lie inside a
    near-convex part and must not attract cuts; unoriented normals cannot tell the two apart,
    so then every crease is weakened by how far the normals turn.
    """
    ni, nj = normals[rows], normals[cols]
    cos = np.clip(np.einsum("ij,ij->i", ni, nj), -1.0, 1.0)
    if not oriented:
        return np.asarray(np.exp(-(1.0 - np.abs(cos)) / _CREASE_SCALE), dtype=np.float64)
    # Convex when the normals open away from each other along the edge:
    # (n_i - n_j)·(p_i - p_j) >= 0; a flat or convex edge keeps its full weight.
    opening = np.einsum("ij,ij->i", ni - nj, points[rows] - points[cols])
    bend = np.exp(-(1.0 - cos) / _CREASE_SCALE)
    return np.asarray(np.where(opening < 0.0, bend, 1.0), dtype=np.float64)


def knn_graph(points: FloatArray, k: int, normals: FloatArray | None = None) -> sp.csr_matrix:
    """Symmetric kNN graph: weights exp(-(d/σ)²) times a crease factor, σ the median edge.

    points : (n,3) float; normals : (n,3) float outward unit normals, or None to estimate
    unoriented ones.  Returns an (n,n) CSR matrix; edges longer than ``_PRUNE_FACTOR``
    typical spacings (median nearest-neighbour distance) are dropped.
    """
    n = len(points)
    k = min(k, n - 1)
    if k < 1:
        return sp.csr_matrix((n, n))
    dist, idx = cKDTree(points).query(points, k=k + 1)
    dist, idx = dist[:, 1:], idx[:, 1:].astype(np.int64)  # column 0 is the point itself
    spacing = float(np.median(dist[:, 0])) or float(np.median(dist)) or 1.0
    keep = (dist <= _PRUNE_FACTOR * spacing).ravel()
    rows = np.repeat(np.arange(n, dtype=np.int64), k)[keep]
    cols = idx.ravel()[keep]
    length = dist.ravel()[keep]
    sigma = float(np.median(length)) if len(length) else spacing
    oriented = normals is not None
    if normals is None:
        normals = estimate_normals(points, idx)
    weights = np.exp(-((length / sigma) ** 2))
    weights *= crease_factor(points, normals, rows, cols, oriented)
    graph = sp.csr_matrix((weights, (rows, cols)), shape=(n, n))
    # Symmetrize with max, so a one-sided neighbour relation still becomes an edge.
    return graph.maximum(graph.T).tocsr()


def _sample_triangles(tri: FloatArray, count: int, rng: np.random.Generator) -> FloatArray:
    """Area-weighted uniform samples on triangles (f,3,3); (count,3), or (0,3) if no area."""
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0.0:
        return np.zeros((0, 3))
    face = rng.choice(len(tri), size=count, p=area / total)
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    return np.asarray(
        (1.0 - r1)[:, None] * tri[face, 0]
        + (r1 * (1.0 - r2))[:, None] * tri[face, 1]
        + (r1 * r2)[:, None] * tri[face, 2],
        dtype=np.float64,
    )


def concavity(
    points: FloatArray, surface: cKDTree, diagonal: float, rng: np.random.Generator
) -> float:
    """95th percentile of the distance from the part's hull surface to the sampled surface,
    over ``diagonal``.

    points : (n,3) float, one part; surface : a kd-tree over the whole object's points.
    Distances go to the whole object, not just the part, because a part cut out of a solid
    has an unsampled cut face: against its own points alone a halved slab would look as
    concave as its half-thickness, and splitting would cascade. Empty space spanned by the
    hull (between a leg and the seat's edge) is far from every point, so it still counts.
    Flat or tiny parts (no 3-D hull) count as convex: the hull generator thickens them.
    """
    if len(points) < 5 or diagonal <= 0.0:
        return 0.0
    try:
        hull = ConvexHull(points)
    except QhullError:
        try:  # coplanar or nearly so: joggle the input to get a thin hull
            hull = ConvexHull(points, qhull_options="QJ")
        except QhullError:
            return 0.0
    samples = _sample_triangles(hull.points[hull.simplices], _HULL_SAMPLES, rng)
    if len(samples) == 0:
        return 0.0
    gap, _ = surface.query(samples)
    return float(np.percentile(gap, 95.0)) / diagonal


def fiedler_vector(graph: sp.csr_matrix, seed: int) -> FloatArray | None:
    """The Fiedler vector of a connected graph's normalized Laplacian, as D^-1/2 u.

    graph : (n,n) symmetric CSR.  Returns (n,) float, or None when it cannot be computed.
    Sign fixed so that the entry largest in magnitude is positive (determinism).
    """
    n = graph.shape[0]
    if n < 3:
        return None
    degree = np.asarray(graph.sum(axis=1)).ravel()
    if np.any(degree <= 0.0):
        return None
    inv_sqrt = 1.0 / np.sqrt(degree)
    norm_adj = sp.diags(inv_sqrt) @ graph @ sp.diags(inv_sqrt)
    laplacian = (sp.identity(n, format="csr") - norm_adj).tocsc()
    if n <= _DENSE_EIG_LIMIT:
        _, vecs = np.linalg.eigh(laplacian.toarray())
    else:
        # Shift-invert just below 0: the two smallest eigenpairs converge in a few steps,
        # where plain 'SA' iteration on a graph with a bottleneck takes thousands.
        v0 = np.random.default_rng(seed).random(n)
        try:
            _, vecs = eigsh(laplacian, k=2, sigma=-1e-3, which="LM", v0=v0, tol=1e-8)
        except (ArpackNoConvergence, RuntimeError):
            return None
    y = vecs[:, 1] * inv_sqrt
    if y[np.argmax(np.abs(y))] < 0:
        y = -y
    return np.asarray(y, dtype=np.float64)


def best_sweep_cut(graph: sp.csr_matrix, y: FloatArray, min_side: int) -> NDArray[np.bool_] | None:
    """Sweep all thresholds of ``y`` and return the side mask with the lowest normalized cut.

    graph : (n,n) symmetric CSR; y : (n,) float.  Both sides keep at least ``min_side`` nodes.
    All n-1 prefix cuts are evaluated in O(edges) with a difference array.
    """
    n = len(y)
    if n < 2 * min_side:
        return None
    order = np.argsort(y, kind="stable")
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    upper = sp.triu(graph, k=1).tocoo()
    lo = np.minimum(rank[upper.row], rank[upper.col])
    hi = np.maximum(rank[upper.row], rank[upper.col])
    # Edge (lo,hi) is cut by every prefix of size s with lo < s <= hi.
    diff = np.zeros(n + 2)
    np.add.at(diff, lo + 1, upper.data)
    np.add.at(diff, hi + 1, -upper.data)
    cut = np.cumsum(diff)[: n + 1]
    degree = np.asarray(graph.sum(axis=1)).ravel()
    vol_a = np.concatenate(([0.0], np.cumsum(degree[order])))
    vol_b = vol_a[-1] - vol_a
    sizes = np.arange(n + 1)
    valid = (sizes >= min_side) & (sizes <= n - min_side) & (vol_a > 0) & (vol_b > 0)
    if not valid.any():
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        ncut = np.where(valid, cut / vol_a + cut / vol_b, np.inf)
    return np.asarray(rank < int(np.argmin(ncut)))


def refine_cut(
    graph: sp.csr_matrix, side: NDArray[np.bool_], points: FloatArray, band: float
) -> NDArray[np.bool_]:
    """Snap a cut to the minimum cut within ``band`` (a distance) of its boundary.

    graph : (n,n) symmetric CSR; side : (n,) bool, the cut to refine; points : (n,3) float.
    The Fiedler vector is smooth along a thin appendage (a leg reads as a string), so its
    level sets cross a leg-seat junction at a slant and leave stubs. Nodes farther than
    ``band`` from the boundary are tied to a source or a sink, and a max-flow min-cut picks
    the cheapest boundary in between, which the crease-weakened edges put on the crease.
    """
    n = len(side)
    coo = graph.tocoo()
    crossing = side[coo.row] != side[coo.col]
    boundary = np.unique(coo.row[crossing])
    if len(boundary) == 0:
        return side
    near, _ = cKDTree(points[boundary]).query(points, distance_upper_bound=band)
    free = np.isfinite(near)
    source_nodes = np.flatnonzero(side & ~free)
    sink_nodes = np.flatnonzero(~side & ~free)
    if len(source_nodes) == 0 or len(sink_nodes) == 0:
        return side
    # Integer capacities for scipy's max-flow; the scale keeps the total within int32.
    total = float(graph.sum())
    scale = min(1e4, 2.0e9 / max(total * 2.0, 1e-12))
    cap = np.maximum(np.rint(coo.data * scale), 1).astype(np.int64)
    big = int(cap.sum()) + 1  # exceeds any cut, so terminal edges are never cut
    src, snk = n, n + 1
    rows = np.concatenate([coo.row, np.full(len(source_nodes), src), sink_nodes])
    cols = np.concatenate([coo.col, source_nodes, np.full(len(sink_nodes), snk)])
    data = np.concatenate(
        [cap, np.full(len(source_nodes) + len(sink_nodes), min(big, 2**31 - 1))]
    ).astype(np.int32)
    capacity = sp.csr_matrix((data, (rows, cols)), shape=(n + 2, n + 2))
    flow = maximum_flow(capacity, src, snk, method="dinic").flow
    residual = (capacity - flow).tocsr()
    residual.data = (residual.data > 0).astype(np.int8)
    residual.eliminate_zeros()
    reached = breadth_first_order(residual, src, directed=True, return_predecessors=False)
    side = np.zeros(n + 2, dtype=bool)
    side[reached] = True
    return side[:n]


def _components(graph: sp.csr_matrix, nodes: Index) -> list[Index]:
    """Connected components of the subgraph on ``nodes``, as arrays of global node ids."""
    if len(nodes) == 0:
        return []
    count, comp = connected_components(graph[nodes][:, nodes], directed=False)
    return [nodes[comp == c] for c in range(count)]


def _shared_weight(graph: sp.csr_matrix, labels: Index, count: int) -> sp.csr_matrix:
    """(count,count) matrix of summed edge weights between parts (diagonal included)."""
    coo = graph.tocoo()
    return sp.csr_matrix((coo.data, (labels[coo.row], labels[coo.col])), shape=(count, count))


def _compact(labels: Index) -> tuple[Index, int]:
    """Labels renumbered 0..k-1 keeping their order, and k."""
    _, dense = np.unique(labels, return_inverse=True)
    dense = dense.astype(np.int64).ravel()
    return dense, (int(dense.max()) + 1 if len(dense) else 0)


def merge_small(
    labels: Index, graph: sp.csr_matrix, points: FloatArray, min_points: int, max_parts: int
) -> Index:
    """Fold parts under ``min_points`` (and the smallest ones beyond ``max_parts``) into the
    neighbour they share most edge weight with, or the spatially nearest part if none.

    labels : (n,) int over the graph's nodes; points : (n,3) float.  Returns compact labels.
    """
    labels, count = _compact(labels)
    while count > 1:
        sizes = np.bincount(labels, minlength=count)
        smallest = int(np.argmin(sizes))  # argmin takes the lowest label on ties
        if sizes[smallest] >= min_points and count <= max_parts:
            break
        shared = _shared_weight(graph, labels, count).getrow(smallest).toarray().ravel()
        shared[smallest] = 0.0
        inside = labels == smallest
        if shared.max() > 0.0:
            target = int(np.argmax(shared))
        else:
            # An isolated piece: join whichever part has the point closest to it.
            _, nearest = cKDTree(points[~inside]).query(points[inside])
            target = int(np.bincount(labels[~inside][nearest]).argmax())
        labels[inside] = target
        labels, count = _compact(labels)
    return labels


def merge_convex(
    labels: Index,
    graph: sp.csr_matrix,
    points: FloatArray,
    diagonal: float,
    threshold: float,
    seed: int,
) -> Index:
    """Greedily merge adjacent parts while their union stays within ``threshold`` concavity.

    The pair whose union is least concave goes first; this undoes spectral cuts that halved
    a convex piece. labels : (n,) int over the graph's nodes.  Returns compact labels.
    """
    labels, count = _compact(labels)
    surface = cKDTree(points)
    cache: dict[bytes, float] = {}  # union members -> concavity; most pairs survive a merge
    while count > 1:
        shared = sp.triu(_shared_weight(graph, labels, count), k=1).tocoo()
        best: tuple[float, int, int] | None = None
        for a, b in sorted(zip(shared.row.tolist(), shared.col.tolist(), strict=True)):
            members = np.flatnonzero((labels == a) | (labels == b))
            key = members.tobytes()
            if key not in cache:
                # Seeded by the union itself, so the value does not depend on visit order.
                rng = np.random.default_rng((seed, len(members), int(members[0])))
                cache[key] = concavity(points[members], surface, diagonal, rng)
            value = cache[key]
            if value <= threshold and (best is None or value < best[0]):
                best = (value, a, b)
        if best is None:
            break
        labels[labels == best[2]] = best[1]
        labels, count = _compact(labels)
    return labels


def relabel_by_size(labels: Index) -> Index:
    """Renumber labels 0..k-1 by descending part size (ties: lower old label first)."""
    values, dense, sizes = np.unique(labels, return_inverse=True, return_counts=True)
    order = np.lexsort((values, -sizes))  # last key is primary: size descending
    new_of_old = np.empty(len(values), dtype=np.int64)
    new_of_old[order] = np.arange(len(values))
    return new_of_old[dense.astype(np.int64).ravel()]


def _unit_or_none(normals: FloatArray) -> FloatArray | None:
    """Unit rows of ``normals`` (n,3), or None when some are zero or not finite (then the
    graph estimates its own, unoriented ones rather than trust broken input)."""
    length = np.linalg.norm(normals, axis=1)
    if not np.all(np.isfinite(length)) or np.any(length < 1e-12):
        return None
    return np.asarray(normals / length[:, None], dtype=np.float64)


class ConvexSegmenter:
    """Approximate convex decomposition by recursive spectral bisection (see module doc)."""

    def __init__(self, config: ConvexConfig) -> None:
        self.config = config

    def segment(self, cloud: PointCloud, seed: int) -> IntArray:
        """Labels : (n,) int64 in 0..k-1, every label used, label 0 the largest part."""
        cfg = self.config
        points = np.asarray(cloud.points, dtype=np.float64)
        n = len(points)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
        if n < 2 * cfg.min_points or diagonal <= 0.0 or cfg.max_parts == 1:
            return np.zeros(n, dtype=np.int64)

        work_idx = farthest_point_indices(points, cfg.work_points, seed)
        work = points[work_idx]
        normals = None if cloud.normals is None else _unit_or_none(cloud.normals[work_idx])
        labels = self._decompose(work, normals, diagonal, seed)

        if len(work_idx) == n:
            full = labels
        else:
            _, nearest = cKDTree(work).query(points)
            full = labels[nearest]
        return relabel_by_size(full)

    def _decompose(
        self, work: FloatArray, normals: FloatArray | None, diagonal: float, seed: int
    ) -> Index:
        """Labels over the work points: the split / merge loop of the module doc."""
        cfg = self.config
        graph = knn_graph(work, cfg.neighbours, normals)
        rng = np.random.default_rng(seed)
        surface = cKDTree(work)

        parts = _components(graph, np.arange(len(work), dtype=np.int64))
        scores = [concavity(work[p], surface, diagonal, rng) for p in parts]
        done = [len(p) < 2 * cfg.min_points for p in parts]

        while len(parts) < cfg.max_parts:
            open_ = [i for i in range(len(parts)) if not done[i] and scores[i] > cfg.concavity]
            if not open_:
                break
            worst = max(open_, key=lambda i: (scores[i], -i))
            nodes = parts[worst]
            sub = graph[nodes][:, nodes].tocsr()
            y = fiedler_vector(sub, seed + len(parts))
            side = None if y is None else best_sweep_cut(sub, y, cfg.min_points)
            if side is None:
                done[worst] = True
                continue
            snapped = refine_cut(sub, side, work[nodes], _BAND * diagonal)
            if min(snapped.sum(), (~snapped).sum()) >= cfg.min_points:
                side = snapped  # else the min cut shaved off a sliver: keep the sweep's
            pieces = _components(graph, nodes[side]) + _components(graph, nodes[~side])
            del parts[worst], scores[worst], done[worst]
            for piece in pieces:
                parts.append(piece)
                scores.append(concavity(work[piece], surface, diagonal, rng))
                done.append(len(piece) < 2 * cfg.min_points)

        labels = np.empty(len(work), dtype=np.int64)
        for i, p in enumerate(parts):
            labels[p] = i
        labels = merge_small(labels, graph, work, cfg.min_points, cfg.max_parts)
        return merge_convex(labels, graph, work, diagonal, cfg.concavity, seed)
