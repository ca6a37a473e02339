"""The ``bpt`` generator: BPT, Blocked and Patchified Tokenization.

Conventions (from upstream ``main.py``, ``utils.py``, ``model/model.py``,
``model/serializaiton.py``, ``model/data_utils.py`` and ``config/BPT-open-8k-8-16.yaml`` of
github.com/whaohan/bpt):

- input: 4096 points with normals, the box centred and the longest side scaled to
  [-0.95, 0.95] (``apply_normalize``); the output mesh is in the same frame (``to_mesh`` with
  ``transpose=False``), so the unit frame is ``output / 0.95``;
- coordinates: 7 bits, 128 cells over [-1, 1], cell centres ``(k + 0.5) / 128 * 2 - 1``;
  each axis ``k = 16 * block + offset`` with an 8³ block grid and a 16³ offset grid;
- vocabulary (5121): ``[0, 512)`` block ids ``bx*64 + by*8 + bz``; ``[512, 4608)`` offset ids
  ``512 + ox*256 + oy*16 + oz``; ``[4608, 5120)`` special blocks (a block id + 4608) that
  open a new patch; 5120 EOS. A vertex is its offset token, preceded by a block token when
  its block differs from the previous vertex's (block compression);
- patches: the first vertex of a patch is its centre, the rest a chain around it; each
  consecutive pair makes a triangle ``(centre, v_j, v_j+1)``, oriented as the source face.

Meshes are returned in the ``aabb_center_max_abs_unit`` frame of the part's resampled points
(the ``hull`` generator's frame); ``meta`` has ``center_*`` and ``scale`` to go back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from worker.pipeline.generate import BptConfig
from worker.pipeline.generate.autoregressive import (
    Architecture,
    Checkpoint,
    DecodedTriangles,
    ModelUnavailable,
    TokenMeshGenerator,
    TokenNetwork,
    filter_logits,
    load_state,
)
from worker.pipeline.types import FloatArray, IntArray

PLUGIN = "bpt"
ENV_VAR = "MESHRAG_BPT_WEIGHTS"
POINTS = 4096
INPUT_SCALE = 0.95
GRID = 128
BLOCK_SIZE = 8
OFFSET_SIZE = 16
BLOCKS = BLOCK_SIZE**3  # 512
OFFSETS = OFFSET_SIZE**3  # 4096
OFFSET_BASE = BLOCKS
SPECIAL_BASE = BLOCKS + OFFSETS  # 4608
EOS = SPECIAL_BASE + BLOCKS  # 5120
VOCAB_SIZE = EOS + 1
CONDITION_LENGTH = 257
UPSTREAM_MAX_SEQ_LEN = 10_000
NORMALIZATION = "aabb_center_longest_side_pm0.95"


def quantize(coords: FloatArray) -> IntArray:
    """Coordinates in [-1, 1] -> grid cells (upstream's ``discretize``)."""
    cells = (np.asarray(coords, dtype=np.float64) + 1.0) / 2.0 * GRID - 0.5
    return np.clip(np.round(cells), 0, GRID - 1).astype(np.int64)


def dequantize(grid: IntArray) -> FloatArray:
    """grid : (...,3) int in [0,128) -> cell centres in (-1, 1) (upstream's ``undiscretize``)."""
    return (np.asarray(grid, dtype=np.float64) + 0.5) / GRID * 2.0 - 1.0


def split_cell(cell: IntArray) -> tuple[int, int]:
    """One vertex's grid cell (3,) int -> (block token, offset token)."""
    block, offset = np.divmod(np.asarray(cell, dtype=np.int64), OFFSET_SIZE)
    block_id = int(block[0]) * BLOCK_SIZE**2 + int(block[1]) * BLOCK_SIZE + int(block[2])
    offset_id = int(offset[0]) * OFFSET_SIZE**2 + int(offset[1]) * OFFSET_SIZE + int(offset[2])
    return block_id, OFFSET_BASE + offset_id


def join_cell(block_id: int, offset_token: int) -> tuple[int, int, int]:
    """(block id in [0,512), offset token in [512,4608)) -> the vertex's grid cell."""
    offset_id = offset_token - OFFSET_BASE
    bx, by, bz = (
        block_id // BLOCK_SIZE**2,
        block_id // BLOCK_SIZE % BLOCK_SIZE,
        block_id % BLOCK_SIZE,
    )
    ox, oy, oz = (
        offset_id // OFFSET_SIZE**2,
        offset_id // OFFSET_SIZE % OFFSET_SIZE,
        offset_id % OFFSET_SIZE,
    )
    return bx * OFFSET_SIZE + ox, by * OFFSET_SIZE + oy, bz * OFFSET_SIZE + oz


def decode_patches(content: IntArray) -> DecodedTriangles:
    """Token ids before EOS -> triangle fans on the grid (corners (f,3,3) int).

    The first patch needs no special block (the sequence opens with a plain block id);
    an offset before any block token lies in block 0, as upstream's ``decode_block``.
    A patch of fewer than three vertices makes no face and marks the result incomplete.
    """
    triangles: list[tuple[tuple[int, int, int], ...]] = []
    patch: list[tuple[int, int, int]] = []
    block = 0
    complete = True

    def close() -> bool:
        for j in range(1, len(patch) - 1):
            triangles.append((patch[0], patch[j], patch[j + 1]))
        return len(patch) == 0 or len(patch) >= 3

    for token in np.asarray(content, dtype=np.int64).tolist():
        if token < BLOCKS:
            block = token
        elif token < SPECIAL_BASE:
            patch.append(join_cell(block, token))
        else:  # a special block: the previous patch ends, a new one starts in that block
            complete &= close()
            patch = []
            block = token - SPECIAL_BASE
    complete &= close()
    corners = np.array(triangles, dtype=np.int64).reshape(-1, 3, 3)
    return DecodedTriangles(corners=corners, complete=complete)


def architecture(**overrides: int | str) -> Architecture:
    """A :class:`CloudToTokens` shape for this scheme; overrides for small test networks."""
    base: dict[str, int | str] = {
        "vocab_size": VOCAB_SIZE,
        "eos_token": EOS,
        "conditioning": "cross",
        "latents": CONDITION_LENGTH,
        "max_positions": UPSTREAM_MAX_SEQ_LEN,
    }
    base.update(overrides)
    return Architecture(**base)  # type: ignore[arg-type]


class UpstreamBpt:
    """Adapter from upstream's ``MeshTransformer`` to :class:`TokenNetwork`.

    Upstream's ``generate(return_codes=True)`` masks the first EOS and all after it to -1;
    the EOS is put back where the mask starts, so a row that never ended stays without one.

    Seeds: upstream samples the whole batch from torch's global generator, so rows cannot
    have streams of their own. The global generator is seeded with the *first* row's seed
    and the other seeds are ignored: with temperature > 0 (BPT's default 0.5) a row's tokens
    depend on the rows batched with it (and on its position), unless config ``isolate_rows``
    has the generator call this adapter one row at a time (``shares_rng``). Temperature 0
    is greedy: the logits filter keeps only each row's best token and upstream samples at
    temperature 1 (dividing by a tiny temperature overflows float16 logits, the CUDA
    default, to inf and NaN); a row's tokens then do not depend on its batch. Filtering
    runs in float32.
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
        torch.manual_seed(seeds[0])
        greedy = temperature <= 0

        def keep(logits: torch.Tensor) -> torch.Tensor:
            logits = logits.float()
            if greedy:  # the best token only: upstream's sampling then picks it
                best = logits.argmax(dim=-1, keepdim=True)
                return torch.full_like(logits, float("-inf")).scatter(-1, best, 0.0)
            return filter_logits(logits, top_k, top_p)

        codes: torch.Tensor = self.net.generate(
            batch_size=points.shape[0],
            pc=points,
            temperature=1.0 if greedy else temperature,  # upstream divides by it
            filter_logits_fn=keep,
            filter_kwargs={},
            return_codes=True,
            max_seq_len=max_new_tokens,
        )
        ended = codes == -1
        first = ended & (ended.long().cumsum(dim=-1) == 1)
        return codes.masked_fill(first, EOS)


def _upstream_network(checkpoint: Checkpoint) -> UpstreamBpt:
    try:
        from model.model import MeshTransformer  # the bpt repository's top-level package
    except ImportError as exc:
        raise ModelUnavailable(
            f"{PLUGIN}: {checkpoint.path} is an upstream BPT checkpoint, and the upstream code "
            "is not installed: put a checkout of https://github.com/whaohan/bpt on PYTHONPATH "
            "(with its requirements: x-transformers, ...) so that `from model.model import "
            f"MeshTransformer` works ({type(exc).__name__}: {exc})"
        ) from exc
    try:
        # config/BPT-open-8k-8-16.yaml, as upstream main.py passes it
        net = MeshTransformer(
            dim=1024,
            attn_depth=24,
            max_seq_len=UPSTREAM_MAX_SEQ_LEN,
            dropout=0.0,
            mode="vertices",
            num_discrete_coors=GRID,
            block_size=BLOCK_SIZE,
            offset_size=OFFSET_SIZE,
            conditioned_on_pc=True,
            use_special_block=True,
            encoder_name="miche-256-feature",
            encoder_freeze=False,
        )
        load_state(net, checkpoint.state)
    except Exception as exc:
        raise ModelUnavailable(
            f"{PLUGIN}: cannot build upstream MeshTransformer from {checkpoint.path} "
            "(its point encoder reads miche/shapevae-256.yaml under the working directory): "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    return UpstreamBpt(net)


class BptGenerator(TokenMeshGenerator):
    """BPT per part; meshes in the unit part frame (see the module docstring)."""

    plugin = PLUGIN
    env_var = ENV_VAR
    points_per_part = POINTS
    input_scale = INPUT_SCALE
    output_to_unit = 1.0 / INPUT_SCALE
    eos_token = EOS
    vocab_size = VOCAB_SIZE
    upstream_key = "sos_token"
    upstream_name = "BPT"
    upstream_factory = staticmethod(_upstream_network)
    normalization = NORMALIZATION

    def __init__(self, config: BptConfig, network: TokenNetwork | None = None) -> None:
        super().__init__(config, network)

    def decode(self, content: IntArray) -> DecodedTriangles:
        return decode_patches(content)

    def dequantize(self, grid: IntArray) -> FloatArray:
        return dequantize(grid)
