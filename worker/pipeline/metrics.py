"""Mesh quality metrics, as the Mesh RAG paper's supplementary defines them.

A prediction is scored against its ground truth (GT) after both are moved by the one
similarity that takes the GT's axis-aligned box to centre 0, longest side 1
(:func:`normalize_pair`); distances below are in those units. Each surface is then sampled,
area-weighted with face normals (:func:`~worker.pipeline.retrieve.sample_mesh`), ``samples``
points each from independent seeded streams, and, with ``d(x→Y)`` the distance from x to its
nearest neighbour (NN) in Y:

* ``cd_l1``   = ½ (mean d(A→B) + mean d(B→A))
* ``cd_l2``   = √(½ (mean d²(A→B) + mean d²(B→A)))  — root of the mean squared distance, so it
  is a length like ``cd_l1`` (not the squared-distance sum some papers report)
* ``hausdorff`` = max(max d(A→B), max d(B→A))
* ``normal_consistency`` = ½ (mean |n_a · n_NN(a)| + mean |n_b · n_NN(b)|); |·| because mesh
  normals may be flipped
* ``f_score(τ)``: precision P = fraction of A with d(a→B) < τ, recall R = fraction of B with
  d(b→A) < τ, F = 2PR / (P + R), 0 when P = R = 0; τ = 0.02 and 0.05
* edge metrics: ``cd_l1`` and ``f_score(0.02)`` restricted to the edge points of each sample
  set (:func:`edge_points`).

Sampling sets a floor: two independent samplings of the same surface of area S at density
ρ = samples / S have mean NN distance ≈ 1 / (2√ρ) (a planar Poisson process), so a mesh scored
against itself gives ``cd_l1`` ≈ 0.007 for a unit cube at the default 30 000 samples, not 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import FloatArray, IntArray, MeshData

__all__ = [
    "DEFAULT_SAMPLES",
    "EDGE_K",
    "EDGE_THRESHOLD",
    "MeshMetrics",
    "chamfer_l1",
    "chamfer_l2",
    "edge_points",
    "edge_variation",
    "evaluate",
    "f_score",
    "hausdorff",
    "normal_consistency",
    "normalize_pair",
    "psnr",
    "ssim",
]

# 30k points a surface keeps one evaluate() of two ~10k-face meshes near 0.2 s on 2 cores.
DEFAULT_SAMPLES = 30_000
# Edge points: more than 10% normal variation among the 16 nearest neighbours. A 90° crease
# then marks a band about 0.6 neighbourhood radii wide each side (≈ 0.02 at 30k samples on a
# unit cube). A single crease under ~37° never passes (at most half the neighbours lie across
# it, so the variation is ≤ (1 − cos θ) / 2); a vertex where several such faces meet can, so
# a smooth surface needs faces within ~10° of each other (an icosphere subdivided twice) to
# show none.
EDGE_K = 16
EDGE_THRESHOLD = 0.1
EDGE_TAU = 0.02


def _check_points(name: str, points: FloatArray) -> None:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be (n,3), got {points.shape}")


def _check_nonempty(name: str, points: FloatArray) -> None:
    _check_points(name, points)
    if len(points) == 0:
        raise ValueError(f"{name} must hold at least one point")


def normalize_pair(pred: MeshData, gt: MeshData) -> tuple[MeshData, MeshData]:
    """Move both meshes by the similarity taking GT's axis-aligned box to centre 0, longest side 1.

    The same translation and uniform scale is applied to ``pred``, so its pose and size
    relative to GT are kept. Meta is carried over unchanged.
    """
    if len(gt.vertices) == 0:
        raise ValueError("gt has no vertices to normalize by")
    lo, hi = gt.vertices.min(axis=0), gt.vertices.max(axis=0)
    size = float(np.max(hi - lo))
    if not np.isfinite(size) or size <= 0.0:
        raise ValueError(f"gt's bounding box has no extent to normalize by (longest side {size})")
    centre = (lo + hi) / 2.0

    def move(mesh: MeshData) -> MeshData:
        return MeshData((mesh.vertices - centre) / size, mesh.faces, dict(mesh.meta))

    return move(pred), move(gt)


def _nn(source: FloatArray, target: FloatArray) -> tuple[FloatArray, IntArray]:
    """For each source point, (distance, index) of its nearest target point: ((m,), (m,))."""
    dist, idx = cKDTree(target).query(source, k=1)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


def _cd_l1(d_ab: FloatArray, d_ba: FloatArray) -> float:
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def _cd_l2(d_ab: FloatArray, d_ba: FloatArray) -> float:
    return float(np.sqrt(0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2))))


def _hausdorff(d_ab: FloatArray, d_ba: FloatArray) -> float:
    return max(float(d_ab.max()), float(d_ba.max()))


def _f_score(d_ab: FloatArray, d_ba: FloatArray, tau: float) -> float:
    precision = float(np.mean(d_ab < tau))
    recall = float(np.mean(d_ba < tau))
    if precision + recall == 0.0:
        return 0.0
    return 2.0 * precision * recall / (precision + recall)


def _abs_dot(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.abs(np.einsum("ij,ij->i", u, v))


def chamfer_l1(a: FloatArray, b: FloatArray) -> float:
    """a : (n,3) float, b : (m,3) float -> ½ (mean d(a→b) + mean d(b→a))."""
    _check_nonempty("a", a)
    _check_nonempty("b", b)
    return _cd_l1(_nn(a, b)[0], _nn(b, a)[0])


def chamfer_l2(a: FloatArray, b: FloatArray) -> float:
    """a : (n,3) float, b : (m,3) float -> √(½ (mean d²(a→b) + mean d²(b→a)))."""
    _check_nonempty("a", a)
    _check_nonempty("b", b)
    return _cd_l2(_nn(a, b)[0], _nn(b, a)[0])


def hausdorff(a: FloatArray, b: FloatArray) -> float:
    """a : (n,3) float, b : (m,3) float -> max(max d(a→b), max d(b→a))."""
    _check_nonempty("a", a)
    _check_nonempty("b", b)
    return _hausdorff(_nn(a, b)[0], _nn(b, a)[0])


def normal_consistency(a: FloatArray, na: FloatArray, b: FloatArray, nb: FloatArray) -> float:
    """a, na : (n,3) float; b, nb : (m,3) float (unit normals) -> value in [0, 1].

    ½ (mean over a of |na · nb[NN_b(a)]| + mean over b of |nb · na[NN_a(b)]|).
    """
    _check_nonempty("a", a)
    _check_nonempty("b", b)
    if na.shape != a.shape or nb.shape != b.shape:
        raise ValueError(
            f"normals must match points: {na.shape} vs {a.shape}, {nb.shape} vs {b.shape}"
        )
    i_ab, i_ba = _nn(a, b)[1], _nn(b, a)[1]
    return 0.5 * (float(_abs_dot(na, nb[i_ab]).mean()) + float(_abs_dot(nb, na[i_ba]).mean()))


def f_score(a: FloatArray, b: FloatArray, tau: float) -> float:
    """a (prediction) : (n,3) float, b (reference) : (m,3) float -> F-score at distance ``tau``.

    precision = fraction of a with d(a→b) < tau, recall = fraction of b with d(b→a) < tau,
    F = 2PR / (P + R), and 0 when both are 0.
    """
    if tau <= 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    _check_nonempty("a", a)
    _check_nonempty("b", b)
    return _f_score(_nn(a, b)[0], _nn(b, a)[0], tau)


def _edge_variation(tree: cKDTree, points: FloatArray, normals: FloatArray, k: int) -> FloatArray:
    k_eff = min(k, len(points) - 1)
    if k_eff < 1:
        return np.zeros(len(points))
    # k + 1 because the nearest neighbour of each point is the point itself.
    _, idx = tree.query(points, k=k_eff + 1)
    dots = np.abs(np.einsum("ij,ikj->ik", normals, normals[idx[:, 1:]]))
    return np.asarray(1.0 - dots.mean(axis=1), dtype=np.float64)


def edge_variation(points: FloatArray, normals: FloatArray, k: int = EDGE_K) -> FloatArray:
    """points, normals : (n,3) float -> (n,) float in [0, 1].

    1 − mean |n_i · n_j| over the point's ``k`` nearest other points j: 0 on a flat patch,
    ≈ f (1 − cos θ) where a fraction f of the neighbours lies across a crease of angle θ.
    """
    _check_points("points", points)
    if normals.shape != points.shape:
        raise ValueError(f"normals must match points {points.shape}, got {normals.shape}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if len(points) == 0:
        return np.zeros(0)
    return _edge_variation(cKDTree(points), points, normals, k)


def edge_points(
    points: FloatArray,
    normals: FloatArray,
    k: int = EDGE_K,
    threshold: float = EDGE_THRESHOLD,
) -> IntArray:
    """points, normals : (n,3) float -> (e,) int64 indices of the edge points.

    An edge point's :func:`edge_variation` exceeds ``threshold``. The neighbourhood is the k
    nearest samples, so the band found around a crease narrows as the sampling gets denser.
    """
    return np.flatnonzero(edge_variation(points, normals, k) > threshold).astype(np.int64)


@dataclass(frozen=True)
class MeshMetrics:
    """Scores of a prediction against its GT, in GT-normalized units (see the module doc).

    ``edge_cd`` is nan when either mesh has no edge points (no distance exists);
    ``edge_f_score`` is nan when neither has any and 0 when only one has (recall or precision
    is then 0). ``faces`` is the prediction's face count.
    """

    cd_l1: float
    cd_l2: float
    hausdorff: float
    normal_consistency: float
    f_score_002: float
    f_score_005: float
    edge_cd: float
    edge_f_score: float
    faces: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def evaluate(
    pred: MeshData,
    gt: MeshData,
    *,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    edge_k: int = EDGE_K,
    edge_threshold: float = EDGE_THRESHOLD,
) -> MeshMetrics:
    """Score ``pred`` against ``gt`` after :func:`normalize_pair`; seeded, so repeatable.

    Both surfaces are sampled with ``samples`` points from two independent streams of
    ``seed``, so a mesh scored against itself shows the sampling floor, not exactly 0.
    """
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}")
    pred_n, gt_n = normalize_pair(pred, gt)
    rng_pred, rng_gt = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    a, na = sample_mesh(pred_n, samples, rng_pred)
    b, nb = sample_mesh(gt_n, samples, rng_gt)
    tree_a, tree_b = cKDTree(a), cKDTree(b)
    d_ab, i_ab = tree_b.query(a, k=1)
    d_ba, i_ba = tree_a.query(b, k=1)

    edge_a = np.flatnonzero(_edge_variation(tree_a, a, na, edge_k) > edge_threshold)
    edge_b = np.flatnonzero(_edge_variation(tree_b, b, nb, edge_k) > edge_threshold)
    if len(edge_a) and len(edge_b):
        ed_ab, _ = _nn(a[edge_a], b[edge_b])
        ed_ba, _ = _nn(b[edge_b], a[edge_a])
        edge_cd, edge_f = _cd_l1(ed_ab, ed_ba), _f_score(ed_ab, ed_ba, EDGE_TAU)
    else:
        edge_cd = float("nan")
        edge_f = 0.0 if len(edge_a) or len(edge_b) else float("nan")

    return MeshMetrics(
        cd_l1=_cd_l1(d_ab, d_ba),
        cd_l2=_cd_l2(d_ab, d_ba),
        hausdorff=_hausdorff(d_ab, d_ba),
        normal_consistency=0.5
        * (float(_abs_dot(na, nb[i_ab]).mean()) + float(_abs_dot(nb, na[i_ba]).mean())),
        f_score_002=_f_score(d_ab, d_ba, 0.02),
        f_score_005=_f_score(d_ab, d_ba, 0.05),
        edge_cd=edge_cd,
        edge_f_score=edge_f,
        faces=pred.n_faces,
    )


# -- image metrics --------------------------------------------------------------------------

#: SSIM's Gaussian window (Wang et al. 2004): σ = 1.5 pixels, 11 × 11 taps
SSIM_SIGMA = 1.5
SSIM_WINDOW = 11
SSIM_K1 = 0.01
SSIM_K2 = 0.03


def _check_images(a: np.ndarray, b: np.ndarray) -> tuple[FloatArray, FloatArray]:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images must have the same shape, got {a.shape} and {b.shape}")
    if a.ndim not in (2, 3) or a.size == 0:
        raise ValueError(f"images must be non-empty (h,w) or (h,w,c), got {a.shape}")
    return a, b


def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """a, b : (h,w) or (h,w,c) float -> 10 log10(data_range² / MSE) in dB; inf when equal."""
    a, b = _check_images(a, b)
    if data_range <= 0:
        raise ValueError(f"data_range must be > 0, got {data_range}")
    mse = float(np.mean((a - b) ** 2))
    if mse == 0.0:
        return float("inf")
    return float(10.0 * np.log10(data_range**2 / mse))


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 1.0) -> float:
    """a, b : (h,w) or (h,w,c) float -> mean structural similarity (Wang et al. 2004).

    Local means, variances and covariance under a Gaussian window (σ 1.5, 11 taps,
    per channel), C1 = (K1·L)², C2 = (K2·L)² with K1 0.01, K2 0.03, L = ``data_range``;
    the SSIM map is averaged over all pixels and channels. 1 for identical images.
    Pixels within half a window of the border see a reflected image.
    """
    a, b = _check_images(a, b)
    if data_range <= 0:
        raise ValueError(f"data_range must be > 0, got {data_range}")
    if a.ndim == 2:
        a, b = a[:, :, None], b[:, :, None]
    # truncate so that the filter has SSIM_WINDOW taps: radius = truncate·σ = 5
    truncate = (SSIM_WINDOW // 2) / SSIM_SIGMA
    sigma = (SSIM_SIGMA, SSIM_SIGMA, 0.0)  # no blur across channels

    def blur(x: FloatArray) -> FloatArray:
        return np.asarray(gaussian_filter(x, sigma, mode="reflect", truncate=truncate))

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    den = (mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)
    return float(np.mean(num / den))
