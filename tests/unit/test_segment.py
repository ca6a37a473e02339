"""Segmenters: the convex decomposition separates legs from seats; labels follow the protocol."""

from __future__ import annotations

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
    sample_surface,
    table,
    table_boxes,
)
from worker.pipeline.sampling import farthest_point_indices
from worker.pipeline.segment import SEGMENTERS, ConvexConfig
from worker.pipeline.segment.convex import (
    ConvexSegmenter,
    best_sweep_cut,
    concavity,
    relabel_by_size,
)
from worker.pipeline.types import MeshData, PointCloud


@pytest.fixture(scope="module")
def convex() -> ConvexSegmenter:
    segmenter = SEGMENTERS.get("convex").build({})
    assert isinstance(segmenter, ConvexSegmenter)
    return segmenter


@pytest.fixture(scope="module")
def chair_cloud() -> PointCloud:
    return sample_surface(chair(0), 8192, seed=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chair_legs_are_parts_apart_from_the_seat(convex: ConvexSegmenter, seed: int) -> None:
    cloud = sample_surface(chair(seed), 8192, seed=seed)
    labels = convex.segment(cloud, seed=0)
    assert_valid_labels(labels, len(cloud))
    assert labels.max() + 1 > 1

    boxes = chair_boxes(seed)
    seat_label, _ = majority(labels[in_box(cloud.points, boxes["seat"])])
    leg_labels = []
    for name in ("leg0", "leg1", "leg2", "leg3"):
        leg_label, share = majority(labels[in_box(cloud.points, boxes[name])])
        assert share >= 0.9, f"{name}: only {share:.0%} of its points share a label"
        assert leg_label != seat_label, f"{name} is in the seat's part"
        leg_labels.append(leg_label)
    assert len(set(leg_labels)) == 4, "each leg is a part of its own"


def test_table_legs_are_parts_apart_from_the_top(convex: ConvexSegmenter) -> None:
    cloud = sample_surface(table(0), 8192, seed=0)
    labels = convex.segment(cloud, seed=0)
    assert_valid_labels(labels, len(cloud))
    boxes = table_boxes(0)
    top_label, top_share = majority(labels[in_box(cloud.points, boxes["top"])])
    assert top_share >= 0.9
    for name in ("leg0", "leg1", "leg2", "leg3"):
        leg_label, share = majority(labels[in_box(cloud.points, boxes[name])])
        assert share >= 0.9 and leg_label != top_label


def test_same_seed_same_labels(convex: ConvexSegmenter, chair_cloud: PointCloud) -> None:
    first = convex.segment(chair_cloud, seed=7)
    second = SEGMENTERS.get("convex").build({}).segment(chair_cloud, seed=7)
    np.testing.assert_array_equal(first, second)


def test_whole_gives_one_label(chair_cloud: PointCloud) -> None:
    labels = SEGMENTERS.get("whole").build({}).segment(chair_cloud, seed=0)
    assert labels.shape == (len(chair_cloud),)
    assert np.all(labels == 0)


def test_separated_boxes_are_pure_parts(convex: ConvexSegmenter) -> None:
    boxes: list[Box] = [((0.0, 0.0, 0.0), (1.0, 0.5, 0.3)), ((1.4, 0.0, 0.0), (2.0, 0.6, 0.6))]
    surface = box_union_surface(boxes)
    mesh = MeshData(np.asarray(surface.vertices, float), np.asarray(surface.faces, np.int64))
    cloud = sample_surface(mesh, 6000, seed=3)
    labels = convex.segment(cloud, seed=0)
    assert_valid_labels(labels, len(cloud))
    assert labels.max() + 1 == 2, "two convex boxes are two parts, no more"
    found = []
    for box in boxes:
        inside = labels[in_box(cloud.points, box)]
        assert len(np.unique(inside)) == 1, "a box is split or shares points with the other"
        found.append(int(inside[0]))
    assert found[0] != found[1]


def test_works_without_normals(convex: ConvexSegmenter, chair_cloud: PointCloud) -> None:
    labels = convex.segment(PointCloud(chair_cloud.points), seed=0)
    assert_valid_labels(labels, len(chair_cloud))
    assert labels.max() + 1 > 1


def test_registry_builds_with_config() -> None:
    spec = SEGMENTERS.get("convex")
    built = spec.build({"max_parts": 3, "work_points": 1024})
    assert isinstance(built, ConvexSegmenter)
    assert built.config == ConvexConfig(max_parts=3, work_points=1024)
    with pytest.raises(InvalidRequest):
        spec.build({"max_parts": 0})
    with pytest.raises(InvalidRequest):
        spec.build({"no_such_field": 1})
    # read as JSON, strictly: lax validation took true as 1 and "3" as 3
    for wrong in (True, "3", 3.5):
        with pytest.raises(InvalidRequest, match="max_parts: Input should be a valid integer"):
            spec.parse_config({"max_parts": wrong})
    assert spec.parse_config({"max_parts": 3}) == ConvexConfig(max_parts=3)
    assert spec.parse_config({"max_parts": 3.0}) == ConvexConfig(max_parts=3)  # JSON's 3


def test_max_parts_is_respected(chair_cloud: PointCloud) -> None:
    labels = ConvexSegmenter(ConvexConfig(max_parts=3)).segment(chair_cloud, seed=0)
    assert_valid_labels(labels, len(chair_cloud))
    assert labels.max() + 1 <= 3


def test_tiny_and_empty_clouds_are_one_part(convex: ConvexSegmenter) -> None:
    rng = np.random.default_rng(0)
    small = PointCloud(rng.random((40, 3)))
    assert np.all(convex.segment(small, seed=0) == 0)
    assert convex.segment(PointCloud(np.zeros((0, 3))), seed=0).shape == (0,)
    same = PointCloud(np.ones((500, 3)))
    assert np.all(convex.segment(same, seed=0) == 0)


def test_relabel_by_size_orders_labels() -> None:
    labels = np.array([5, 5, 2, 9, 9, 9, 2, 5, 9], dtype=np.int64)
    np.testing.assert_array_equal(relabel_by_size(labels), [1, 1, 2, 0, 0, 0, 2, 1, 0])


def test_farthest_point_sampling_is_seeded_and_distinct() -> None:
    points = np.random.default_rng(1).random((2000, 3))
    a = farthest_point_indices(points, 300, seed=4)
    np.testing.assert_array_equal(a, farthest_point_indices(points, 300, seed=4))
    assert len(np.unique(a)) == 300
    np.testing.assert_array_equal(farthest_point_indices(points, 5000, seed=0), np.arange(2000))


def test_sweep_cut_separates_two_cliques() -> None:
    # Two 20-node cliques joined by a single edge: the only sensible cut is that edge.
    n = 40
    dense = np.zeros((n, n))
    dense[:20, :20] = 1.0
    dense[20:, 20:] = 1.0
    np.fill_diagonal(dense, 0.0)
    dense[19, 20] = dense[20, 19] = 1.0
    graph = sp.csr_matrix(dense)
    # A noisy embedding that orders the cliques apart; thresholds inside a clique cut more.
    y = np.where(np.arange(n) < 20, -1.0, 1.0) + 0.3 * np.random.default_rng(0).random(n)
    side = best_sweep_cut(graph, y, min_side=5)
    assert side is not None
    assert len(np.unique(side[:20])) == 1 and len(np.unique(side[20:])) == 1
    assert side[0] != side[20]


def test_concavity_tells_a_box_from_an_l() -> None:
    def cloud_of(boxes: list[Box]) -> np.ndarray:
        surface = box_union_surface(boxes)
        mesh = MeshData(np.asarray(surface.vertices, float), np.asarray(surface.faces, np.int64))
        return sample_surface(mesh, 3000, seed=0).points

    from scipy.spatial import cKDTree

    box = cloud_of([((0.0, 0.0, 0.0), (1.0, 0.4, 0.2))])
    ell = cloud_of([((0.0, 0.0, 0.0), (1.0, 0.2, 0.2)), ((0.0, 0.0, 0.0), (0.2, 1.0, 0.2))])
    for pts, low in ((box, True), (ell, False)):
        diagonal = float(np.linalg.norm(np.ptp(pts, axis=0)))
        value = concavity(pts, cKDTree(pts), diagonal, np.random.default_rng(0))
        assert (value < 0.02) is low, value
