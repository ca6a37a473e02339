"""The P3-SAM decoder and segmenter on the CPU, with a tiny seeded stand-in network loaded
through the real checkpoint path (no upstream weights, no Sonata)."""

from __future__ import annotations

import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from worker.pipeline.generate.autoregressive import ModelUnavailable
from worker.pipeline.segment import SEGMENTERS, Algorithm1Config, P3SamConfig, p3sam
from worker.pipeline.segment.p3sam import (
    P3SamDecoder,
    P3SamHeads,
    P3SamSegmenter,
    cloud_frame,
    load_model,
    nearest_indices,
    resample_indices,
    save_checkpoint,
)
from worker.pipeline.types import PointCloud

RADII = (0.3, 0.9, 3.5)
SCORES = (0.2, 0.9, 0.5)


class StandIn(nn.Module):
    """features = coordinates; mask k = the points within radii[k] of the prompt (logit =
    radius - distance), with fixed scores. ``calls`` counts decode calls."""

    def __init__(self, radii: list[float], scores: list[float]) -> None:
        super().__init__()
        self.radii = nn.Parameter(torch.tensor(radii))
        self.scores = nn.Parameter(torch.tensor(scores))
        self.calls = 0

    def features(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        return points.clone()

    def decode(
        self, features: torch.Tensor, prompts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        self.calls += 1
        distance = torch.cdist(features[prompts], features)  # (p,n)
        logits = self.radii[None, :, None] - distance[:, None, :]
        return logits, self.scores.expand(len(prompts), 3)


@pytest.fixture
def checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setitem(p3sam.NETWORKS, "stand_in", StandIn)
    arguments: dict[str, Any] = {"radii": list(RADII), "scores": list(SCORES)}
    path = tmp_path / "p3sam.pt"
    save_checkpoint(StandIn(**arguments), "stand_in", arguments, path)
    return path


def config(weights: Path | None, **extra: Any) -> P3SamConfig:
    return P3SamConfig(weights=weights, device="cpu", **extra)


def two_boxes(n_per_box: int, seed: int) -> PointCloud:
    """Surface samples of two unit cubes centred at x = -1.5 and x = +1.5, with normals."""
    rng = np.random.default_rng(seed)
    points, normals = [], []
    for cx in (-1.5, 1.5):
        axis = rng.integers(0, 3, n_per_box)
        side = rng.choice([-1.0, 1.0], n_per_box)
        p = rng.uniform(-0.5, 0.5, (n_per_box, 3))
        p[np.arange(n_per_box), axis] = 0.5 * side
        nrm = np.zeros((n_per_box, 3))
        nrm[np.arange(n_per_box), axis] = side
        points.append(p + np.array([cx, 0.0, 0.0]))
        normals.append(nrm)
    return PointCloud(np.concatenate(points), np.concatenate(normals))


def test_cloud_frame_is_the_box_centre_and_largest_half_extent() -> None:
    points = np.array([[1.0, 2.0, 3.0], [5.0, 3.0, 4.0], [3.0, 2.5, 3.5]])
    frame = cloud_frame(points)
    np.testing.assert_allclose(frame.centre, [3.0, 2.5, 3.5])
    assert frame.scale == pytest.approx(2.0)
    unit = frame.apply(points)
    np.testing.assert_allclose(unit.max(axis=0) + unit.min(axis=0), 0.0, atol=1e-12)
    assert np.abs(unit).max() == pytest.approx(1.0)
    # A single point does not divide by zero.
    assert np.all(np.isfinite(cloud_frame(points[:1]).apply(points[:1])))
    with pytest.raises(ValueError, match="must be"):
        cloud_frame(np.zeros((0, 3)))


def test_resampling_count_and_determinism() -> None:
    a = resample_indices(1000, 100, seed=3)
    assert len(a) == 100 and len(np.unique(a)) == 100 and np.all(np.diff(a) > 0)
    np.testing.assert_array_equal(a, resample_indices(1000, 100, seed=3))
    assert not np.array_equal(a, resample_indices(1000, 100, seed=4))
    np.testing.assert_array_equal(resample_indices(50, 100, seed=3), np.arange(50))


def test_nearest_indices_map_back() -> None:
    model = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    points = np.array([[0.9, 0.1, 0], [0.1, 0.0, 0], [0.0, 0.8, 0.1]])
    np.testing.assert_array_equal(nearest_indices(model, points), [1, 0, 2])


def test_missing_weights_name_the_field_and_env_var(tmp_path: Path) -> None:
    with pytest.raises(ModelUnavailable, match="MESHRAG_P3SAM_WEIGHTS") as info:
        load_model(config(None))
    assert "'weights'" in str(info.value)
    with pytest.raises(ModelUnavailable, match="does not exist"):
        load_model(config(tmp_path / "nope.pt"))


def test_cuda_asked_for_but_absent(checkpoint: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ModelUnavailable, match="CUDA"):
        load_model(P3SamConfig(weights=checkpoint, device="cuda"))


def test_upstream_checkpoint_without_sonata_says_what_to_install(tmp_path: Path) -> None:
    path = tmp_path / "upstream.pt"
    heads = P3SamHeads(8)
    torch.save({"state_dict": {f"dit.{k}": v for k, v in heads.state_dict().items()}}, path)
    try:
        import sonata  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("sonata is installed here")
    with pytest.raises(ModelUnavailable, match="sonata"):
        load_model(config(path))
    torch.save({"state_dict": {"x": torch.zeros(1)}}, path)
    with pytest.raises(ModelUnavailable, match="neither"):
        load_model(config(path))


def test_heads_decode_shapes() -> None:
    torch.manual_seed(0)
    heads = P3SamHeads(8).eval()
    features = torch.randn(50, 8 + 3)
    logits, scores = heads.decode(features, torch.tensor([0, 7, 9]))
    assert logits.shape == (3, 3, 50) and scores.shape == (3, 3)
    assert torch.all((scores >= 0) & (scores <= 1))


def test_loads_the_stand_in_through_the_checkpoint_path(checkpoint: Path) -> None:
    network = load_model(config(checkpoint))
    assert isinstance(network, StandIn) and not network.training
    torch.testing.assert_close(network.radii.detach(), torch.tensor(RADII))


def test_prompts_are_batched_and_masks_map_back(checkpoint: Path) -> None:
    cloud = two_boxes(400, seed=0)
    decoder = P3SamDecoder(config(checkpoint, point_count=300, prompt_batch=4))
    network = decoder.network
    assert isinstance(network, StandIn)
    unit = cloud_frame(cloud.points).apply(cloud.points)
    assert cloud.normals is not None
    decoder.prepare(unit, cloud.normals)
    masks, scores = decoder.masks(np.arange(0, 800, 80, dtype=np.int64))  # 10 prompts
    assert network.calls == 3  # ceil(10 / 4)
    assert masks.shape == (10, 3, 800) and masks.dtype == bool
    np.testing.assert_allclose(scores, np.tile(SCORES, (10, 1)))
    # The middle radius covers exactly the prompt's own box, on every original point.
    left = cloud.points[:, 0] < 0
    for row, prompt in enumerate(range(0, 800, 80)):
        np.testing.assert_array_equal(masks[row, 1], left == left[prompt])
        assert masks[row, 0].sum() < masks[row, 1].sum() < masks[row, 2].sum()


def test_registry_parses_defaults_and_builds_with_the_checkpoint(checkpoint: Path) -> None:
    spec = SEGMENTERS.get("p3sam")
    parsed = spec.parse_config({})
    assert isinstance(parsed, P3SamConfig)
    assert parsed.device == "cuda" and parsed.point_count == 100_000
    assert parsed.algorithm1.n_prompts == 400
    built = spec.build({"weights": str(checkpoint), "device": "cpu"})
    assert isinstance(built, P3SamSegmenter)


def test_segment_two_boxes_into_two_parts(checkpoint: Path) -> None:
    cloud = two_boxes(600, seed=1)
    algorithm1 = Algorithm1Config(work_points=512, n_prompts=32)
    segmenter = SEGMENTERS.get("p3sam").build(
        {"weights": str(checkpoint), "device": "cpu", "point_count": 1000, "algorithm1": algorithm1}
    )
    labels = segmenter.segment(cloud, seed=0)
    assert labels.shape == (1200,) and set(labels.tolist()) == {0, 1}
    left = cloud.points[:, 0] < 0
    assert len(set(labels[left].tolist())) == 1 and len(set(labels[~left].tolist())) == 1
    np.testing.assert_array_equal(labels, segmenter.segment(cloud, seed=0))


class FakePoint(dict[str, Any]):
    """Sonata's ``Point``: a dict whose keys are also attributes."""

    def __getattr__(self, name: str) -> Any:
        return self[name]

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value


class FakeSonataBackbone(nn.Module):
    """Two stages, as a traceable encoder leaves them: 720 channels on the voxels, 512 on a
    coarser level that ``pooling_inverse`` maps back (720 + 512 = 1232, upstream's width)."""

    def __init__(self, **config: Any) -> None:
        super().__init__()
        self.config = config
        self.fine = nn.Linear(9, 720)
        self.coarse = nn.Linear(9, 512)

    def forward(self, data: dict[str, Any]) -> FakePoint:
        feat = data["feat"]
        fine = FakePoint(feat=self.fine(feat), inverse=data["inverse"])
        half = torch.arange(len(feat)) // 2
        coarse_feat = self.coarse(feat[::2])
        return FakePoint(feat=coarse_feat, pooling_parent=fine, pooling_inverse=half)


def fake_transform(data: dict[str, Any]) -> dict[str, Any]:
    coord = torch.as_tensor(data["coord"])
    feat = torch.cat([coord, torch.as_tensor(data["color"]), torch.as_tensor(data["normal"])], 1)
    return {"feat": feat, "inverse": torch.arange(len(coord)), "coord": coord}


def test_upstream_checkpoint_through_a_stand_in_sonata(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = types.ModuleType("sonata")
    fake.model = types.SimpleNamespace(PointTransformerV3=FakeSonataBackbone)  # type: ignore[attr-defined]
    fake.transform = types.SimpleNamespace(default=lambda: fake_transform)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sonata", fake)
    torch.manual_seed(0)
    reference = p3sam.UpstreamP3Sam(FakeSonataBackbone(), fake_transform)
    state = {f"dit.{k}": v for k, v in reference.state_dict().items()}
    path = tmp_path / "p3sam_upstream.pt"
    torch.save({"state_dict": state}, path)

    network = load_model(config(path))
    assert isinstance(network, p3sam.UpstreamP3Sam)
    assert isinstance(network.sonata, FakeSonataBackbone)
    assert network.sonata.config["in_channels"] == 9 and network.sonata.config["enc_mode"]
    points = torch.rand(40, 3) * 2 - 1
    normals = torch.nn.functional.normalize(torch.randn(40, 3), dim=1)
    with torch.inference_mode():
        features = network.features(points, normals)
        logits, scores = network.decode(features, torch.tensor([0, 5]))
    assert features.shape == (40, 512 + 3)
    torch.testing.assert_close(features[:, -3:], points)
    assert logits.shape == (2, 3, 40) and scores.shape == (2, 3)

    del state["dit.seg_mlp_2.0.weight"]
    torch.save({"state_dict": state}, path)
    with pytest.raises(ModelUnavailable, match="lacks 1 parameters"):
        load_model(config(path))
