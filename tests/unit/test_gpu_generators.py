"""The autoregressive generators (MeshAnything V2, BPT) on CPU, with stand-in networks.

A scripted stand-in has the networks' ``generate`` interface and returns token rows built
here from known triangles, so normalization, batching, EOS handling, decoding, the frame
mapping and per-part failures are checked exactly; tiny seeded :class:`CloudToTokens` cover
the real network, its checkpoints and the registry. No weights, no GPU.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import trimesh

from worker.pipeline.generate import (
    GENERATORS,
    BptConfig,
    MeshAnythingConfig,
    PartOutcome,
    bpt,
    meshanything,
)
from worker.pipeline.generate.autoregressive import (
    AFTER_END,
    NONFINITE_TOKEN,
    CloudToTokens,
    ModelUnavailable,
    PartRejected,
    TokenMeshGenerator,
    assemble_faces,
    filter_logits,
    model_input,
    resample_indices,
    save_checkpoint,
    tokens_before_eos,
)
from worker.pipeline.samples import sample_surface
from worker.pipeline.types import MeshData, PointCloud

Script = Callable[[int, np.ndarray], list[int]]


class ScriptedNetwork:
    """Stand-in network: row ``i`` (counted over all calls) is ``script(i, its input)``."""

    def __init__(
        self, script: Script, fail: Callable[[int, list[int]], bool] | None = None
    ) -> None:
        self.script = script
        self.fail = fail
        self.calls: list[dict[str, Any]] = []
        self.rows = 0

    def generate(
        self,
        points: torch.Tensor,
        *,
        max_new_tokens: int,
        temperature: float,
        top_k: int,
        top_p: float,
        seeds: Sequence[int],
    ) -> torch.Tensor:
        self.calls.append(
            {"shape": tuple(points.shape), "dtype": points.dtype, "seeds": list(seeds)}
        )
        if self.fail is not None and self.fail(points.shape[0], list(seeds)):
            raise RuntimeError("CUDA out of memory (simulated)")
        rows = []
        for p in points.numpy():
            rows.append(list(self.script(self.rows, p))[:max_new_tokens])
            self.rows += 1
        out = torch.full((len(rows), max(1, *map(len, rows))), AFTER_END, dtype=torch.long)
        for i, row in enumerate(rows):
            out[i, : len(row)] = torch.tensor(row, dtype=torch.long)
        return out


def fixed(rows: list[list[int]]) -> Script:
    return lambda i, _: rows[i]


# -- token builders: each triangle its own patch ---------------------------------------------


def ma_row(triangles: np.ndarray, eos: bool = True) -> list[int]:
    """(f,3,3) grid cells -> BOS, AMT tokens (one patch per triangle), EOS."""
    row = [meshanything.BOS]
    for k, tri in enumerate(np.asarray(triangles, dtype=np.int64)):
        if k:
            row.append(meshanything.SEPARATOR)
        row.extend(int(c) + meshanything.COORD_BASE for c in tri.reshape(-1))
    return [*row, meshanything.EOS] if eos else row


def bpt_row(triangles: np.ndarray, eos: bool = True) -> list[int]:
    """(f,3,3) grid cells -> BPT tokens (one patch per triangle, centre = first corner), EOS."""
    row: list[int] = []
    for k, tri in enumerate(np.asarray(triangles, dtype=np.int64)):
        block, offset = bpt.split_cell(tri[0])
        row += [block + bpt.SPECIAL_BASE if k else block, offset]
        current = block
        for cell in tri[1:]:
            block, offset = bpt.split_cell(cell)
            row += [offset] if block == current else [block, offset]
            current = block
    return [*row, bpt.EOS] if eos else row


def box_triangles(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    box = trimesh.creation.box(bounds=np.array([lo, hi]))
    return np.asarray(box.vertices)[np.asarray(box.faces)]


def ma_box(_: int, points: np.ndarray) -> list[int]:
    """Encode the box of the model's input points, in MeshAnything's output frame."""
    xyz = points[:, :3].astype(np.float64)
    tri = box_triangles(xyz.min(axis=0), xyz.max(axis=0)) / (2 * meshanything.INPUT_SCALE)
    return ma_row(meshanything.quantize(tri))


def bpt_box(_: int, points: np.ndarray) -> list[int]:
    xyz = points[:, :3].astype(np.float64)
    return bpt_row(bpt.quantize(box_triangles(xyz.min(axis=0), xyz.max(axis=0))))


# -- parts ------------------------------------------------------------------------------------


def box_part(lo: tuple[float, ...], hi: tuple[float, ...], n: int, seed: int = 0) -> PointCloud:
    box = trimesh.creation.box(bounds=np.array([lo, hi], dtype=float))
    mesh = MeshData(np.asarray(box.vertices, float), np.asarray(box.faces, np.int64))
    return sample_surface(mesh, n, seed)


PARTS = [
    box_part((1.0, 2.0, 3.0), (5.0, 4.0, 4.0), 50),
    box_part((-3.0, 0.0, 0.0), (-1.0, 3.0, 0.5), 3000, seed=1),
    box_part((0.0, 0.0, 0.0), (0.2, 0.2, 0.9), 10_000, seed=2),
]

GENERATOR_CLASSES: dict[str, tuple[type[TokenMeshGenerator], Any, Script]] = {
    "meshanything_v2": (meshanything.MeshAnythingGenerator, MeshAnythingConfig, ma_box),
    "bpt": (bpt.BptGenerator, BptConfig, bpt_box),
}


def make(name: str, script: Script, **config: Any) -> tuple[TokenMeshGenerator, ScriptedNetwork]:
    cls, config_cls, _ = GENERATOR_CLASSES[name]
    network = ScriptedNetwork(script)
    return cls(config_cls(device="cpu", weights=None, **config), network=network), network


def mesh_of(outcome: PartOutcome) -> MeshData:
    assert outcome.ok and outcome.mesh is not None, outcome.error
    return outcome.mesh


def to_world(mesh: MeshData) -> np.ndarray:
    m = mesh.meta
    return mesh.vertices * m["scale"] + np.array([m["center_x"], m["center_y"], m["center_z"]])


# -- normalization and resampling -------------------------------------------------------------


@pytest.mark.parametrize(("scale", "count"), [(0.9995, 8192), (0.95, 4096)])
def test_normalization_centres_the_box_and_scales_the_largest_coordinate(
    scale: float, count: int
) -> None:
    corners = np.array([[x, y, z] for x in (1.0, 5.0) for y in (2.0, 4.0) for z in (3.0, 4.0)])
    normals = corners - corners.mean(axis=0)
    part = PointCloud(corners, normals * 3.0)  # not unit: they get renormalized
    data, frame = model_input(part, count, scale, seed=0)
    assert data.shape == (count, 6) and data.dtype == np.float32
    np.testing.assert_allclose(frame.centre, [3.0, 3.0, 3.5])
    assert frame.half_extent == 2.0
    xyz = data[:, :3].astype(np.float64)
    # x spans the whole range; y and z keep their proportions (4:2:1 extents)
    np.testing.assert_allclose(xyz.min(axis=0), [-scale, -scale / 2, -scale / 4], atol=1e-6)
    np.testing.assert_allclose(xyz.max(axis=0), [scale, scale / 2, scale / 4], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(data[:, 3:], axis=1), 1.0, atol=1e-6)
    assert np.all(np.sum(xyz * data[:, 3:], axis=1) > 0)  # normals keep their direction


def test_bpt_longest_side_spans_minus_to_plus_095() -> None:
    part = PARTS[2]  # 0.2 x 0.2 x 0.9, more points than BPT takes
    data, frame = model_input(part, bpt.POINTS, bpt.INPUT_SCALE, seed=3)
    extent = data[:, :3].max(axis=0) - data[:, :3].min(axis=0)
    assert extent.max() == pytest.approx(1.9, abs=1e-6)
    assert np.abs(data[:, 2]).max() == pytest.approx(0.95, abs=1e-6)
    np.testing.assert_allclose(data[:, :3].max(axis=0), -data[:, :3].min(axis=0), atol=1e-6)
    assert frame.half_extent == pytest.approx(0.45, rel=1e-2)


def test_resampling_is_seeded_and_fits_the_model_count() -> None:
    few = resample_indices(50, 8192, seed=0)
    assert len(few) == 8192 and set(few[:50]) == set(range(50)) and few.max() < 50
    many = resample_indices(10_000, 4096, seed=0)
    assert len(np.unique(many)) == 4096 and many.max() < 10_000
    np.testing.assert_array_equal(many, resample_indices(10_000, 4096, seed=0))
    assert not np.array_equal(many, resample_indices(10_000, 4096, seed=1))
    for part in PARTS:
        assert model_input(part, 8192, 0.9995, 0)[0].shape == (8192, 6)
        assert model_input(part, 4096, 0.95, 0)[0].shape == (4096, 6)


@pytest.mark.parametrize(
    ("part", "message"),
    [
        (PointCloud(np.zeros((0, 3)), np.zeros((0, 3))), "no points"),
        (PointCloud(np.ones((5, 3))), "no normals"),
        (PointCloud(np.full((5, 3), np.nan), np.ones((5, 3))), "non-finite"),
        (PointCloud(np.ones((5, 3)), np.ones((5, 3))), "coincide"),
        (PointCloud(np.eye(3), np.zeros((3, 3))), "normals"),
    ],
)
def test_parts_the_model_cannot_take_are_rejected(part: PointCloud, message: str) -> None:
    with pytest.raises(PartRejected, match=message):
        model_input(part, 8192, 0.9995, 0)


# -- batching ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["meshanything_v2", "bpt"])
def test_parts_of_different_sizes_go_through_one_network_call(name: str) -> None:
    generator, network = make(name, GENERATOR_CLASSES[name][2])
    outcomes = generator.generate(PARTS, seeds=[7, 3, 9])
    count = generator.points_per_part
    assert [c["shape"] for c in network.calls] == [(3, count, 6)]
    assert network.calls[0]["dtype"] == torch.float32 and network.calls[0]["seeds"] == [7, 3, 9]
    assert all(o.ok for o in outcomes)


def test_batch_size_splits_network_calls() -> None:
    generator, network = make("meshanything_v2", ma_box, batch_size=2)
    outcomes = generator.generate(PARTS, seeds=[0, 1, 2])
    assert [c["shape"][0] for c in network.calls] == [2, 1]
    assert [c["seeds"] for c in network.calls] == [[0, 1], [2]]
    assert all(o.ok for o in outcomes)


def test_a_failing_batch_is_retried_part_by_part() -> None:
    cls, config_cls, script = GENERATOR_CLASSES["bpt"]
    # the whole batch "runs out of memory", and so does part 1 on its own (seed 11)
    network = ScriptedNetwork(script, fail=lambda rows, seeds: rows > 1 or seeds == [11])
    generator = cls(config_cls(device="cpu", weights=None), network=network)
    outcomes = generator.generate(PARTS, seeds=[10, 11, 12])
    assert [c["shape"][0] for c in network.calls] == [3, 1, 1, 1]
    assert [c["seeds"] for c in network.calls] == [[10, 11, 12], [10], [11], [12]]
    assert [o.ok for o in outcomes] == [True, False, True]
    assert outcomes[1].error is not None and "out of memory" in outcomes[1].error


# -- EOS and per-row failures -----------------------------------------------------------------


TRIANGLE = np.array([[[0, 0, 0], [64, 0, 0], [0, 64, 0]]])


@pytest.mark.parametrize(
    ("name", "row"), [("meshanything_v2", ma_row(TRIANGLE)), ("bpt", bpt_row(TRIANGLE))]
)
def test_tokens_after_eos_are_ignored(name: str, row: list[int]) -> None:
    garbage = [5, 5, 5, 9999, -7]
    generator, _ = make(name, fixed([row + garbage, row]))
    first, second = generator.generate(PARTS[:2], seeds=[0, 1])
    np.testing.assert_array_equal(mesh_of(first).vertices, mesh_of(second).vertices)
    assert mesh_of(first).n_faces == 1 and mesh_of(first).meta["tokens"] == len(row) - 1 - (
        name == "meshanything_v2"
    )


@pytest.mark.parametrize(("name", "encode"), [("meshanything_v2", ma_row), ("bpt", bpt_row)])
def test_missing_eos_fails_only_that_row(name: str, encode: Callable[..., list[int]]) -> None:
    generator, _ = make(name, fixed([encode(TRIANGLE), encode(TRIANGLE, eos=False)]))
    good, cut = generator.generate(PARTS[:2], seeds=[0, 1])
    assert good.ok
    assert cut.mesh is None and cut.error is not None and "no end-of-sequence" in cut.error


def test_eos_beyond_max_new_tokens_is_a_cut_off_mesh() -> None:
    row = ma_row(np.repeat(TRIANGLE, 3, axis=0))  # 1 + 29 + 1 tokens
    generator, _ = make("meshanything_v2", fixed([row, row]), max_new_tokens=16)
    outcomes = generator.generate(PARTS[:2], seeds=[0, 1])
    assert all(
        o.error is not None and "no end-of-sequence token within 16 tokens" in o.error
        for o in outcomes
    )


def test_each_row_fails_alone() -> None:
    collinear = np.array([[[0, 0, 0], [10, 10, 10], [20, 20, 20]]])
    rows = [
        ma_row(TRIANGLE),
        [meshanything.BOS, meshanything.EOS],  # empty
        [meshanything.BOS, 3, 4, NONFINITE_TOKEN],  # the network went NaN
        [meshanything.BOS, 3, 500, meshanything.EOS],  # outside the vocabulary
        ma_row(collinear),  # nothing but a degenerate face
        ma_row(TRIANGLE),
    ]
    nan_part = PointCloud(np.full((10, 3), np.nan), np.ones((10, 3)))
    parts = [PARTS[0]] * 3 + [nan_part] + [PARTS[1]] * 3
    generator, network = make("meshanything_v2", fixed(rows))
    outcomes = generator.generate(parts, seeds=range(len(parts)))
    assert [c["shape"][0] for c in network.calls] == [6]  # the NaN part never reaches it
    assert [o.ok for o in outcomes] == [True, False, False, False, False, False, True]
    errors = [o.error or "" for o in outcomes]
    for k, needle in [
        (1, "empty token sequence"),
        (2, "non-finite logits"),
        (3, "non-finite coordinates"),
        (4, "outside the vocabulary"),
        (5, "no valid faces"),
    ]:
        assert needle in errors[k], errors[k]


# -- decoding -----------------------------------------------------------------------------------


def coords(*cells: tuple[int, int, int]) -> list[int]:
    return [c + meshanything.COORD_BASE for cell in cells for c in cell]


def test_adjacent_tokens_decode_to_strips_and_patches() -> None:
    a, b, c, d = (0, 0, 0), (10, 0, 0), (0, 10, 0), (10, 10, 5)
    e, f, g = (100, 100, 100), (127, 100, 100), (100, 127, 100)
    content = np.array([*coords(a, b, c, d), meshanything.SEPARATOR, *coords(e, f, g)])
    decoded = meshanything.decode_adjacent(content)
    assert decoded.complete
    np.testing.assert_array_equal(decoded.corners, [[a, b, c], [b, c, d], [e, f, g]])


@pytest.mark.parametrize(
    "content",
    [
        [*coords((0, 0, 0), (1, 0, 0)), meshanything.SEPARATOR],  # a patch without a triangle
        [*coords((0, 0, 0), (1, 0, 0), (0, 1, 0)), 3, meshanything.SEPARATOR],  # partial vertex
        [*coords((0, 0, 0), (1, 0, 0), (0, 1, 0)), meshanything.PAD],  # upstream's end
    ],
)
def test_malformed_adjacent_tokens_stop_decoding(content: list[int]) -> None:
    tail = coords((5, 5, 5), (6, 5, 5), (5, 6, 5))
    decoded = meshanything.decode_adjacent(np.array(content + tail))
    assert not decoded.complete
    assert len(decoded.corners) == (1 if len(content) > 7 else 0)


def test_meshanything_decodes_a_hand_built_sequence_to_exact_triangles() -> None:
    a, b, c, d = (0, 0, 0), (64, 0, 0), (0, 64, 0), (64, 64, 127)
    row = [meshanything.BOS, *coords(a, b, c, d), meshanything.EOS]
    generator, _ = make("meshanything_v2", fixed([row]))
    mesh = mesh_of(generator.generate([PARTS[0]], seeds=[0])[0])
    # unit frame = 2 * (k/128 - 0.5)
    triangles = {tuple(map(tuple, np.round(mesh.vertices[f], 9))) for f in mesh.faces}
    unit = {p: tuple(2 * (np.array(p) / 128 - 0.5)) for p in (a, b, c, d)}
    expected = [{unit[a], unit[b], unit[c]}, {unit[b], unit[c], unit[d]}]
    assert sorted(map(sorted, (set(t) for t in triangles))) == sorted(map(sorted, expected))
    assert mesh.meta["complete"] == 1.0 and mesh.meta["tokens"] == 12


def test_bpt_cells_split_into_block_and_offset_tokens() -> None:
    rng = np.random.default_rng(0)
    for cell in rng.integers(0, 128, size=(200, 3)):
        block, offset = bpt.split_cell(cell)
        assert 0 <= block < bpt.BLOCKS and bpt.OFFSET_BASE <= offset < bpt.SPECIAL_BASE
        assert bpt.join_cell(block, offset) == tuple(cell)
    assert bpt.split_cell(np.array([127, 127, 127])) == (511, 4607)
    assert bpt.split_cell(np.array([16, 1, 2])) == (64, 512 + 1 * 16 + 2)


def test_bpt_tokens_decode_to_fans_around_patch_centres() -> None:
    centre, p1, p2, p3 = (64, 64, 64), (80, 64, 64), (64, 80, 64), (70, 70, 64)
    origin, q1, q2 = (0, 0, 0), (0, 0, 15), (0, 15, 0)
    content = np.array(
        [
            *(292, 512, 356, 512, 300, 512, 292, 2144),  # blocks (4,4,4),(5,4,4),(4,5,4)
            *(bpt.SPECIAL_BASE + 0, 512, 527, 752),  # a new patch, in block 0
        ]
    )
    decoded = bpt.decode_patches(content)
    assert decoded.complete
    np.testing.assert_array_equal(
        decoded.corners, [[centre, p1, p2], [centre, p2, p3], [origin, q1, q2]]
    )
    short = bpt.decode_patches(np.array([0, 512, 513, bpt.SPECIAL_BASE, 512, 513, 514]))
    assert not short.complete and len(short.corners) == 1


def test_bpt_decodes_a_hand_built_sequence_to_exact_triangles() -> None:
    generator, _ = make("bpt", fixed([[292, 512, 356, 512, 300, 512, bpt.EOS]]))
    mesh = mesh_of(generator.generate([PARTS[0]], seeds=[0])[0])
    cells = np.array([(64, 64, 64), (80, 64, 64), (64, 80, 64)])
    expected = ((cells + 0.5) / 128 * 2 - 1) / 0.95
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(expected, axis=0))
    assert mesh.n_faces == 1


def test_degenerate_and_repeated_faces_are_dropped() -> None:
    tri = np.array([[0, 0, 0], [9, 0, 0], [0, 9, 0]])
    corners = np.array([tri, tri[[2, 0, 1]], tri[[1, 0, 2]], [tri[0], tri[0], tri[1]]])
    corners = np.concatenate([corners, [[[0, 0, 0], [1, 1, 1], [5, 5, 5]]]])  # collinear
    mesh = assemble_faces(corners, face_budget=100)
    assert len(mesh.faces) == 1 and (mesh.degenerate, mesh.duplicate) == (2, 2)
    assert len(mesh.vertices) == 3


@pytest.mark.parametrize(("name", "encode"), [("meshanything_v2", ma_row), ("bpt", bpt_row)])
def test_face_budget_keeps_the_first_faces(name: str, encode: Callable[..., list[int]]) -> None:
    zigzag = np.array([[2 * i, 4 * (i % 2), 3 * (i % 3)] for i in range(14)])
    strip = np.stack([zigzag[:-2], zigzag[1:-1], zigzag[2:]], axis=1)  # 12 faces
    generator, _ = make(name, fixed([encode(strip)]), face_budget=5)
    mesh = mesh_of(generator.generate([PARTS[0]], seeds=[0])[0])
    assert mesh.n_faces == 5 and mesh.meta["faces_truncated"] == 7
    assert len(mesh.vertices) == 7  # the first five faces of the strip use seven vertices


# -- the frame mapping ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["meshanything_v2", "bpt"])
def test_a_known_mesh_maps_back_to_the_world_up_to_quantization(name: str) -> None:
    generator, _ = make(name, GENERATOR_CLASSES[name][2])
    parts = PARTS[:2]  # fewer points than either model takes: the box is the part's box
    for part, outcome in zip(parts, generator.generate(parts, seeds=[0, 1]), strict=True):
        mesh = mesh_of(outcome)
        world = to_world(mesh)
        lo, hi = part.points.min(axis=0), part.points.max(axis=0)
        # one grid cell in the unit frame: MeshAnything's 1/128 of [-0.5, 0.5] doubled,
        # BPT's half cell of [-1, 1] over 0.95
        cell = 2 / 128 if name == "meshanything_v2" else 1 / 128 / 0.95
        tol = cell * mesh.meta["scale"] + 1e-6
        np.testing.assert_allclose(world.min(axis=0), lo, atol=tol)
        np.testing.assert_allclose(world.max(axis=0), hi, atol=tol)
        assert mesh.n_faces == 12 and len(mesh.vertices) == 8
        solid = trimesh.Trimesh(world, mesh.faces, process=False)
        assert solid.is_watertight and solid.volume > 0  # rewound outward
        span = world.max(axis=0) - world.min(axis=0)
        assert solid.volume == pytest.approx(np.prod(span), rel=1e-9)  # a box, not a shard
        assert np.abs(mesh.vertices).max() <= 1.0 + cell


# -- the real network, checkpoints, loading ------------------------------------------------------


def tiny(name: str, **overrides: int | str) -> CloudToTokens:
    torch.manual_seed(0)
    module = meshanything if name == "meshanything_v2" else bpt
    shape: dict[str, int | str] = {
        "width": 32,
        "heads": 2,
        "encoder_layers": 1,
        "decoder_layers": 2,
        "latents": 8,
        "max_positions": 64,
    }
    shape.update(overrides)
    return CloudToTokens(module.architecture(**shape)).eval()


@pytest.mark.parametrize("name", ["meshanything_v2", "bpt"])
def test_cached_generation_matches_teacher_forcing(name: str) -> None:
    network = tiny(name)
    with torch.no_grad():
        network.head.bias[network.architecture.eos_token] = -1e4  # never ends: 12 full rows
    points = torch.from_numpy(np.stack([model_input(p, 256, 0.95, 0)[0] for p in PARTS]))
    tokens = network.generate(points, max_new_tokens=12)
    assert tokens.shape == (3, 12)
    with torch.no_grad():
        logits = network(points, tokens[:, :-1])
    assert logits.shape == (3, 12, network.architecture.vocab_size)
    torch.testing.assert_close(logits.argmax(dim=-1), tokens)

    def sample() -> torch.Tensor:
        return network.generate(
            points, max_new_tokens=12, temperature=1.0, top_k=20, seeds=[5, 6, 7]
        )

    torch.testing.assert_close(sample(), sample())


class RecordingNetwork:
    """Passes calls on to a network and keeps every row it returned, without its tail."""

    def __init__(self, network: CloudToTokens) -> None:
        self.network = network
        self.rows: list[list[int]] = []

    def generate(self, points: torch.Tensor, **options: Any) -> torch.Tensor:
        tokens = self.network.generate(points, **options)
        self.rows += [[t for t in row if t != AFTER_END] for row in tokens.tolist()]
        return tokens


def ends_early(name: str) -> CloudToTokens:
    """A tiny network whose sampled rows (top-k 50) end after a few tokens, not all alike."""
    network = tiny(name)
    with torch.no_grad():
        network.head.bias[bpt.EOS if name == "bpt" else meshanything.EOS] = 2.0
    return network


def test_a_sampled_row_does_not_depend_on_the_rows_batched_with_it() -> None:
    network = ends_early("bpt")
    points = torch.from_numpy(np.stack([model_input(p, 256, 0.95, 0)[0] for p in PARTS]))

    def sample(rows: torch.Tensor, seeds: list[int]) -> list[list[int]]:
        tokens = network.generate(rows, max_new_tokens=40, temperature=1.0, top_k=50, seeds=seeds)
        return [[t for t in row if t != AFTER_END] for row in tokens.tolist()]

    (alone,) = sample(points[1:2], [11])
    batched = sample(points, [3, 11, 4])
    assert batched[1] == alone
    assert len({len(row) for row in batched}) > 1  # rows ended at different steps
    assert sample(points[[2, 0, 1]], [4, 3, 11])[2] == alone  # nor on its position
    assert sample(points[1:2], [12])[0] != alone
    with pytest.raises(ValueError, match="2 seeds for a batch of 3 rows"):
        network.generate(points, max_new_tokens=4, seeds=[1, 2])


def test_a_part_gets_the_same_tokens_and_mesh_alone_and_in_a_batch() -> None:
    network = RecordingNetwork(ends_early("bpt"))
    config = BptConfig(device="cpu", weights=None, temperature=1.0, top_k=50, max_new_tokens=60)
    generator = bpt.BptGenerator(config, network=network)
    (alone,) = generator.generate([PARTS[1]], seeds=[11])
    batched = generator.generate(PARTS, seeds=[3, 11, 4])
    assert network.rows[0] == network.rows[2]
    mesh, same = mesh_of(alone), mesh_of(batched[1])
    np.testing.assert_array_equal(mesh.vertices, same.vertices)
    np.testing.assert_array_equal(mesh.faces, same.faces)
    assert mesh.meta == same.meta
    generator.generate([PARTS[1]], seeds=[12])
    assert network.rows[-1] != network.rows[0]


def test_the_generator_wants_one_seed_per_part() -> None:
    generator, network = make("bpt", bpt_box)
    with pytest.raises(ValueError, match="2 seeds for a batch of 3 parts"):
        generator.generate(PARTS, seeds=[0, 1])
    assert network.calls == []


def test_generation_stops_rows_at_eos_and_marks_nonfinite_rows() -> None:
    network = tiny("bpt")
    with torch.no_grad():
        network.head.bias.zero_()
        network.head.weight.zero_()
        network.head.bias[bpt.EOS] = 10.0  # every row ends at once
    points = torch.zeros(2, 32, 6)
    np.testing.assert_array_equal(network.generate(points, max_new_tokens=9), [[bpt.EOS]] * 2)
    with torch.no_grad():
        network.head.bias[0] = float("nan")
    np.testing.assert_array_equal(
        network.generate(points, max_new_tokens=9), [[NONFINITE_TOKEN]] * 2
    )


def test_filters_keep_the_best_tokens() -> None:
    logits = torch.tensor([[0.0, 3.0, 1.0, 2.0]])
    assert torch.isinf(filter_logits(logits, 2, 1.0)).tolist() == [[True, False, True, False]]
    # probabilities ~ (0.03, 0.64, 0.09, 0.24): the best two hold > 0.8
    assert torch.isinf(filter_logits(logits, 0, 0.8)).tolist() == [[True, False, True, False]]


@pytest.mark.parametrize("name", ["meshanything_v2", "bpt"])
def test_registry_builds_from_a_saved_checkpoint(name: str, tmp_path: Path) -> None:
    network = tiny(name)
    save_checkpoint(network, tmp_path / "model.pt")
    spec = GENERATORS.get(name)
    for weights in (tmp_path / "model.pt", tmp_path):  # a file, or a directory holding it
        generator = spec.build(
            {"weights": str(weights), "device": "cpu", "max_new_tokens": 24, "temperature": 1.0}
        )
        assert isinstance(generator, TokenMeshGenerator)
        loaded = generator.network
        assert isinstance(loaded, CloudToTokens)
        for key, value in network.state_dict().items():
            torch.testing.assert_close(loaded.state_dict()[key], value)
        outcomes = generator.generate(PARTS[:2], seeds=[0, 1])
        assert len(outcomes) == 2 and all(o.ok or o.error for o in outcomes)


def test_a_checkpoint_for_the_other_scheme_is_refused(tmp_path: Path) -> None:
    save_checkpoint(tiny("bpt"), tmp_path / "bpt.pt")
    with pytest.raises(ModelUnavailable, match="vocabulary of 5121"):
        GENERATORS.get("meshanything_v2").build(
            {"weights": str(tmp_path / "bpt.pt"), "device": "cpu"}
        )


@pytest.mark.parametrize(
    ("name", "env_var"),
    [("meshanything_v2", "MESHRAG_MESHANYTHING_WEIGHTS"), ("bpt", "MESHRAG_BPT_WEIGHTS")],
)
def test_missing_weights_say_what_to_set(
    name: str, env_var: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(env_var, raising=False)
    spec = GENERATORS.get(name)
    with pytest.raises(ModelUnavailable, match=f"no weights configured.*'weights'.*{env_var}"):
        spec.build({"device": "cpu"})
    with pytest.raises(ModelUnavailable, match=r"does not exist.*never downloaded"):
        spec.build({"device": "cpu", "weights": str(tmp_path / "nowhere.pt")})
    monkeypatch.setenv(env_var, str(tmp_path / "from-env.pt"))
    assert spec.parse_config({}).weights == tmp_path / "from-env.pt"  # type: ignore[attr-defined]
    with pytest.raises(ModelUnavailable, match=r"from-env\.pt does not exist"):
        spec.build({"device": "cpu"})


@pytest.mark.parametrize(
    ("name", "state", "needle"),
    [
        ("meshanything_v2", {"cond_head_proj.weight": torch.zeros(2)}, "buaacyw/MeshAnythingV2"),
        ("bpt", {"model": {"sos_token": torch.zeros(2)}}, "whaohan/bpt"),
        ("bpt", {"something.else": torch.zeros(2)}, "neither a meshrag checkpoint"),
    ],
)
def test_upstream_weights_without_upstream_code_say_so(
    name: str, state: dict[str, Any], needle: str, tmp_path: Path
) -> None:
    torch.save(state, tmp_path / "upstream.pt")
    with pytest.raises(ModelUnavailable, match=needle) as info:
        GENERATORS.get(name).build({"weights": str(tmp_path / "upstream.pt"), "device": "cpu"})
    if "neither" not in needle:
        assert "not installed" in str(info.value)


def test_safetensors_is_optional(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "safetensors", None)
    monkeypatch.setitem(sys.modules, "safetensors.torch", None)
    (tmp_path / "model.safetensors").write_bytes(b"\0" * 16)
    with pytest.raises(ModelUnavailable, match="safetensors package is not installed"):
        GENERATORS.get("bpt").build({"weights": str(tmp_path), "device": "cpu"})


def test_a_safetensors_file_is_told_by_its_bytes_not_its_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """MeshAnything V2's released ``350m.pth`` is safetensors data (upstream reads it with
    ``safetensors.torch.load_model``): read as such, not refused by torch.load."""
    import struct

    from worker.pipeline.generate.autoregressive import is_safetensors, read_checkpoint

    header = json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}).encode()
    header += b" " * (-len(header) % 8)
    released = tmp_path / "350m.pth"
    released.write_bytes(struct.pack("<Q", len(header)) + header + bytes(8))
    torch.save({"w": torch.zeros(2)}, tmp_path / "plain.pth")
    assert is_safetensors(released) and not is_safetensors(tmp_path / "plain.pth")
    monkeypatch.setitem(sys.modules, "safetensors", None)
    monkeypatch.setitem(sys.modules, "safetensors.torch", None)
    with pytest.raises(ModelUnavailable, match=r"350m\.pth holds safetensors data but the safe"):
        read_checkpoint(released)
    assert list(read_checkpoint(tmp_path / "plain.pth").state) == ["w"]


class LossScaler:  # what DeepSpeed pickles into a training checkpoint (a stand-in here)
    def __init__(self) -> None:
        self.cur_scale = 2.0**16


def test_a_checkpoint_pickling_training_objects_loads_its_tensors_and_runs_no_code(
    tmp_path: Path,
) -> None:
    """BPT's released file pickles DeepSpeed objects beside ``model`` (Hunyuan3D-2
    allowlists them to load it): their classes become inert stand-ins, scoped to the
    load, and the tensors load with weights_only=True; a refused torch global is still
    refused."""
    from worker.pipeline.generate.autoregressive import StandIn, read_checkpoint

    package = {"model": {"sos_token": torch.ones(4)}, "scaler": LossScaler(), "version": "1"}
    torch.save(package, tmp_path / "bpt-8-16-500m.pt")
    checkpoint = read_checkpoint(tmp_path / "bpt-8-16-500m.pt")
    assert list(checkpoint.state) == ["sos_token"]
    assert torch.equal(checkpoint.state["sos_token"], torch.ones(4))
    assert isinstance(checkpoint.extra["scaler"], StandIn)
    assert not hasattr(checkpoint.extra["scaler"], "cur_scale")  # nothing of it was kept
    with pytest.raises(Exception, match="was not an allowed global"):
        torch.load(tmp_path / "bpt-8-16-500m.pt", weights_only=True)  # the scope ended


def test_cuda_is_requested_by_default_and_its_absence_is_explained(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    save_checkpoint(tiny("meshanything_v2"), tmp_path / "model.pt")
    with pytest.raises(ModelUnavailable, match=r"CUDA is not available.*device: cpu"):
        GENERATORS.get("meshanything_v2").build({"weights": str(tmp_path / "model.pt")})


def test_configs_and_needs() -> None:
    ma = GENERATORS.get("meshanything_v2")
    config = ma.parse_config({"weights": "/w", "face_budget": 100})
    assert isinstance(config, MeshAnythingConfig)
    assert (config.device, config.batch_size, config.temperature) == ("cuda", 8, 0.0)
    assert config.weights == Path("/w") and config.max_new_tokens == 10_083
    assert MeshAnythingConfig().face_budget == 800 and BptConfig().temperature == 0.5
    assert (ma.needs.points, ma.needs.normals, ma.needs.device) == (8192, True, "gpu")
    assert GENERATORS.get("bpt").needs.points == 4096


def test_the_light_client_does_not_import_torch_for_these_plugins() -> None:
    code = (
        "import sys, json\n"
        "from worker.pipeline.generate import GENERATORS\n"
        "GENERATORS.get('meshanything_v2').parse_config({'device': 'cpu'})\n"
        "GENERATORS.get('bpt').parse_config({'weights': '/x'})\n"
        "print(json.dumps('torch' in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) is False


def test_content_before_eos_drops_a_leading_bos() -> None:
    row = np.array([0, 3, 4, 5, 1, 7])
    np.testing.assert_array_equal(tokens_before_eos(row, 1, 132, leading=(0,)), [3, 4, 5])


class SharedRngNetwork:
    """Like the upstream adapters: the whole batch is sampled from torch's global
    generator, seeded with the first row's seed. Rows are random tokens, recorded."""

    shares_rng = True

    def __init__(self) -> None:
        self.calls: list[int] = []  # rows per call
        self.rows: list[list[int]] = []

    def generate(self, points: torch.Tensor, **options: Any) -> torch.Tensor:
        torch.manual_seed(options["seeds"][0])
        tokens = torch.randint(0, bpt.EOS, (points.shape[0], 12))
        self.calls.append(points.shape[0])
        self.rows += tokens.tolist()
        return tokens


@pytest.mark.parametrize("isolate", [True, False])
def test_a_shared_generator_network_runs_sampled_rows_alone(isolate: bool) -> None:
    """With ``isolate_rows`` a part's sampled tokens are the same alone and in a batch
    (whatever cross-job batching puts beside it); without it (the default), one call per
    batch, as upstream runs."""
    network = SharedRngNetwork()
    config = BptConfig(
        device="cpu", weights=None, temperature=1.0, max_new_tokens=12, isolate_rows=isolate
    )
    generator = bpt.BptGenerator(config, network=network)
    generator.generate([PARTS[1]], seeds=[11])
    outcomes = generator.generate(PARTS, seeds=[3, 11, 4])
    assert len(outcomes) == 3
    alone, in_batch = network.rows[0], network.rows[2]
    if isolate:
        assert network.calls == [1, 1, 1, 1] and in_batch == alone
    else:
        assert network.calls == [1, 3] and in_batch != alone
    assert not BptConfig().isolate_rows  # batched unless asked


def test_an_isolated_row_that_fails_fails_alone_and_the_others_run_once() -> None:
    network = SharedRngNetwork()
    generate = network.generate

    def second_row_breaks(points: torch.Tensor, **options: Any) -> torch.Tensor:
        if options["seeds"] == [11]:
            network.calls.append(-1)
            raise RuntimeError("CUDA out of memory (simulated)")
        return generate(points, **options)

    network.generate = second_row_breaks  # type: ignore[method-assign]
    config = BptConfig(
        device="cpu", weights=None, temperature=1.0, max_new_tokens=12, isolate_rows=True
    )
    outcomes = bpt.BptGenerator(config, network=network).generate(PARTS, seeds=[3, 11, 4])
    assert network.calls == [1, -1, 1]  # each row once
    assert outcomes[1].error is not None and "out of memory" in outcomes[1].error


def test_greedy_rows_of_a_shared_generator_network_stay_batched() -> None:
    network = SharedRngNetwork()
    config = BptConfig(device="cpu", weights=None, temperature=0.0, max_new_tokens=12)
    bpt.BptGenerator(config, network=network).generate(PARTS, seeds=[3, 11, 4])
    assert network.calls == [3]


class HalfPrecisionMeshTransformer:
    """Samples as upstream BPT's ``MeshTransformer.generate`` does, in float16 (its CUDA
    dtype): logits filtered by ``filter_logits_fn``, divided by the temperature, softmax,
    multinomial; ``return_codes`` rows, -1 from the first EOS on."""

    def __init__(self, logits: torch.Tensor) -> None:
        self.logits = logits.half()  # (steps, vocab), the same for every row

    def generate(self, *, batch_size: int, temperature: float, filter_logits_fn: Any,
                 max_seq_len: int, **_: Any) -> torch.Tensor:  # fmt: skip
        rows = []
        for step in range(min(max_seq_len, len(self.logits))):
            logits = self.logits[step].expand(batch_size, -1)
            probs = torch.softmax(filter_logits_fn(logits) / temperature, dim=-1)
            rows.append(torch.multinomial(probs, 1))
        codes = torch.cat(rows, dim=1)
        ended = (codes == bpt.EOS).long().cumsum(dim=1) > 0
        return codes.masked_fill(ended, -1)


def test_greedy_bpt_picks_the_best_token_in_float16() -> None:
    """Temperature 0 used to run upstream at 1e-4: float16 logits over about 6.6 divided
    by it are inf, softmax gives NaN and every part failed. Now each step takes the best
    token, and a sampled temperature still samples."""
    steps = torch.full((4, bpt.EOS + 1), -20.0)
    best = [7, 300, 4000]
    for step, token in enumerate(best):
        steps[step, token] = 12.0  # far above 6.55: the overflow needed it
    steps[3, bpt.EOS] = 12.0
    upstream = bpt.UpstreamBpt(HalfPrecisionMeshTransformer(steps))
    points = torch.zeros(2, 8, 6)
    codes = upstream.generate(
        points, max_new_tokens=10, temperature=0.0, top_k=50, top_p=1.0, seeds=[1, 2]
    )
    assert codes.tolist() == [[*best, bpt.EOS]] * 2
    sampled = upstream.generate(
        points, max_new_tokens=10, temperature=0.5, top_k=50, top_p=1.0, seeds=[1, 2]
    )
    assert sampled.shape == (2, 4) and bool((sampled[:, :3] >= 0).all())


def test_an_upstream_state_may_omit_a_tied_parameter_and_nothing_else() -> None:
    """safetensors saves a tied tensor once (OPT's lm_head is its embedding); loading
    must accept that, as upstream's ``safetensors.torch.load_model`` does, and still
    refuse a state that does not fit."""
    from torch import nn

    from worker.pipeline.generate.autoregressive import load_state

    class Tied(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.embed = nn.Embedding(5, 3)
            self.lm_head = nn.Linear(3, 5, bias=False)
            self.lm_head.weight = self.embed.weight
            self.norm = nn.LayerNorm(3)

    saved = {k: v.clone() + 1 for k, v in Tied().state_dict().items() if k != "lm_head.weight"}
    net = Tied()
    load_state(net, saved)
    torch.testing.assert_close(net.lm_head.weight, saved["embed.weight"])
    without_norm = {k: v for k, v in saved.items() if not k.startswith("norm.")}
    with pytest.raises(RuntimeError, match=r"missing \['norm.weight', 'norm.bias'\]"):
        load_state(Tied(), without_norm)
    with pytest.raises(RuntimeError, match=r"unexpected \['extra'\]"):
        load_state(Tied(), {**saved, "extra": torch.zeros(1)})
