"""Mesh metrics against answers worked out by hand.

Sampling noise is part of every expected value here, not hidden in a loose tolerance. With
``n`` samples on a surface of area S the samples are (near enough) a Poisson process of
density ρ = n / S, so the distance R from a point of the surface to the nearest sample obeys
P(R > r) = exp(−πρr²). From a point at height h above a sampled plane the NN distance is
√(h² + R²), whose mean is

    g(h) = h + ∫_h^∞ exp(−πρ(s² − h²)) ds = h + erfcx(h√(πρ)) / (2√ρ),

so g(0) = 1 / (2√ρ) (the floor of a mesh against itself) and E[R²] = 1 / (πρ). Distances to
a sampled surface are never below the distances to the surface itself, which bounds the
F-scores from above.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy import integrate, special

from worker.pipeline.metrics import (
    DEFAULT_SAMPLES,
    MeshMetrics,
    chamfer_l1,
    chamfer_l2,
    edge_points,
    edge_variation,
    evaluate,
    f_score,
    hausdorff,
    normal_consistency,
    normalize_pair,
)
from worker.pipeline.sampling import sample_mesh
from worker.pipeline.types import MeshData

N = DEFAULT_SAMPLES
RHO_CUBE = N / 6.0  # samples per unit area on the unit cube


def _mesh(m: trimesh.Trimesh) -> MeshData:
    return MeshData(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))


def _cube(side: float = 1.0, shift: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> MeshData:
    box = trimesh.creation.box((side, side, side))
    return MeshData(np.asarray(box.vertices, float) + shift, np.asarray(box.faces, np.int64))


def _sphere(radius: float) -> MeshData:
    # 5120 faces: the chords sag at most ~1e-3 r inside the sphere, far below the tolerances.
    return _mesh(trimesh.creation.icosphere(subdivisions=4, radius=radius))


def _g(h: float, rho: float) -> float:
    """Mean NN distance from a point at height h above a plane sampled at density rho."""
    return h + float(special.erfcx(h * math.sqrt(math.pi * rho))) / (2.0 * math.sqrt(rho))


def _cube_samples(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    return sample_mesh(_cube(), N, np.random.default_rng(seed))


def _distance_to_cube_edges(p: np.ndarray) -> np.ndarray:
    """p : (n,3) on the surface of [-½,½]³ -> (n,): ½ − the second largest |coordinate|."""
    return 0.5 - np.sort(np.abs(p), axis=1)[:, 1]


# --- the formulas themselves, on point sets small enough to do in one's head -------------


def test_formulas_on_three_points() -> None:
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    # d(a→b) = [3]; d(b→a) = [3, 4]
    assert chamfer_l1(a, b) == pytest.approx(0.5 * (3 + 3.5))
    assert chamfer_l2(a, b) == pytest.approx(math.sqrt(0.5 * (9 + (9 + 16) / 2)))
    assert hausdorff(a, b) == pytest.approx(4.0)
    # P = 1 (3 < 3.5), R = 1/2 (only the 3) -> F = 2·½ / (3/2) = 2/3
    assert f_score(a, b, 3.5) == pytest.approx(2 / 3)
    assert f_score(a, b, 1.0) == 0.0  # P = R = 0
    na = np.array([[0.0, 0.0, 1.0]])
    nb = np.array([[0.0, 0.0, -1.0], [0.0, 0.6, 0.8]])
    # a→b: |(0,0,1)·(0,0,−1)| = 1; b→a: [1, 0.8] -> ½ (1 + 0.9)
    assert normal_consistency(a, na, b, nb) == pytest.approx(0.95)


def test_bad_inputs_fail_with_a_message() -> None:
    a = np.zeros((4, 3))
    with pytest.raises(ValueError, match="tau"):
        f_score(a, a, 0.0)
    with pytest.raises(ValueError, match=r"\(n,3\)"):
        chamfer_l1(np.zeros((4, 2)), a)
    with pytest.raises(ValueError, match="at least one"):
        hausdorff(np.zeros((0, 3)), a)
    with pytest.raises(ValueError, match="normals"):
        normal_consistency(a, np.zeros((3, 3)), a, a)
    point = MeshData(np.zeros((3, 3)), np.array([[0, 1, 2]], np.int64))
    with pytest.raises(ValueError, match="no extent"):
        normalize_pair(_cube(), point)


# --- a mesh against itself ---------------------------------------------------------------


def test_identical_samples_score_perfectly() -> None:
    p, n = _cube_samples()
    assert chamfer_l1(p, p) == 0.0
    assert chamfer_l2(p, p) == 0.0
    assert hausdorff(p, p) == 0.0
    assert f_score(p, p, 0.02) == 1.0
    assert normal_consistency(p, n, p, -n) == pytest.approx(1.0)  # flipped normals count


def test_cube_against_itself_sits_at_the_sampling_floor() -> None:
    m = evaluate(_cube(), _cube(), samples=N, seed=0)
    # Independent samplings: cd_l1 = g(0) = 1/(2√ρ) ≈ 0.00707, cd_l2 = √(1/(πρ)) ≈ 0.00798.
    # Near the 12 edges the NN may lie on the other face, a little closer: < 1% here.
    assert m.cd_l1 == pytest.approx(_g(0.0, RHO_CUBE), rel=0.03)
    assert m.cd_l2 == pytest.approx(math.sqrt(1 / (math.pi * RHO_CUBE)), rel=0.03)
    # A sample misses at τ with probability exp(−πρτ²): 0.0019 at 0.02, 7e-18 at 0.05.
    assert m.f_score_002 == pytest.approx(1 - math.exp(-math.pi * RHO_CUBE * 0.02**2), abs=0.001)
    assert m.f_score_005 == 1.0
    # Only a point whose NN lies across an edge (|dot| = 0) loses: a band of width ~1/√ρ.
    assert 0.98 < m.normal_consistency <= 1.0
    assert m.hausdorff < 0.05
    assert m.edge_cd < 0.02
    assert m.edge_f_score > 0.95
    assert m.faces == 12


# --- a cube against the same cube moved by d along x --------------------------------------


@pytest.mark.parametrize("d", [0.01, 0.03])
def test_shifted_cube_with_shared_samples(d: float) -> None:
    """pred samples = GT samples + d·x̂: every pred point has its own source at distance d."""
    b, nb = _cube_samples()
    a = b + np.array([d, 0.0, 0.0])
    # The pred x = ½ + d face is d from every GT point, and nothing is farther than d.
    assert hausdorff(a, b) == pytest.approx(d, abs=1e-12)
    tau = 0.02
    if d < tau:
        assert f_score(a, b, tau) == 1.0
    else:
        # Continuum, per direction (symmetric): the outer x-face (1/6 of the points) is d > τ
        # away; the inner x-face is within τ only in its rim |y| or |z| > ½ − τ, a fraction
        # 4τ − 4τ²; the four side faces are on the GT plane except a strip of width d hanging
        # past the GT's end, of which the first τ is within τ: a fraction 1 − d + τ.
        # Sampling: an on-plane point misses with probability exp(−πρτ²) ≈ 0.002.
        p = (4 * tau - 4 * tau**2 + 4 * (1 - d + tau)) / 6
        assert f_score(a, b, tau) == pytest.approx(p, abs=0.01)
    assert f_score(a, b, 0.05) == 1.0
    # Normals unchanged by a translation. A point can find its NN on a perpendicular face
    # only in the side-face strips past the other cube's end (4 faces × width d) and the inner
    # x-face's rim (width ≤ d along 4 sides): ≤ 8d/6 of the points per direction, plus the
    # ~1% whose sampled NN lies across an edge anyway.
    assert normal_consistency(a, nb, b, nb) > 1 - 4 * d / 3 - 0.01


def test_shifted_cube_chamfer_matches_the_sampled_plane_formula() -> None:
    d = 0.01
    m = evaluate(_cube(shift=(d, 0.0, 0.0)), _cube(), samples=N, seed=1)
    # Per direction: the two x-faces (1/3 of the points) sit d from a sampled GT plane, mean
    # g(d); the four side faces lie on one, mean g(0). The strips of width d past the ends
    # (1% of the side faces) change this by < 0.5%. Expected ≈ 0.00814, against d/3 ≈ 0.0033
    # in the continuum: at this density the floor dominates.
    expected = _g(d, RHO_CUBE) / 3 + 2 * _g(0.0, RHO_CUBE) / 3
    assert m.cd_l1 == pytest.approx(expected, rel=0.03)
    # F@0.02 misses a sample with probability exp(−πρ(τ² − d²)) on the x-faces and
    # exp(−πρτ²) on the side faces.
    miss = math.exp(-math.pi * RHO_CUBE * (0.02**2 - d**2)) / 3
    miss += 2 * math.exp(-math.pi * RHO_CUBE * 0.02**2) / 3
    assert m.f_score_002 == pytest.approx(1 - miss, abs=0.002)
    # The x-faces are at least d from the GT surface, so from its samples too.
    assert m.hausdorff >= d
    assert m.cd_l1 > evaluate(_cube(), _cube(), samples=N, seed=1).cd_l1


def test_shifted_cube_edges_move_with_the_cube() -> None:
    d = 0.01
    b, nb = _cube_samples()
    a = b + np.array([d, 0.0, 0.0])
    eb, ea = edge_points(b, nb), edge_points(a, nb)
    np.testing.assert_array_equal(ea, eb)  # a translation changes no neighbourhood
    # Upper bound: each pred edge point has its own source d away, so the edge CD is ≤ d.
    # Lower bound: the 12 edges give 24 bands (one on each adjacent face) of about equal
    # counts; the 4 bands on the pred's outer x-face are ≥ d from every GT point, and
    # likewise the GT's 4 bands on x = −½ from every pred point: each direction's mean is
    # ≥ d·4/24 = d/6. d/8 leaves room for unequal band counts.
    ecd = chamfer_l1(a[ea], b[eb])
    assert d / 8 < ecd <= d + 1e-12
    assert f_score(a[ea], b[eb], 0.02) == 1.0


# --- a cube against the sphere inscribed in it ----------------------------------------------


def _sphere_cube_answers(r: float) -> dict[str, float]:
    """Continuum answers for a sphere of radius r ≤ ½ centred in the cube [-½,½]³.

    Sphere point r·u: its nearest cube point is on the face of the largest |u_i|, at
    ½ − r‖u‖∞, with normal e_i, so |dot| = ‖u‖∞. E‖u‖∞ over the sphere: project the cap where
    u_z is largest onto the plane z = 1, (a, b, 1)/ρ with ρ² = 1 + a² + b², dΩ = da db / ρ³,
    u_z = 1/ρ: E‖u‖∞ = 6/(4π) ∬_[−1,1]² ρ⁻⁴ da db. The inner integral over a is closed:
    ∫_{−1}^{1} da / (c² + a²)² = 1/(c²(c²+1)) + atan(1/c)/c³ with c² = 1 + b².
    Cube point q on the face z = ½: its nearest sphere point is r·q/|q|, at |q| − r, with
    |dot| = ½/|q|; averaged over the face (area 1, all six alike).
    """

    def inner(b: float) -> float:
        c2 = 1.0 + b * b
        c = math.sqrt(c2)
        return 1.0 / (c2 * (c2 + 1.0)) + math.atan(1.0 / c) / c**3

    e_inf = 6.0 / (4.0 * math.pi) * integrate.quad(inner, -1.0, 1.0)[0]
    e_q = integrate.dblquad(lambda y, x: math.sqrt(x * x + y * y + 0.25), -0.5, 0.5, -0.5, 0.5)[0]
    e_cos = integrate.dblquad(
        lambda y, x: 0.5 / math.sqrt(x * x + y * y + 0.25), -0.5, 0.5, -0.5, 0.5
    )[0]
    return {
        "sphere_to_cube": 0.5 - r * e_inf,
        "cube_to_sphere": e_q - r,
        "normal_consistency": 0.5 * (e_inf + e_cos),
        "hausdorff": math.sqrt(3) / 2 - r,  # a cube corner to the sphere
    }


def _inscribed_f(tau: float) -> float:
    """F at tau for the unit cube (GT) against its inscribed sphere (r = ½), continuum.

    Precision: sphere points with ½(1 − ‖u‖∞) < τ are six caps of height 2τ on the unit
    sphere, area 6·2π·2τ out of 4π (Archimedes): P = 6τ. Recall: cube points with
    |q| < ½ + τ are a disc x² + y² < τ + τ² on each face: R = π(τ + τ²).
    """
    p, r = 6 * tau, math.pi * (tau + tau**2)
    return 2 * p * r / (p + r)


def test_cube_against_its_inscribed_sphere() -> None:
    # GT a cube of side 2 and a sphere of radius 1: normalization brings them to side 1, r = ½.
    m = evaluate(_sphere(1.0), _cube(2.0), samples=N, seed=0)
    want = _sphere_cube_answers(0.5)
    # The corner itself is not sampled: the nearest sample lies ~0.008 from it, and moving
    # e along a face from the corner shortens the distance by e/√3.
    assert m.hausdorff == pytest.approx(want["hausdorff"], abs=0.008)
    assert m.hausdorff < want["hausdorff"] + 0.001
    # Sampling adds ≈ E[R²]/(2h) to each distance h, ~1e-4 at h ~ 0.1; near the six tangent
    # points h → 0 and the floor g(0) takes over, on a few % of the points.
    cd = 0.5 * (want["sphere_to_cube"] + want["cube_to_sphere"])  # ≈ 0.1129
    assert m.cd_l1 == pytest.approx(cd, rel=0.02)
    assert m.normal_consistency == pytest.approx(want["normal_consistency"], abs=0.005)
    # Noise only lengthens distances, so F is at most the continuum value (+ binomial noise
    # ~0.002); it shifts the threshold by ≈ E[R²]/(2τ) ≈ 0.0016 at τ = 0.02, ~10% of F.
    for got, tau in ((m.f_score_002, 0.02), (m.f_score_005, 0.05)):
        assert 0.85 * _inscribed_f(tau) < got < _inscribed_f(tau) + 0.004
    # A sphere has no edge points: no edge distance exists, and the one-sided F-score is 0.
    assert math.isnan(m.edge_cd)
    assert m.edge_f_score == 0.0


def test_smaller_sphere_moves_the_hausdorff_by_the_radius_change() -> None:
    r = 0.3
    m = evaluate(_sphere(r), _cube(), samples=N, seed=0)
    want = _sphere_cube_answers(r)
    # Corner to sphere √3/2 − r = 0.566; the sphere's farthest point from the cube, along an
    # axis... is only ½ − r = 0.2 from a face, so the corner wins.
    assert m.hausdorff == pytest.approx(want["hausdorff"], abs=0.008)
    assert m.cd_l1 == pytest.approx(
        0.5 * (want["sphere_to_cube"] + want["cube_to_sphere"]), rel=0.01
    )
    assert m.normal_consistency == pytest.approx(want["normal_consistency"], abs=0.005)
    # Every sphere point is ≥ ½ − r = 0.2 from the cube: nothing is within 0.05.
    assert m.f_score_002 == 0.0
    assert m.f_score_005 == 0.0


def test_two_spheres_have_no_edge_metrics() -> None:
    m = evaluate(_sphere(0.5), _sphere(0.5), samples=N, seed=0)
    assert math.isnan(m.edge_cd)
    assert math.isnan(m.edge_f_score)
    assert m.normal_consistency > 0.99


# --- normalization ---------------------------------------------------------------------------


def _hull(seed: int) -> MeshData:
    rng = np.random.default_rng(seed)
    return _mesh(trimesh.convex.convex_hull(rng.normal(size=(80, 3)) * [1.0, 0.7, 0.4]))


def test_normalize_pair_uses_the_gt_box_for_both() -> None:
    gt = MeshData(_cube().vertices * [4.0, 1.0, 2.0] + [10.0, -3.0, 7.0], _cube().faces)
    pred = _hull(0)
    pred_n, gt_n = normalize_pair(pred, gt)
    lo, hi = gt_n.vertices.min(axis=0), gt_n.vertices.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    np.testing.assert_allclose(hi - lo, [1.0, 0.25, 0.5], atol=1e-12)
    np.testing.assert_allclose(pred_n.vertices, (pred.vertices - [10.0, -3.0, 7.0]) / 4.0)
    np.testing.assert_array_equal(pred_n.faces, pred.faces)


def test_a_common_similarity_changes_no_metric() -> None:
    pred, gt = _hull(1), _cube(1.5)
    base = evaluate(pred, gt, samples=N, seed=3)

    def move(m: MeshData) -> MeshData:
        return MeshData(m.vertices * 3.7 + [-20.0, 5.0, 0.25], m.faces)

    moved = evaluate(move(pred), move(gt), samples=N, seed=3)
    for key, value in base.as_dict().items():
        assert moved.as_dict()[key] == pytest.approx(value, rel=1e-6, abs=1e-9, nan_ok=True), key
    # Without normalization the distances would have grown 3.7 times; moving only pred does
    # change them.
    assert evaluate(move(pred), gt, samples=N, seed=3).cd_l1 > 2 * base.cd_l1


# --- edge points ---------------------------------------------------------------------------


def test_cube_edge_points_lie_along_the_twelve_edges() -> None:
    p, n = _cube_samples()
    idx = edge_points(p, n)
    assert idx.dtype == np.int64
    dist = _distance_to_cube_edges(p[idx])
    assert np.mean(dist < 0.03) >= 0.9
    # A band of width w each side of each edge holds 12·2w / 6 of the points; k = 16 at this
    # density gives w ≈ 0.02, so ~8% — bounds that fail if it finds nothing or everything.
    assert 0.03 < len(idx) / len(p) < 0.15
    # Every one of the 12 edges is found: label an edge point by its two saturated axes.
    near = np.abs(p[idx]) > 0.5 - 0.03
    labels = {
        (tuple(np.flatnonzero(row)), tuple(np.sign(q[row])))
        for row, q in zip(near, p[idx], strict=True)
        if row.sum() == 2
    }
    assert len(labels) == 12
    # Far from the edges the faces are flat: no variation at all.
    flat = _distance_to_cube_edges(p) > 0.1
    assert np.all(edge_variation(p[flat], n[flat]) < 1e-12)


def test_a_sphere_has_no_edge_points() -> None:
    p, n = sample_mesh(_sphere(0.5), N, np.random.default_rng(0))
    assert len(edge_points(p, n)) <= 0.001 * len(p)
    # An icosahedron's creases (41.8°) pass: up to half the neighbours lie across one, and
    # ½(1 − cos 41.8°) = 0.127 > 0.1. Once subdivided twice (≤ 11.5° between faces) none do.
    for subdivisions, some in ((0, True), (2, False)):
        coarse = _mesh(trimesh.creation.icosphere(subdivisions, radius=0.5))
        q, nq = sample_mesh(coarse, N, np.random.default_rng(0))
        assert (len(edge_points(q, nq)) > 0.01 * len(q)) is some, subdivisions


# --- determinism -------------------------------------------------------------------------


def test_evaluate_is_deterministic_for_a_seed() -> None:
    pred, gt = _hull(2), _cube()
    first = evaluate(pred, gt, samples=5000, seed=7)
    again = evaluate(pred, gt, samples=5000, seed=7)
    np.testing.assert_equal(first.as_dict(), again.as_dict())  # nan-aware
    assert isinstance(first, MeshMetrics)
    other = evaluate(pred, gt, samples=5000, seed=8)
    assert other.cd_l1 != first.cd_l1
    assert other.cd_l1 == pytest.approx(first.cd_l1, rel=0.1)
    assert set(first.as_dict()) == {
        "cd_l1",
        "cd_l2",
        "hausdorff",
        "normal_consistency",
        "f_score_002",
        "f_score_005",
        "edge_cd",
        "edge_f_score",
        "faces",
    }
