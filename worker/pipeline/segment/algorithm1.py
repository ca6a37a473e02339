"""Automatic segmentation by prompting a mask decoder: Algorithm 1 of P3-SAM.

The steps (``../shared/DESIGN.md``), each a small pure function below:

1. normalize the cloud to its box (centre at 0, largest half-extent 1) and pick
   ``work_points`` by farthest point sampling; the decoder prepares its per-cloud state;
2. prompts: ``n_prompts`` work points by farthest point sampling;
3. the decoder gives 3 candidate masks and scores per prompt; keep the best of the three;
4. sort the masks by score and cluster them greedily (NMS): a mask joins the first, i.e.
   best-scored, representative it overlaps by mask IoU > ``tau_nms``, else it founds a cluster;
5. drop clusters of at most ``drop_clusters_up_to`` masks: a part found by one or two prompts
   only is more likely a decoder accident than a part;
6. merge clusters whose masks' boxes overlap by box IoU > ``box_iou_merge`` (the better one
   stays, the other goes);
7. recover discarded masks, best first, whose share of still-unassigned points exceeds
   ``tau_recover``: small parts few prompts hit come back this way;
8. label points by the kept masks in descending area order, so that small masks are painted
   over large ones and stay visible; points no mask covers take the label of their nearest
   labelled point, and connected pieces under ``min_part_points`` join the neighbouring label
   they touch most; every input point takes its nearest work point's label, 0..k-1 by size.

The decoder is a seam (:class:`MaskDecoder`); the default one is geometric
(:mod:`worker.pipeline.segment.geodecoder`). Deterministic for a seed: the seed picks the
first point of both farthest point samplings, everything after is deterministic.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from worker.pipeline.sampling import farthest_point_indices
from worker.pipeline.segment import Algorithm1Config
from worker.pipeline.segment.convex import relabel_by_size
from worker.pipeline.segment.geodecoder import GeometricMaskDecoder
from worker.pipeline.types import FloatArray, IntArray, PointCloud

Index = NDArray[np.int64]
Mask = NDArray[np.bool_]

# Neighbours of the graph the final clean-up walks (connected pieces, who touches whom).
_CLEANUP_NEIGHBOURS = 8
# Rounds of folding small pieces into neighbours; each round can only shrink the count.
_CLEANUP_ROUNDS = 8


class MaskDecoder(Protocol):
    """Per-cloud preparation, then three candidate masks with scores for any prompts."""

    def prepare(self, points: FloatArray, normals: FloatArray) -> None:
        """points, normals : (n,3) float (normalized cloud, outward unit normals)."""
        ...

    def masks(self, prompts: Index) -> tuple[Mask, FloatArray]:
        """prompts : (p,) int into the prepared points -> masks (p,3,n) bool, scores (p,3)."""
        ...


def normalize_points(points: FloatArray) -> FloatArray:
    """The cloud moved to its box centre and scaled so its largest half-extent is 1.

    points : (n,3) float, n >= 1.  Returns (n,3) float; a single point (or all equal) goes
    to the origin unscaled.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    half = float(np.max(hi - lo)) / 2.0
    return np.asarray((points - (lo + hi) / 2.0) / (half if half > 0.0 else 1.0), np.float64)


def best_of_three(masks: Mask, scores: FloatArray) -> tuple[Mask, FloatArray]:
    """Each prompt's best-scored candidate (ties: the first).

    masks : (p,3,n) bool; scores : (p,3) float.  Returns masks (p,n), scores (p,).
    """
    best = np.argmax(scores, axis=1)
    rows = np.arange(len(best))
    return masks[rows, best], scores[rows, best]


def order_by_score(scores: FloatArray) -> Index:
    """Indices sorting ``scores`` (p,) descending; ties keep prompt order."""
    return np.argsort(-np.asarray(scores), kind="stable").astype(np.int64)


def mask_iou(a: Mask, b: Mask) -> FloatArray:
    """Pairwise IoU of two mask sets: a (p,n), b (q,n) bool -> (p,q) float (0 for two empties)."""
    fa, fb = a.astype(np.float32), b.astype(np.float32)
    inter = (fa @ fb.T).astype(np.float64)
    union = fa.sum(axis=1)[:, None] + fb.sum(axis=1)[None, :] - inter
    return np.asarray(np.where(union > 0, inter / np.maximum(union, 1.0), 0.0), np.float64)


def nms_clusters(masks: Mask, tau: float) -> Index:
    """Greedy NMS clustering of masks already sorted best first.

    masks : (p,n) bool.  Returns (p,) int: for each mask the index of its cluster's
    representative (a representative points to itself). A mask joins the first representative
    it overlaps by IoU > ``tau``, else it becomes one.
    """
    iou = mask_iou(masks, masks)
    cluster = np.empty(len(masks), dtype=np.int64)
    reps: list[int] = []
    for i in range(len(masks)):
        hits = [r for r in reps if iou[i, r] > tau]
        if hits:
            cluster[i] = hits[0]
        else:
            cluster[i] = i
            reps.append(i)
    return cluster


def stable_clusters(cluster: Index, drop_up_to: int) -> Index:
    """Representatives of the clusters with more than ``drop_up_to`` members, ascending.

    cluster : (p,) int from :func:`nms_clusters`.  Returns (c,) int.
    """
    reps, counts = np.unique(cluster, return_counts=True)
    return reps[counts > drop_up_to].astype(np.int64)


def mask_boxes(points: FloatArray, masks: Mask) -> FloatArray:
    """Axis-aligned box of each mask's points: points (n,3), masks (p,n) -> (p,2,3) (min, max);
    an empty mask gets an empty box (min +inf, max -inf)."""
    boxes = np.empty((len(masks), 2, 3))
    for i, mask in enumerate(masks):
        if mask.any():
            chosen = points[mask]
            boxes[i, 0], boxes[i, 1] = chosen.min(axis=0), chosen.max(axis=0)
        else:
            boxes[i, 0], boxes[i, 1] = np.inf, -np.inf
    return boxes


def box_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """Pairwise IoU of boxes by volume: a (p,2,3), b (q,2,3) -> (p,q); 0 where the union has
    no volume (flat or empty boxes)."""

    def volume(box: FloatArray) -> FloatArray:
        return np.asarray(np.prod(np.clip(box[..., 1, :] - box[..., 0, :], 0.0, None), axis=-1))

    lo = np.maximum(a[:, None, 0], b[None, :, 0])
    hi = np.minimum(a[:, None, 1], b[None, :, 1])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)
    union = volume(a)[:, None] + volume(b)[None, :] - inter
    return np.asarray(np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0))


def merge_by_box_iou(reps: Index, boxes: FloatArray, threshold: float) -> Index:
    """Greedy merge: in order, each surviving cluster absorbs the later ones whose box IoU
    with it exceeds ``threshold``.

    reps : (c,) int, best first; boxes : (c,2,3), reps' boxes in the same order.
    Returns the surviving reps (k,) in their order.
    """
    iou = box_iou(boxes, boxes)
    alive = np.ones(len(reps), dtype=bool)
    for i in range(len(reps)):
        if alive[i]:
            later = np.arange(len(reps)) > i
            alive[later & (iou[i] > threshold)] = False
    return reps[alive]


def recover_masks(masks: Mask, kept: Index, tau: float) -> Index:
    """Add back discarded masks, best first, whose share of still-unassigned points > ``tau``.

    masks : (p,n) bool sorted best first; kept : (k,) int.  Returns kept followed by the
    recovered ones, (k',) int; each recovered mask then counts as assigned.
    """
    unassigned = ~masks[kept].any(axis=0)
    chosen = set(kept.tolist())
    out = kept.tolist()
    for i, mask in enumerate(masks):
        area = int(mask.sum())
        if i in chosen or area == 0:
            continue
        if np.count_nonzero(mask & unassigned) / area > tau:
            out.append(i)
            chosen.add(i)
            unassigned &= ~mask
    return np.asarray(out, dtype=np.int64)


def paint_by_area(masks: Mask, chosen: Index) -> Index:
    """Label points by the chosen masks in descending area order (later, smaller masks paint
    over earlier ones; equal areas in ``chosen`` order).

    masks : (p,n) bool; chosen : (k,) int.  Returns (n,) int: the position in ``chosen`` of
    the mask labelling each point, -1 where none covers it.
    """
    labels = np.full(masks.shape[1], -1, dtype=np.int64)
    areas = masks[chosen].sum(axis=1)
    for pos in np.argsort(-areas, kind="stable"):
        labels[masks[chosen[pos]]] = pos
    return labels


def fill_unlabelled(labels: Index, points: FloatArray) -> Index:
    """Unlabelled points (-1) take the label of their nearest labelled point.

    labels : (n,) int; points : (n,3) float.  Returns (n,) int; all zeros when none is
    labelled.
    """
    missing = labels < 0
    if not missing.any():
        return labels
    if missing.all():
        return np.zeros_like(labels)
    _, nearest = cKDTree(points[~missing]).query(points[missing])
    out = labels.copy()
    out[missing] = labels[~missing][nearest]
    return out


def _neighbour_graph(points: FloatArray) -> tuple[Index, Index]:
    """Directed kNN edges (rows, cols), each point to its ``_CLEANUP_NEIGHBOURS`` nearest."""
    n = len(points)
    k = min(_CLEANUP_NEIGHBOURS, n - 1)
    if k < 1:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, idx = cKDTree(points).query(points, k=k + 1)
    rows = np.repeat(np.arange(n, dtype=np.int64), k)
    return rows, idx[:, 1:].ravel().astype(np.int64)


def absorb_fragments(labels: Index, points: FloatArray, min_points: int) -> Index:
    """Fold connected pieces of a label smaller than ``min_points`` (and than the largest
    piece) into the label they share most kNN edges with; a piece touching only other small
    pieces waits a round.

    labels : (n,) int >= 0; points : (n,3) float.  Returns (n,) int (not renumbered).
    """
    n = len(labels)
    rows, cols = _neighbour_graph(points)
    if len(rows) == 0:
        return labels
    labels = labels.copy()
    for _ in range(_CLEANUP_ROUNDS):
        same = labels[rows] == labels[cols]
        graph = sp.csr_matrix((np.ones(int(same.sum())), (rows[same], cols[same])), shape=(n, n))
        _, piece = connected_components(graph, directed=False)
        sizes = np.bincount(piece)
        # (n,) point lies in a small piece; the largest piece never counts as small, so a
        # cloud of only small pieces still folds into its largest one.
        small = sizes[piece] < min(min_points, int(sizes.max()))
        if not small.any():
            break
        changed = False
        # Edges from a small piece into a large one vote for that piece's label.
        vote = small[rows] & ~small[cols]
        for p in np.unique(piece[small]):
            inside = vote & (piece[rows] == p)
            if inside.any():
                labels[piece == p] = int(np.bincount(labels[cols[inside]]).argmax())
                changed = True
        if not changed:
            break
    return labels


def automatic_labels(
    points: FloatArray, masks: Mask, scores: FloatArray, config: Algorithm1Config
) -> Index:
    """Steps 3-8 on candidate masks: points (n,3); masks (p,3,n) bool; scores (p,3).

    Returns (n,) int labels >= 0 over the points (not renumbered).
    """
    best, best_scores = best_of_three(masks, scores)
    order = order_by_score(best_scores)
    sorted_masks = best[order]
    cluster = nms_clusters(sorted_masks, config.tau_nms)
    reps = stable_clusters(cluster, config.drop_clusters_up_to)
    kept = merge_by_box_iou(reps, mask_boxes(points, sorted_masks[reps]), config.box_iou_merge)
    chosen = recover_masks(sorted_masks, kept, config.tau_recover)
    labels = paint_by_area(sorted_masks, chosen)
    labels = fill_unlabelled(labels, points)
    return absorb_fragments(labels, points, config.min_part_points)


def outward_normals(cloud: PointCloud) -> FloatArray:
    """The cloud's unit normals, or estimated outward ones when it has none (or broken ones)."""
    if cloud.normals is not None:
        length = np.linalg.norm(cloud.normals, axis=1)
        if np.all(np.isfinite(length)) and np.all(length > 1e-12):
            return np.asarray(cloud.normals / length[:, None], dtype=np.float64)
    from worker.pipeline.normals import estimate_normals  # open3d: only when needed

    return estimate_normals(cloud.points)


class Algorithm1Segmenter:
    """P3-SAM's automatic segmentation over a mask decoder (see the module doc). The decoder
    holds the last cloud's state, so one instance serves one ``segment`` call at a time."""

    def __init__(self, config: Algorithm1Config, decoder: MaskDecoder | None = None) -> None:
        self.config = config
        self.decoder: MaskDecoder = decoder or GeometricMaskDecoder(config.decoder)

    def segment(self, cloud: PointCloud, seed: int) -> IntArray:
        """Labels : (n,) int64 in 0..k-1, every label used, label 0 the largest part."""
        cfg = self.config
        n = len(cloud)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        points = np.asarray(cloud.points, dtype=np.float64)
        if n < 2 * cfg.min_part_points or np.ptp(points, axis=0).max() <= 0.0:
            return np.zeros(n, dtype=np.int64)
        normals = outward_normals(cloud)
        unit = normalize_points(points)

        work_idx = farthest_point_indices(unit, cfg.work_points, seed)
        work = unit[work_idx]
        self.decoder.prepare(work, normals[work_idx])
        prompts = farthest_point_indices(work, cfg.n_prompts, seed + 1)
        masks, scores = self.decoder.masks(prompts)
        labels = automatic_labels(work, masks, scores, cfg)

        if len(work_idx) < n:
            _, nearest = cKDTree(work).query(unit)
            labels = labels[nearest]
        return relabel_by_size(labels)
