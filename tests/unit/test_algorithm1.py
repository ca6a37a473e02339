"""Algorithm 1 (P3-SAM's automatic segmentation) step by step, its geometric decoder, and the
registered segmenter on the procedural chair, table and mug."""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.sparse as sp

from schemas.errors import InvalidRequest
from tests.unit.labels import assert_valid_labels, in_box, majority
from worker.pipeline.samples import (
    Box,
    box_union_surface,
    chair,
    chair_boxes,
    mug,
    sample_surface,
    table,
    table_boxes,
)
from worker.pipeline.segment import SEGMENTERS, Algorithm1Config, GeoDecoderConfig
from worker.pipeline.segment.algorithm1 import (
    Algorithm1Segmenter,
    absorb_fragments,
    automatic_labels,
    best_of_three,
    box_iou,
    fill_unlabelled,
    mask_boxes,
    mask_iou,
    merge_by_box_iou,
    nms_clusters,
    normalize_points,
    order_by_score,
    paint_by_area,
    recover_masks,
    stable_clusters,
)
from worker.pipeline.segment.geodecoder import (
    GeometricMaskDecoder,
    boundary_crease_scores,
    grow_regions,
    nonconvexity,
    violation_matrix,
)
from worker.pipeline.types import MeshData, PointCloud


def _masks(rows: list[str]) -> np.ndarray:
    """Masks from strings of 0/1, one string a mask."""
    return np.array([[c == "1" for c in row] for row in rows], dtype=bool)


def _line(n: int) -> np.ndarray:
    """n points on the x axis, one unit apart: (n,3)."""
    return np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])


# --- the steps, on hand-made inputs ------------------------------------------------------


def test_normalize_points_centres_the_box_and_scales_its_largest_half_extent() -> None:
    points = np.array([[0.0, 0.0, 0.0], [4.0, 2.0, 1.0], [1.0, 1.0, 1.0]])
    unit = normalize_points(points)
    np.testing.assert_allclose(unit.min(axis=0), [-1.0, -0.5, -0.25])
    np.testing.assert_allclose(unit.max(axis=0), [1.0, 0.5, 0.25])
    np.testing.assert_allclose(normalize_points(np.ones((3, 3))), np.zeros((3, 3)))


def test_best_of_three_takes_the_highest_score_first_on_ties() -> None:
    masks = np.zeros((2, 3, 4), dtype=bool)
    masks[0, 1, 0] = True
    masks[1, 0, 3] = True
    scores = np.array([[0.1, 0.9, 0.5], [0.7, 0.2, 0.7]])
    best, best_scores = best_of_three(masks, scores)
    np.testing.assert_array_equal(best, [[True, False, False, False], [False, False, False, True]])
    np.testing.assert_allclose(best_scores, [0.9, 0.7])


def test_order_by_score_is_descending_and_stable() -> None:
    np.testing.assert_array_equal(order_by_score(np.array([0.2, 0.9, 0.2, 0.5])), [1, 3, 0, 2])


def test_mask_iou_known_values() -> None:
    a = _masks(["1100", "0000"])
    b = _masks(["1110", "0011", "0000"])
    np.testing.assert_allclose(mask_iou(a, b), [[2 / 3, 0.0, 0.0], [0.0, 0.0, 0.0]])


def test_nms_joins_the_first_representative_above_tau() -> None:
    # 0 and 1 agree on 9 of 10 points (IoU 0.9, not above 0.9); 2 agrees with 0 on all.
    masks = _masks(["1111111111", "1111111110", "1111111111", "0000000001", "1111111110"])
    np.testing.assert_array_equal(nms_clusters(masks, 0.9), [0, 1, 0, 3, 1])
    np.testing.assert_array_equal(nms_clusters(masks, 0.85), [0, 0, 0, 3, 0])


def test_clusters_of_at_most_two_masks_are_dropped() -> None:
    cluster = np.array([0, 0, 2, 0, 2, 5, 6, 6, 6, 6])
    np.testing.assert_array_equal(stable_clusters(cluster, 2), [0, 6])
    np.testing.assert_array_equal(stable_clusters(cluster, 0), [0, 2, 5, 6])


def test_box_iou_by_volume_and_flat_boxes_count_zero() -> None:
    unit = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    shifted = unit + np.array([0.5, 0.0, 0.0])
    flat = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]]])
    np.testing.assert_allclose(box_iou(unit, shifted), [[0.5 / 1.5]])
    np.testing.assert_allclose(box_iou(unit, unit), [[1.0]])
    np.testing.assert_allclose(box_iou(flat, flat), [[0.0]])


def test_mask_boxes_bound_each_masks_points() -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-1.0, 5.0, 0.0]])
    boxes = mask_boxes(points, _masks(["110", "001", "000"]))
    np.testing.assert_allclose(boxes[0], [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    np.testing.assert_allclose(boxes[1], [[-1.0, 5.0, 0.0], [-1.0, 5.0, 0.0]])
    assert np.all(np.isinf(boxes[2]))


def test_merge_by_box_iou_keeps_the_better_of_overlapping_clusters() -> None:
    cube = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    shift = np.array([1.0, 0.0, 0.0])
    boxes = np.stack([cube, cube + 5.0, cube + 0.1 * shift, cube + 0.5 * shift])
    reps = np.array([3, 7, 8, 9])
    # The third box overlaps the first by 0.9/1.1, the fourth by 0.5/1.5 only.
    np.testing.assert_array_equal(merge_by_box_iou(reps, boxes, 0.5), [3, 7, 9])


def test_recovery_takes_masks_that_are_mostly_unassigned_best_first() -> None:
    masks = _masks(
        [
            "1111100000",  # kept
            "0000111100",  # 3 of 4 unassigned (0.75 > 0.7): recovered
            "0000011111",  # 2 of 5 still unassigned after that (0.4): not
            "0000000011",  # all unassigned: recovered
            "0000000000",  # empty: never
        ]
    )
    np.testing.assert_array_equal(recover_masks(masks, np.array([0]), 0.7), [0, 1, 3])


def test_paint_by_area_lets_small_masks_over_large_ones() -> None:
    masks = _masks(["11111100", "00110000", "11000000"])
    labels = paint_by_area(masks, np.array([0, 1, 2]))
    np.testing.assert_array_equal(labels, [2, 2, 1, 1, 0, 0, -1, -1])


def test_fill_unlabelled_takes_the_nearest_labelled_point() -> None:
    labels = np.array([0, -1, -1, 1, -1, -1])
    np.testing.assert_array_equal(fill_unlabelled(labels, _line(6)), [0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(fill_unlabelled(np.full(3, -1), _line(3)), [0, 0, 0])


def test_absorb_fragments_folds_small_pieces_into_their_neighbour() -> None:
    labels = np.array([0] * 20 + [1] * 3 + [0] * 20 + [2] * 20)
    out = absorb_fragments(labels, _line(63), min_points=5)
    np.testing.assert_array_equal(out, [0] * 43 + [2] * 20)


class _HalvesDecoder:
    """A stand-in decoder: prompts left of x = 0 see the left half, others the right half,
    as their second candidate; the other candidates are worse and empty."""

    def prepare(self, points: np.ndarray, normals: np.ndarray) -> None:
        self.left = points[:, 0] < 0.0

    def masks(self, prompts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = np.zeros((len(prompts), 3, len(self.left)), dtype=bool)
        for i, p in enumerate(prompts):
            out[i, 1] = self.left if self.left[p] else ~self.left
        scores = np.tile([0.1, 0.8, 0.2], (len(prompts), 1))
        return out, scores


def test_automatic_labels_and_the_segmenter_run_any_decoder() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-1.0, 1.0, size=(600, 3))
    points[:, 0] = np.where(points[:, 0] < 0.0, -1.0, 1.0) * (0.5 + np.abs(points[:, 0]) / 2)
    decoder = _HalvesDecoder()
    decoder.prepare(points, points)
    masks, scores = decoder.masks(np.arange(0, 600, 20))
    labels = automatic_labels(points, masks, scores, Algorithm1Config())
    assert len(np.unique(labels)) == 2
    assert len(np.unique(labels[points[:, 0] < 0])) == 1

    config = Algorithm1Config(work_points=256, n_prompts=16)
    segmenter = Algorithm1Segmenter(config, decoder=_HalvesDecoder())
    labels = segmenter.segment(PointCloud(points, np.tile([0.0, 0.0, 1.0], (600, 1))), seed=0)
    assert_valid_labels(labels, 600)
    for side in (points[:, 0] < 0, points[:, 0] >= 0):
        assert len(np.unique(labels[side])) == 1
    assert labels[points[:, 0] < 0][0] != labels[points[:, 0] >= 0][0]


# --- the geometric decoder ---------------------------------------------------------------


def test_violation_matrix_is_zero_on_a_plane_and_positive_across_a_concave_crease() -> None:
    up = np.array([0.0, 0.0, 1.0])
    # A floor point, a wall point standing on it (normal -x, facing the floor's far side).
    points = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 1.0]])
    normals = np.array([up, up, [-1.0, 0.0, 0.0]])
    v = violation_matrix(points, normals)
    np.testing.assert_allclose(v, v.T)
    assert v[0, 1] == pytest.approx(0.0)
    assert v[0, 2] == pytest.approx(3.0)  # the floor point lies 3 in front of the wall
    assert v[1, 2] == pytest.approx(1.0)
    # Points on a sphere with outward normals: every pair is convex.
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(50, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    assert violation_matrix(sphere, sphere).max() <= 1e-6


def test_boundary_crease_scores_average_the_edges_leaving_a_mask() -> None:
    rows, cols = np.array([0, 1, 2]), np.array([1, 2, 3])
    strength = np.array([1.0, 0.0, 0.5])
    masks = _masks(["1000", "1100", "1111"])
    np.testing.assert_allclose(boundary_crease_scores(masks, rows, cols, strength), [1, 0, 1])
    masks = _masks(["0100"])  # leaves by edges 0 and 1
    np.testing.assert_allclose(boundary_crease_scores(masks, rows, cols, strength), [0.5])


def test_nonconvexity_is_zero_on_a_convex_patch_and_positive_across_a_crease() -> None:
    v = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=np.float32)
    masks = _masks(["110", "111"])
    out = nonconvexity(masks, v, scale=1.0, sample=np.arange(3))
    assert out[0] == 0.0
    assert out[1] == pytest.approx(2 / 9)  # pairs (0,2) and (2,0) of 9, each clipped to 1


def _cloud_of(boxes: list[Box], n: int, seed: int = 0) -> PointCloud:
    surface = box_union_surface(boxes)
    mesh = MeshData(np.asarray(surface.vertices, float), np.asarray(surface.faces, np.int64))
    return sample_surface(mesh, n, seed=seed)


def test_regions_grown_from_a_post_stop_at_the_slab_it_stands_on() -> None:
    slab: Box = ((0.0, 0.0, 0.0), (1.0, 1.0, 0.1))
    post: Box = ((0.45, 0.45, 0.1), (0.55, 0.55, 0.6))
    cloud = _cloud_of([slab, post], 3000)
    assert cloud.normals is not None
    decoder = GeometricMaskDecoder(GeoDecoderConfig())
    decoder.prepare(cloud.points, cloud.normals)
    on_post = in_box(cloud.points, post) & (cloud.points[:, 2] > 0.3)
    on_slab = in_box(cloud.points, slab) & (cloud.points[:, 2] < 0.1 - 1e-6)
    prompts = np.array([np.flatnonzero(on_post)[0], np.flatnonzero(on_slab)[0]])
    masks, scores = decoder.masks(prompts)
    assert masks.shape == (2, 3, len(cloud)) and scores.shape == (2, 3)
    assert np.all((scores >= 0.0) & (scores <= 1.0))
    # Nested: each candidate contains the tighter one.
    assert np.all(masks[:, 0] <= masks[:, 1]) and np.all(masks[:, 1] <= masks[:, 2])
    best = masks[np.arange(2), scores.argmax(axis=1)]
    post_points = in_box(cloud.points, post)
    assert best[0][post_points].mean() > 0.95, "the post's mask covers the post"
    assert best[0][~post_points].mean() < 0.02, "and stays off the slab"
    assert best[1][on_slab].mean() > 0.95 and best[1][post_points].mean() < 0.1


def test_grow_regions_never_takes_a_conflicting_point() -> None:
    # A path 0-1-2-3 where 3 conflicts with 0: growth from 0 stops at 2, from 3 at 1.
    adjacency = sp.csr_matrix(np.eye(4, k=1) + np.eye(4, k=-1))
    violation = np.zeros((4, 4), dtype=np.float32)
    violation[0, 3] = violation[3, 0] = 1.0
    grown = grow_regions(adjacency, violation, _line(4), np.array([0, 3]), (0.5, 2.0))
    np.testing.assert_array_equal(grown[:, 0], _masks(["1110", "0111"]))
    np.testing.assert_array_equal(grown[:, 1], _masks(["1111", "1111"]))


def test_decoder_needs_prepare_first() -> None:
    with pytest.raises(RuntimeError, match="prepare"):
        GeometricMaskDecoder(GeoDecoderConfig()).masks(np.array([0]))


# --- the registered segmenter ------------------------------------------------------------


@pytest.fixture(scope="module")
def algorithm1() -> Algorithm1Segmenter:
    segmenter = SEGMENTERS.get("algorithm1").build({})
    assert isinstance(segmenter, Algorithm1Segmenter)
    return segmenter


@pytest.fixture(scope="module")
def chair_cloud() -> PointCloud:
    return sample_surface(chair(0), 8192, seed=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chair_legs_are_parts_apart_from_the_seat(
    algorithm1: Algorithm1Segmenter, seed: int
) -> None:
    cloud = sample_surface(chair(seed), 8192, seed=seed)
    start = time.perf_counter()
    labels = algorithm1.segment(cloud, seed=0)
    seconds = time.perf_counter() - start
    print(f"algorithm1 on chair({seed}), {len(cloud)} points: {seconds:.2f} s")
    assert seconds < 5.0
    assert_valid_labels(labels, len(cloud))
    boxes = chair_boxes(seed)
    seat_label, seat_share = majority(labels[in_box(cloud.points, boxes["seat"])])
    assert seat_share >= 0.8
    legs = []
    for name in ("leg0", "leg1", "leg2", "leg3"):
        leg_label, share = majority(labels[in_box(cloud.points, boxes[name])])
        assert share >= 0.9, f"{name}: only {share:.0%} of its points share a label"
        assert leg_label != seat_label, f"{name} is in the seat's part"
        legs.append(leg_label)
    assert len(set(legs)) == 4, "each leg is a part of its own"


def test_table_legs_are_parts_apart_from_the_top(algorithm1: Algorithm1Segmenter) -> None:
    cloud = sample_surface(table(0), 8192, seed=0)
    start = time.perf_counter()
    labels = algorithm1.segment(cloud, seed=0)
    print(f"algorithm1 on table(0), {len(cloud)} points: {time.perf_counter() - start:.2f} s")
    assert_valid_labels(labels, len(cloud))
    boxes = table_boxes(0)
    top_label, top_share = majority(labels[in_box(cloud.points, boxes["top"])])
    assert top_share >= 0.9
    legs = []
    for name in ("leg0", "leg1", "leg2", "leg3"):
        leg_label, share = majority(labels[in_box(cloud.points, boxes[name])])
        assert share >= 0.9 and leg_label != top_label
        legs.append(leg_label)
    assert len(set(legs)) == 4


def test_mug_handle_is_apart_from_the_body(algorithm1: Algorithm1Segmenter) -> None:
    cloud = sample_surface(mug(0), 8192, seed=0)
    labels = algorithm1.segment(cloud, seed=0)
    assert_valid_labels(labels, len(cloud))
    # The body's radius is at most 0.048: points farther out are on the handle.
    handle = np.hypot(cloud.points[:, 0], cloud.points[:, 1]) > 0.0485
    body_label, body_share = majority(labels[~handle])
    assert body_share >= 0.95
    assert np.mean(labels[handle] != body_label) >= 0.9


def test_same_seed_same_labels(algorithm1: Algorithm1Segmenter, chair_cloud: PointCloud) -> None:
    first = algorithm1.segment(chair_cloud, seed=7)
    second = SEGMENTERS.get("algorithm1").build({}).segment(chair_cloud, seed=7)
    np.testing.assert_array_equal(first, second)


def test_separated_boxes_are_two_pure_parts(algorithm1: Algorithm1Segmenter) -> None:
    boxes: list[Box] = [((0.0, 0.0, 0.0), (1.0, 0.5, 0.3)), ((1.4, 0.0, 0.0), (2.0, 0.6, 0.6))]
    cloud = _cloud_of(boxes, 6000, seed=3)
    labels = algorithm1.segment(cloud, seed=0)
    assert_valid_labels(labels, len(cloud))
    assert labels.max() + 1 == 2
    found = [np.unique(labels[in_box(cloud.points, box)]) for box in boxes]
    assert all(len(f) == 1 for f in found) and found[0][0] != found[1][0]


def test_works_without_normals(algorithm1: Algorithm1Segmenter) -> None:
    cloud = sample_surface(table(0), 4096, seed=0)
    labels = algorithm1.segment(PointCloud(cloud.points), seed=0)
    assert_valid_labels(labels, len(cloud))
    assert labels.max() + 1 > 1


def test_tiny_and_empty_clouds_are_one_part(algorithm1: Algorithm1Segmenter) -> None:
    assert algorithm1.segment(PointCloud(np.zeros((0, 3))), seed=0).shape == (0,)
    rng = np.random.default_rng(0)
    small = rng.random((20, 3))
    assert np.all(algorithm1.segment(PointCloud(small, small), seed=0) == 0)
    same = np.ones((500, 3))
    assert np.all(algorithm1.segment(PointCloud(same, same), seed=0) == 0)


def test_registry_spec_and_config_validation() -> None:
    spec = SEGMENTERS.get("algorithm1")
    assert spec.needs.normals is True
    built = spec.build({"n_prompts": 64, "decoder": {"tolerance_loose": 0.1}})
    assert isinstance(built, Algorithm1Segmenter)
    assert built.config.n_prompts == 64
    assert built.config.decoder.tolerances == (0.005, 0.02, 0.1)
    assert GeoDecoderConfig(tolerance_tight=0.3, tolerance_loose=0.1).tolerances == (
        0.02,
        0.1,
        0.3,
    )
    for bad in ({"tau_nms": 0.0}, {"no_such_field": 1}, {"decoder": {"neighbours": 1}}):
        with pytest.raises(InvalidRequest):
            spec.build(bad)
