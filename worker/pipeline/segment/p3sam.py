"""P3-SAM's network as the mask decoder of Algorithm 1: Sonata point features, then per
prompt point three mask logits over the cloud and an IoU score per mask.

What upstream does (Tencent-Hunyuan/Hunyuan3D-Part, read, not copied):

- ``P3-SAM/demo/auto_mask.py`` (``mesh_sam``): samples ``point_num`` = 100 000 surface points
  with their face normals, normalizes them with ``normalize_pc`` (centre of the axis-aligned
  box, divided by the largest half-extent + 1e-10: a unit box, not a unit sphere), computes
  features once (``get_feat``: colour all ones, batch 0, ``sonata.transform.default()``), picks
  ``prompt_num`` = 400 prompts by farthest point sampling and decodes them ``prompt_bs`` = 32 at
  a time (``get_mask``); a mask is ``sigmoid(logit) > 0.5``, i.e. ``logit > 0``, and each
  prompt keeps the mask of highest predicted IoU (Algorithm 1's step 3).
- ``P3-SAM/model.py`` (``build_P3SAM``): Sonata (a Point Transformer V3 encoder) whose pooled
  stages are unpooled and concatenated (1232 channels = 48+96+192+384+512), an MLP to 512,
  then three stage-1 heads on [feature, xyz, prompt xyz] (518), three stage-2 heads that add
  the stage-1 logits and a max-pooled global feature (256), and an IoU head (3 scores,
  sigmoid). Checkpoints: ``p3sam.safetensors`` or a torch file with ``state_dict``; keys may
  carry a ``dit.`` prefix. Sonata itself comes from Pointcept's ``sonata`` package
  (facebookresearch/sonata ``sonata/model.py``: ``PointTransformerV3`` and ``load``, which
  builds it from the config stored in ``sonata.pth``). Its ``transform.default()`` recentres
  z, grid-samples with an inverse map and feeds coord+colour+normal (9 channels); that is
  read from code quoting it, not from ``sonata/transform.py`` itself.

This module never downloads anything: weights come from ``P3SamConfig.weights`` (or
``$MESHRAG_P3SAM_WEIGHTS``). An upstream checkpoint needs the ``sonata`` package (and its
spconv / torch-scatter / flash-attn stack); a meshrag checkpoint (:func:`save_checkpoint`)
names a network in :data:`NETWORKS` and carries its constructor arguments.

torch is imported at the top of this module, so it must only be imported through the
registry target (``worker.pipeline.segment.p3sam:P3SamSegmenter``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from torch import nn

from worker.pipeline.generate.autoregressive import (
    Checkpoint,
    ModelUnavailable,
    read_checkpoint,
    resolve_device,
    resolve_weights,
)
from worker.pipeline.segment import P3SamConfig
from worker.pipeline.segment.algorithm1 import Algorithm1Segmenter, outward_normals
from worker.pipeline.segment.algorithm1 import normalize_points as algorithm1_normalize
from worker.pipeline.types import FloatArray, IntArray, PointCloud

Index = NDArray[np.int64]
Mask = NDArray[np.bool_]

ENV_VAR = "MESHRAG_P3SAM_WEIGHTS"
CHECKPOINT_FORMAT = "meshrag.p3sam/1"
#: A key every upstream P3-SAM state dict holds (after stripping ``dit.``).
UPSTREAM_KEY = "seg_mlp_1.0.weight"
#: Sonata's encoder as P3-SAM uses it: 1232 = sum of the stage widths once unpooled. This is
#: Sonata's pretraining configuration (in 9 = coord, colour, normal; encoder only; traceable
#: so that pooled stages can be unpooled). Not checked against a real checkpoint here.
SONATA_CONFIG: dict[str, Any] = {
    "in_channels": 9,
    "order": ("z", "z-trans", "hilbert", "hilbert-trans"),
    "stride": (2, 2, 2, 2),
    "enc_depths": (3, 3, 3, 12, 3),
    "enc_channels": (48, 96, 192, 384, 512),
    "enc_num_head": (3, 6, 12, 24, 32),
    "enc_patch_size": (1024, 1024, 1024, 1024, 1024),
    "mlp_ratio": 4,
    "qkv_bias": True,
    "qk_scale": None,
    "attn_drop": 0.0,
    "proj_drop": 0.0,
    "drop_path": 0.0,
    "shuffle_orders": False,
    "pre_norm": True,
    "enable_rpe": False,
    "enable_flash": True,
    "upcast_attention": False,
    "upcast_softmax": False,
    "traceable": True,
    "mask_token": False,
    "enc_mode": True,
}
SONATA_CHANNELS = 1232


def sonata_config() -> dict[str, Any]:
    """:data:`SONATA_CONFIG`, without flash attention where flash-attn is not installed (as
    Sonata's README advises: ``enable_flash=False`` with 1024-point patches)."""
    config = dict(SONATA_CONFIG)
    try:
        import flash_attn  # noqa: F401
    except ImportError:
        config["enable_flash"] = False
    return config


FEATURE_CHANNELS = 512


# -- input: normalization, resampling, mapping back ------------------------------------------


@dataclass(frozen=True)
class CloudFrame:
    """``unit = (points - centre) / scale``: the cloud's box centre and largest half-extent."""

    centre: FloatArray
    scale: float

    def apply(self, points: FloatArray) -> FloatArray:
        """points : (n,3) float -> (n,3) float in the unit frame."""
        return np.asarray((points - self.centre) / self.scale, dtype=np.float64)


def cloud_frame(points: FloatArray) -> CloudFrame:
    """Upstream's ``normalize_pc``: centre of the axis-aligned box, and the largest
    half-extent plus 1e-10 (so a single point does not divide by zero).

    points : (n,3) float, n >= 1.
    """
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be (n,3) with n >= 1, got {points.shape}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    return CloudFrame((lo + hi) / 2.0, float(np.max(np.abs(hi - lo) / 2.0)) + 1e-10)


def resample_indices(n: int, count: int, seed: int) -> Index:
    """Which of ``n`` points the network sees: ``count`` of them, seeded and sorted, when there
    are more; all of them otherwise (repeating points would add nothing: Sonata's grid
    sampling merges them and the heads max-pool over points)."""
    if n <= count:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, count, replace=False)).astype(np.int64)


def nearest_indices(model_points: FloatArray, points: FloatArray) -> Index:
    """For each of ``points`` (n,3) its nearest of ``model_points`` (m,3): (n,) int."""
    _, nearest = cKDTree(model_points).query(points)
    return np.asarray(nearest, dtype=np.int64)


# -- networks ---------------------------------------------------------------------------------


class P3SamNetwork(Protocol):
    """Per-cloud features, then mask logits and scores for any prompts."""

    def features(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """points, normals : (n,3) float, unit frame -> (n,c) float."""
        ...

    def decode(
        self, features: torch.Tensor, prompts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """features (n,c); prompts (p,) int64 -> logits (p,3,n), scores (p,3)."""
        ...


def _mlp(width_in: int, hidden: int, width_out: int) -> nn.Sequential:
    """Three linear layers with GELUs between: P3-SAM's head shape."""
    return nn.Sequential(
        nn.Linear(width_in, hidden),
        nn.GELU(),
        nn.Linear(hidden, hidden),
        nn.GELU(),
        nn.Linear(hidden, width_out),
    )


class P3SamHeads(nn.Module):
    """The two-stage mask heads and the IoU head, on features whose last 3 channels are the
    points' coordinates (so that ``decode`` needs nothing but features and prompt indices).
    Parameter names follow upstream's, so its state dict loads as it is."""

    def __init__(self, channels: int = FEATURE_CHANNELS) -> None:
        super().__init__()
        seg = channels + 6  # feature, xyz, prompt xyz
        stage2 = seg + 3  # + the three stage-1 logits
        self.seg_mlp_1 = _mlp(seg, 512, 1)
        self.seg_mlp_2 = _mlp(seg, 512, 1)
        self.seg_mlp_3 = _mlp(seg, 512, 1)
        self.seg_s2_mlp_g = _mlp(stage2, 256, 256)
        self.seg_s2_mlp_1 = _mlp(stage2 + 256, 256, 1)
        self.seg_s2_mlp_2 = _mlp(stage2 + 256, 256, 1)
        self.seg_s2_mlp_3 = _mlp(stage2 + 256, 256, 1)
        self.iou_mlp = _mlp(stage2 + 256, 256, 256)
        self.iou_mlp_out = _mlp(256, 256, 3)

    def decode(
        self, features: torch.Tensor, prompts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """features (n,c+3) with xyz last; prompts (p,) -> logits (p,3,n), scores (p,3) in
        [0,1]. One refinement pass, as upstream's inference (``iter=1``)."""
        n, p = features.shape[0], prompts.shape[0]
        xyz = features[:, -3:]
        seg = torch.cat(
            [
                features.unsqueeze(0).expand(p, n, -1),
                xyz[prompts].unsqueeze(1).expand(p, n, 3),
            ],
            dim=-1,
        )  # (p,n,c+6): feature, xyz, prompt xyz
        first = torch.cat([self.seg_mlp_1(seg), self.seg_mlp_2(seg), self.seg_mlp_3(seg)], -1)
        stage2 = torch.cat([seg, first], dim=-1)
        pooled = self.seg_s2_mlp_g(stage2).max(dim=1).values  # (p,256), the prompt's context
        context = pooled.unsqueeze(1).expand(p, n, -1)
        refine = torch.cat([context, stage2], dim=-1)
        logits = torch.cat(
            [self.seg_s2_mlp_1(refine), self.seg_s2_mlp_2(refine), self.seg_s2_mlp_3(refine)], -1
        )  # (p,n,3)
        iou = self.iou_mlp(torch.cat([context, seg, logits], dim=-1)).max(dim=1).values
        scores = torch.sigmoid(self.iou_mlp_out(iou)).float()
        return logits.transpose(1, 2).float(), scores


class UpstreamP3Sam(P3SamHeads):
    """P3-SAM as published: a Sonata encoder, its stages unpooled and concatenated, an MLP to
    512 channels, then :class:`P3SamHeads`. ``backbone`` and ``transform`` come from the
    ``sonata`` package (``sonata.model.PointTransformerV3``, ``sonata.transform.default()``)."""

    def __init__(self, backbone: nn.Module, transform: Callable[[dict[str, Any]], Any]) -> None:
        super().__init__(FEATURE_CHANNELS)
        self.sonata = backbone
        self.transform = transform
        self.mlp = _mlp(SONATA_CHANNELS, 512, FEATURE_CHANNELS)

    def features(self, points: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """points, normals (n,3) -> (n,515): 512 learned channels, then xyz."""
        device = next(self.mlp.parameters()).device
        coord = points.detach().cpu().numpy().astype(np.float32)
        data = self.transform(
            {
                "coord": coord,
                "normal": normals.detach().cpu().numpy().astype(np.float32),
                "color": np.ones_like(coord),  # upstream feeds no colour: all ones
                "batch": np.zeros(len(coord), dtype=np.int64),
            }
        )
        data = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in data.items()}
        point = self.sonata(data)
        # Unpool every stage back to the voxels and concatenate: 48+96+192+384+512 channels.
        while "pooling_parent" in point:  # a Point is a dict
            parent = point.pop("pooling_parent")
            inverse = point.pop("pooling_inverse")
            parent.feat = torch.cat([parent.feat, point.feat[inverse]], dim=-1)
            point = parent
        feat = self.mlp(point.feat)[point.inverse]  # voxels -> the input points
        return torch.cat([feat.float(), points.to(device=device, dtype=torch.float32)], dim=-1)


#: Networks a meshrag checkpoint may name: name -> constructor taking the saved arguments.
NETWORKS: dict[str, Callable[..., nn.Module]] = {}


def save_checkpoint(network: nn.Module, name: str, arguments: dict[str, Any], path: Path) -> None:
    """Write ``network`` as a meshrag P3-SAM checkpoint (a torch file): ``NETWORKS[name]``
    rebuilds it from ``arguments`` (plain values only) before the state dict loads."""
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; known: {sorted(NETWORKS)}")
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "network": name, "arguments": arguments}
    torch.save({**payload, "state_dict": state}, path)


def _load_state(
    network: nn.Module, state: dict[str, torch.Tensor], path: Path, *, strict: bool = True
) -> None:
    """Load ``state``; a missing parameter or a shape mismatch is a :class:`ModelUnavailable`
    (upstream only prints those and runs on with random weights). ``strict=False`` still
    tolerates extra keys, which upstream checkpoints may carry."""
    try:
        result = network.load_state_dict(state, strict=strict)
    except RuntimeError as exc:
        raise ModelUnavailable(f"p3sam: checkpoint {path} does not fit: {exc}") from exc
    if result.missing_keys:
        shown = ", ".join(result.missing_keys[:8])
        raise ModelUnavailable(
            f"p3sam: checkpoint {path} lacks {len(result.missing_keys)} parameters ({shown}...)"
        )


def _project_network(checkpoint: Checkpoint) -> nn.Module:
    name = str(checkpoint.extra.get("network"))
    if name not in NETWORKS:
        raise ModelUnavailable(
            f"p3sam: checkpoint {checkpoint.path} names network {name!r}; known: "
            f"{sorted(NETWORKS) or 'none'}"
        )
    network = NETWORKS[name](**dict(checkpoint.extra.get("arguments") or {}))
    _load_state(network, checkpoint.state, checkpoint.path)
    return network


def _upstream_network(checkpoint: Checkpoint) -> nn.Module:
    state = {k.removeprefix("dit."): v for k, v in checkpoint.state.items()}
    if UPSTREAM_KEY not in state:
        raise ModelUnavailable(
            f"p3sam: {checkpoint.path} is neither a meshrag P3-SAM checkpoint (format "
            f"{CHECKPOINT_FORMAT!r}) nor an upstream one (no {UPSTREAM_KEY!r})"
        )
    try:
        import sonata
    except ImportError:
        raise ModelUnavailable(
            f"p3sam: {checkpoint.path} is an upstream P3-SAM checkpoint; its Sonata backbone "
            "needs the 'sonata' package (github.com/facebookresearch/sonata, with spconv, "
            "torch-scatter and flash-attn) installed on this worker"
        ) from None
    backbone = sonata.model.PointTransformerV3(**sonata_config())
    network = UpstreamP3Sam(backbone, sonata.transform.default())
    _load_state(network, state, checkpoint.path, strict=False)
    return network


def load_model(config: P3SamConfig) -> P3SamNetwork:
    """The network from ``config.weights`` (or ``$MESHRAG_P3SAM_WEIGHTS``), in eval mode on
    ``config.device``. Torch files load with ``weights_only=True``; ``.safetensors`` needs the
    safetensors package. Nothing is downloaded."""
    path = resolve_weights(config.weights, plugin="p3sam", env_var=ENV_VAR, kind="segmenter")
    device = resolve_device(config.device, plugin="p3sam", kind="segmenter")
    checkpoint = read_checkpoint(path)
    if checkpoint.extra.get("format") == CHECKPOINT_FORMAT:
        network = _project_network(checkpoint)
    else:
        network = _upstream_network(checkpoint)
    network.to(device).eval()
    return cast(P3SamNetwork, network)


# -- the decoder and the segmenter -----------------------------------------------------------


class P3SamDecoder:
    """Algorithm 1's :class:`~worker.pipeline.segment.algorithm1.MaskDecoder` over a
    :class:`P3SamNetwork`.

    ``prepare`` normalizes the cloud as upstream, resamples it (seeded) to
    ``config.point_count`` and computes features once; ``masks`` maps each prompt to its
    nearest network point, decodes ``config.prompt_batch`` prompts per call, thresholds the
    logits at 0 and maps the masks back to the prepared points by nearest neighbour.
    :meth:`use_cloud` gives the network a denser cloud than the prepared points (the
    segmenter passes the whole input, as upstream runs on 100k points).
    """

    def __init__(self, config: P3SamConfig, network: P3SamNetwork | None = None) -> None:
        self.config = config
        self.device = resolve_device(config.device, plugin="p3sam", kind="segmenter")
        self.network: P3SamNetwork = network if network is not None else load_model(config)
        self.seed = 0
        self._cloud: tuple[FloatArray, FloatArray] | None = None
        self._features: torch.Tensor | None = None
        self._nearest: Index = np.zeros(0, dtype=np.int64)

    def use_cloud(self, points: FloatArray, normals: FloatArray, seed: int) -> None:
        """The cloud (n,3), normals (n,3) the next ``prepare`` feeds the network, in the same
        frame as the points it will be given; ``seed`` seeds the resampling."""
        self._cloud = (points, normals)
        self.seed = seed

    def prepare(self, points: FloatArray, normals: FloatArray) -> None:
        """points, normals : (n,3) float (normals unit, outward)."""
        source, source_normals = self._cloud or (points, normals)
        self._cloud = None
        frame = cloud_frame(source)
        chosen = resample_indices(len(source), self.config.point_count, self.seed)
        model_points = frame.apply(source[chosen])

        def tensor(a: FloatArray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=self.device)

        with torch.inference_mode():
            self._features = self.network.features(
                tensor(model_points), tensor(source_normals[chosen])
            )
        self._nearest = nearest_indices(model_points, frame.apply(points))

    def masks(self, prompts: Index) -> tuple[Mask, FloatArray]:
        """prompts : (p,) int into the prepared points -> masks (p,3,n) bool, scores (p,3)."""
        if self._features is None:
            raise RuntimeError("prepare() must run before masks()")
        model_prompts = self._nearest[np.asarray(prompts, dtype=np.int64)]
        n = len(self._nearest)
        masks = np.zeros((len(model_prompts), 3, n), dtype=bool)
        scores = np.zeros((len(model_prompts), 3), dtype=np.float64)
        batch = self.config.prompt_batch
        with torch.inference_mode():
            for start in range(0, len(model_prompts), batch):
                rows = slice(start, start + batch)
                index = torch.as_tensor(model_prompts[rows], device=self._features.device)
                logits, score = self.network.decode(self._features, index)
                # sigmoid(logit) > 0.5 as upstream, without the sigmoid.
                masks[rows] = (logits > 0).cpu().numpy()[:, :, self._nearest]
                scores[rows] = score.float().cpu().numpy()
        return masks, scores


class P3SamSegmenter(Algorithm1Segmenter):
    """Algorithm 1 with P3-SAM's network as the decoder. Masks are clustered on
    ``config.algorithm1.work_points`` FPS points; the network sees up to
    ``config.point_count`` points of the whole cloud."""

    def __init__(self, config: P3SamConfig, network: P3SamNetwork | None = None) -> None:
        self.p3sam_decoder = P3SamDecoder(config, network)
        super().__init__(config.algorithm1, self.p3sam_decoder)
        self.p3sam_config = config

    def segment(self, cloud: PointCloud, seed: int) -> IntArray:
        """Labels : (n,) int64 in 0..k-1, every label used, label 0 the largest part."""
        if len(cloud) == 0:
            return np.zeros(0, dtype=np.int64)
        normals = outward_normals(cloud)
        points = np.asarray(cloud.points, dtype=np.float64)
        # Algorithm 1 hands the decoder its work points in its unit frame: give the network
        # the whole cloud in that same frame.
        self.p3sam_decoder.use_cloud(algorithm1_normalize(points), normals, seed)
        return super().segment(PointCloud(points, normals), seed)
