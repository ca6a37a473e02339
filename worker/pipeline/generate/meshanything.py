"""The ``meshanything_v2`` generator: MeshAnything V2 with Adjacent Mesh Tokenization.

Conventions (from upstream ``main.py``, ``MeshAnything/models/meshanything_v2.py`` and
``meshanything_train/loop_set_256.py`` of github.com/buaacyw/MeshAnythingV2):

- input: 8192 points with unit normals, centred on their box, divided by their largest
  absolute coordinate, times 0.9995; +Y up (training rotates about Y);
- output: vertices on a 128-cell grid over [-0.5, 0.5), value ``k/128 - 0.5``. Training
  samples the input points from the quantized mesh scaled by ``2 * 0.9995``, so the output
  frame is the input frame divided by 1.999: the unit frame is exactly ``2 * output``;
- vocabulary (132): 0 BOS, 1 EOS, 2 PAD, ``3 + k`` a coordinate ``k`` in [0, 128), 131 the
  patch separator ``&``. The decoder first predicts BOS, then coordinates, then EOS;
- Adjacent Mesh Tokenization: x, y, z tokens per vertex; a patch opens with one whole
  triangle and every further vertex makes a triangle with the two vertices before it; ``&``
  closes the patch. Upstream stops decoding at a separator that does not follow whole
  triangles and drops partial vertices; so does this module. Face winding is not encoded
  (faces are sorted index triples in training), so outputs are rewound outward.

Meshes are returned in the ``aabb_center_max_abs_unit`` frame of the part's resampled points
(the ``hull`` generator's frame); ``meta`` has ``center_*`` and ``scale`` to go back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from worker.pipeline.generate import MeshAnythingConfig
from worker.pipeline.generate.autoregressive import (
    Architecture,
    Checkpoint,
    DecodedTriangles,
    ModelUnavailable,
    TokenMeshGenerator,
    TokenNetwork,
    load_state,
)
from worker.pipeline.plugins import hub_offline
from worker.pipeline.types import FloatArray, IntArray

PLUGIN = "meshanything_v2"
ENV_VAR = "MESHRAG_MESHANYTHING_WEIGHTS"
POINTS = 8192
INPUT_SCALE = 0.9995
GRID = 128
BOS, EOS, PAD = 0, 1, 2
COORD_BASE = 3
SEPARATOR = COORD_BASE + GRID  # 131
VOCAB_SIZE = GRID + 4
#: Upstream's prompt: a head token and 256 shape latents from the Michelangelo encoder.
CONDITION_LENGTH = 257
#: Upstream's ``max_length - cond_length``: 1600 faces * 9 tokens * 0.7 + 3.
UPSTREAM_MAX_NEW_TOKENS = 10_083
NORMALIZATION = "aabb_center_max_abs_x0.9995"


def quantize(coords: FloatArray) -> IntArray:
    """Output-frame coordinates in [-0.5, 0.5] -> grid cells, as upstream's training data."""
    cells = (np.asarray(coords, dtype=np.float64) + 0.5) * GRID - 0.5
    return np.clip(np.round(cells), 0, GRID - 1).astype(np.int64)


def dequantize(grid: IntArray) -> FloatArray:
    """grid : (...,3) int in [0,128) -> output frame, ``k/128 - 0.5`` (upstream's undiscretize)."""
    return np.asarray(grid, dtype=np.float64) / GRID - 0.5


def decode_adjacent(content: IntArray) -> DecodedTriangles:
    """Token ids between BOS and EOS -> triangles on the grid (corners (f,3,3) int)."""
    triangles: list[tuple[tuple[int, ...], ...]] = []
    strip: list[tuple[int, ...]] = []  # the patch's vertices so far (only the last two matter)
    vertex: list[int] = []
    complete = True
    for token in np.asarray(content, dtype=np.int64).tolist():
        if token == SEPARATOR:
            if vertex or len(strip) < 3:  # a patch must hold whole vertices and a triangle
                complete = False
                break
            strip = []
            continue
        if not COORD_BASE <= token < SEPARATOR:  # BOS/PAD inside a row: upstream's end
            complete = False
            break
        vertex.append(token - COORD_BASE)
        if len(vertex) == 3:
            strip = [*strip[-2:], tuple(vertex)]
            vertex = []
            if len(strip) == 3:
                triangles.append((strip[0], strip[1], strip[2]))
    if vertex or 0 < len(strip) < 3:
        complete = False
    corners = np.array(triangles, dtype=np.int64).reshape(-1, 3, 3)
    return DecodedTriangles(corners=corners, complete=complete)


def architecture(**overrides: int | str) -> Architecture:
    """A :class:`CloudToTokens` shape for this scheme; overrides for small test networks."""
    base: dict[str, int | str] = {
        "vocab_size": VOCAB_SIZE,
        "eos_token": EOS,
        "conditioning": "prefix",
        "latents": CONDITION_LENGTH,
        "max_positions": CONDITION_LENGTH + UPSTREAM_MAX_NEW_TOKENS,
    }
    base.update(overrides)
    return Architecture(**base)  # type: ignore[arg-type]


class UpstreamMeshAnything:
    """Adapter from upstream's ``MeshAnythingV2`` module to :class:`TokenNetwork`: the same
    steps as its ``forward`` (encode, project the prompt, ``transformer.generate``), minus
    its detokenizer, so this module decodes the raw ids.

    Seeds: transformers samples the whole batch from torch's global generator, so rows
    cannot have streams of their own. The global generator is seeded with the *first* row's
    seed and the other seeds are ignored: with temperature > 0 a row's tokens depend on the
    rows batched with it (and on its position), unless config ``isolate_rows`` has the
    generator call this adapter one row at a time (``shares_rng``); with temperature 0
    (greedy, this model's default) they do not.
    """

    #: one generator for the whole batch: with ``isolate_rows`` the generator runs sampled
    #: rows one by one, each seeded with its own seed
    shares_rng = True

    def __init__(self, net: torch.nn.Module) -> None:
        self.net: Any = net  # upstream code, untyped

    @torch.no_grad()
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
        """points : (b,n,6) -> (b,t) long; only ``seeds[0]`` is used (see the class)."""
        net = self.net
        torch.manual_seed(seeds[0])  # transformers samples from the global generator
        feature = net.point_encoder.encode_latents(points)
        prompt = net.process_point_feature(feature)
        options: dict[str, object] = {
            "inputs_embeds": prompt,
            "max_new_tokens": max_new_tokens,
            "num_beams": 1,
            "bos_token_id": BOS,
            "eos_token_id": EOS,
            "pad_token_id": PAD,
        }
        if temperature > 0:
            options.update(do_sample=True, temperature=temperature, top_k=top_k, top_p=top_p)
        tokens: torch.Tensor = net.transformer.generate(**options)
        return tokens


def _upstream_network(checkpoint: Checkpoint) -> UpstreamMeshAnything:
    try:
        from MeshAnything.models.meshanything_v2 import MeshAnythingV2
    except ImportError as exc:
        raise ModelUnavailable(
            f"{PLUGIN}: {checkpoint.path} is an upstream MeshAnything V2 checkpoint, and the "
            "upstream package is not installed: put a checkout of "
            "https://github.com/buaacyw/MeshAnythingV2 on PYTHONPATH (with its requirements: "
            "transformers, flash-attn, ...) so that `import MeshAnything.models.meshanything_v2` "
            f"works ({type(exc).__name__}: {exc})"
        ) from exc
    try:
        with hub_offline():  # its constructor reads facebook/opt-350m's config: cache only
            net = MeshAnythingV2()
        load_state(net, checkpoint.state)
    except Exception as exc:
        raise ModelUnavailable(
            f"{PLUGIN}: cannot build upstream MeshAnythingV2 from {checkpoint.path} "
            "(it needs facebook/opt-350m's config in the local Hugging Face cache and "
            f"MeshAnything/miche/shapevae-256.yaml under the working directory): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    return UpstreamMeshAnything(net)


class MeshAnythingGenerator(TokenMeshGenerator):
    """MeshAnything V2 per part; meshes in the unit part frame (see the module docstring)."""

    plugin = PLUGIN
    env_var = ENV_VAR
    points_per_part = POINTS
    input_scale = INPUT_SCALE
    output_to_unit = 2.0
    eos_token = EOS
    vocab_size = VOCAB_SIZE
    upstream_key = "cond_head_proj.weight"
    upstream_name = "MeshAnything V2"
    upstream_factory = staticmethod(_upstream_network)
    leading_tokens = (BOS,)
    normalization = NORMALIZATION

    def __init__(self, config: MeshAnythingConfig, network: TokenNetwork | None = None) -> None:
        super().__init__(config, network)

    def decode(self, content: IntArray) -> DecodedTriangles:
        return decode_adjacent(content)

    def dequantize(self, grid: IntArray) -> FloatArray:
        return dequantize(grid)
