"""What the autoregressive mesh generators (MeshAnything V2, BPT) share.

Both models read a fixed-size point cloud with normals in a normalized frame and emit one
token sequence per part, which a model-specific scheme decodes into triangles on a 128³
grid. This module holds the parts that do not depend on the scheme:

- model input: seeded resampling to the model's point count, AABB centring and scaling;
- row handling: content before the end-of-sequence token, triangle assembly (merging,
  degenerate/duplicate faces, face budget), outward winding;
- :class:`CloudToTokens`, the project's point-encoder → token-decoder network with a
  KV-cached ``generate``, and its checkpoint format;
- loading: weights path, device and dtype resolution, with errors that say what to set;
- :class:`TokenMeshGenerator`, the batching loop that isolates every part's failure.

torch is imported at the top of this module, so it must only be imported through a
registry target (``worker.pipeline.generate.meshanything:…`` or ``…bpt:…``), which the
light client never builds.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol, cast

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from torch import nn

from schemas.errors import ErrorCode, MeshragError
from worker.pipeline.generate import AutoregressiveConfig, PartOutcome, check_seeds
from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

#: Token a network emits for a row whose logits stopped being finite (NaN/inf).
NONFINITE_TOKEN = -2
#: What :class:`CloudToTokens` writes after a row has ended; decoders never read it.
AFTER_END = -1
#: The frame generator outputs are in: the part's resampled points centred on their box and
#: divided by their largest absolute coordinate (the ``hull`` generator's frame).
OUTPUT_FRAME = "aabb_center_max_abs_unit"
#: File names looked for, in order, when ``weights`` is a directory.
CHECKPOINT_NAMES = ("model.safetensors", "pytorch_model.bin", "model.pt", "model.bin")
CHECKPOINT_FORMAT = "meshrag.cloud_to_tokens/1"


class ModelUnavailable(MeshragError):
    """The network cannot be loaded (no weights, missing package, no CUDA...)."""

    code = ErrorCode.generation_failed


class PartRejected(ValueError):
    """A part the model cannot take (no points, no normals, not finite, zero size)."""


class DecodeError(ValueError):
    """A token row that does not describe a usable mesh."""


# -- model input ----------------------------------------------------------------------------


@dataclass(frozen=True)
class PartFrame:
    """How a part's points were normalized: ``unit = (world - centre) / half_extent``.

    centre : (3,) float, the centre of the resampled points' box; half_extent : their largest
    absolute coordinate after centring. The model input is ``unit * input_scale``.
    """

    centre: FloatArray
    half_extent: float

    def to_world(self, unit: FloatArray) -> FloatArray:
        """unit : (v,3) float in the output frame -> (v,3) float in the world frame."""
        return unit * self.half_extent + self.centre


def resample_indices(n: int, count: int, seed: int) -> IntArray:
    """``count`` indices into ``n`` points, seeded.

    Without replacement when there are enough points (as upstream's ``np.random.choice``);
    otherwise every point once and the remainder drawn with replacement.
    """
    if n < 1:
        raise PartRejected("part has no points")
    rng = np.random.default_rng(seed)
    if n >= count:
        return np.sort(rng.choice(n, count, replace=False)).astype(np.int64)
    extra = rng.choice(n, count - n, replace=True)
    return np.concatenate([np.arange(n), np.sort(extra)]).astype(np.int64)


def model_input(
    part: PointCloud, count: int, input_scale: float, seed: int
) -> tuple[np.ndarray, PartFrame]:
    """A part as the model reads it: (count,6) float32 ``[xyz, normal]``, and its frame.

    The points are resampled to ``count`` first, then centred on their box and divided by
    their largest absolute coordinate, times ``input_scale`` (MeshAnything V2: 0.9995, so
    max |xyz| = 0.9995; BPT: 0.95, so the longest side spans [-0.95, 0.95]). Normals are
    only renormalized: a translation and a uniform scale do not change them.
    Raises :class:`PartRejected` for a part the model cannot take.
    """
    if part.normals is None:
        raise PartRejected("part has no normals; this generator needs points with normals")
    pick = resample_indices(len(part), count, seed)
    points = np.asarray(part.points, dtype=np.float64)[pick]
    normals = np.asarray(part.normals, dtype=np.float64)[pick]
    if not np.all(np.isfinite(points)):
        raise PartRejected("part has non-finite coordinates")
    length = np.linalg.norm(normals, axis=1)
    if not np.all(np.isfinite(length)) or np.any(length < 1e-12):
        raise PartRejected("part has zero or non-finite normals")
    centre = (points.min(axis=0) + points.max(axis=0)) / 2.0
    centred = points - centre
    half_extent = float(np.abs(centred).max())
    if half_extent <= 0.0:
        raise PartRejected("all points of the part coincide")
    xyz = centred / half_extent * input_scale
    data = np.concatenate([xyz, normals / length[:, None]], axis=1).astype(np.float32)
    return data, PartFrame(centre=centre, half_extent=half_extent)


# -- token rows -> meshes -----------------------------------------------------------------


def tokens_before_eos(
    row: IntArray, eos: int, vocab_size: int, leading: Sequence[int] = ()
) -> IntArray:
    """The content of one generated row: what lies before its first ``eos``.

    row : (t,) int.  A leading token in ``leading`` (MeshAnything's predicted BOS) is dropped.
    Raises :class:`DecodeError` when the network went non-finite first, when there is no
    ``eos`` (the sequence hit the length limit: the mesh is cut off), when the content is
    empty, or when it holds a token outside ``[0, vocab_size)``.
    """
    ends = np.flatnonzero(row == eos)
    broken = np.flatnonzero(row == NONFINITE_TOKEN)
    if broken.size and (not ends.size or broken[0] < ends[0]):
        raise DecodeError(f"network produced non-finite logits at token {int(broken[0])}")
    if not ends.size:
        raise DecodeError(
            f"no end-of-sequence token within {len(row)} tokens; the mesh is cut off "
            "(raise max_new_tokens)"
        )
    content = row[: ends[0]]
    if content.size and int(content[0]) in leading:
        content = content[1:]
    if content.size == 0:
        raise DecodeError("empty token sequence: end-of-sequence came first")
    outside = np.flatnonzero((content < 0) | (content >= vocab_size))
    if outside.size:
        at = int(outside[0])
        raise DecodeError(
            f"token {int(content[at])} at position {at} is outside the vocabulary [0, {vocab_size})"
        )
    return content


@dataclass(frozen=True)
class AssembledMesh:
    """Faces on the integer grid, after cleaning. vertices : (v,3) int64; faces : (f,3) int64."""

    vertices: IntArray
    faces: IntArray
    decoded: int
    degenerate: int
    duplicate: int
    truncated: int


def assemble_faces(corners: IntArray, face_budget: int) -> AssembledMesh:
    """Triangles as decoded (corners : (f,3,3) int grid coordinates) -> an indexed mesh.

    Corners on the same grid point become one vertex; faces with a repeated vertex or zero
    area are dropped (exactly: the grid is integer), then repeated faces (the same vertex set,
    whatever the order) keep their first occurrence; the first ``face_budget`` faces in
    sequence order remain, and unreferenced vertices go.
    """
    corners = np.asarray(corners, dtype=np.int64).reshape(-1, 3, 3)
    decoded = len(corners)
    if decoded == 0:
        empty = np.zeros((0, 3), dtype=np.int64)
        return AssembledMesh(empty, empty, 0, 0, 0, 0)
    grid, inverse = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3).astype(np.int64)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area2 = np.cross(b - a, c - a)
    keep = (
        (faces[:, 0] != faces[:, 1])
        & (faces[:, 1] != faces[:, 2])
        & (faces[:, 0] != faces[:, 2])
        & np.any(area2 != 0, axis=1)
    )
    degenerate = int(decoded - keep.sum())
    faces = faces[keep]
    if len(faces):
        _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
        unique_faces = faces[np.sort(first)]
    else:
        unique_faces = faces
    duplicate = len(faces) - len(unique_faces)
    truncated = max(0, len(unique_faces) - face_budget)
    faces = unique_faces[:face_budget]
    used, compact = np.unique(faces, return_inverse=True)
    return AssembledMesh(
        vertices=grid[used],
        faces=compact.reshape(-1, 3).astype(np.int64),
        decoded=decoded,
        degenerate=degenerate,
        duplicate=duplicate,
        truncated=truncated,
    )


def orient_outward(vertices: FloatArray, faces: IntArray) -> IntArray:
    """Faces rewound consistently, outward per connected body (as upstream's ``fix_normals``).

    vertices : (v,3) float; faces : (f,3) int64.  Returns (f,3) int64 on the same vertices.
    """
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_normals(mesh, multibody=True)
    return np.asarray(mesh.faces, dtype=np.int64)


# -- the network ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Architecture:
    """The shape of a :class:`CloudToTokens`; stored in its checkpoints.

    ``conditioning``: "prefix" puts the point latents before the tokens in one causal
    sequence (MeshAnything V2's OPT decoder); "cross" has the tokens cross-attend to them
    (BPT's x-transformers decoder). ``max_positions`` counts every decoder input position,
    the prefix included.
    """

    vocab_size: int
    eos_token: int
    conditioning: Literal["prefix", "cross"]
    width: int = 512
    heads: int = 8
    encoder_layers: int = 2
    decoder_layers: int = 8
    latents: int = 257
    max_positions: int = 10_341
    point_features: int = 6

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ValueError(f"width {self.width} is not a multiple of heads {self.heads}")
        if not 0 <= self.eos_token < self.vocab_size:
            raise ValueError(f"eos_token {self.eos_token} outside vocab_size {self.vocab_size}")
        if self.conditioning not in ("prefix", "cross"):
            raise ValueError(f"conditioning must be 'prefix' or 'cross', got {self.conditioning!r}")


Cache = dict[str, torch.Tensor]


class _Attention(nn.Module):
    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(width, width)
        self.key_value = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, t, w = x.shape
        return x.view(b, t, self.heads, w // self.heads).transpose(1, 2)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        cache: Cache | None = None,
        causal: bool = False,
    ) -> torch.Tensor:
        """x : (b,t,w). Self-attention when ``memory`` is None (keys appended to ``cache``),
        else cross-attention to memory : (b,s,w) (its keys computed once into ``cache``)."""
        q = self._split(self.query(x))
        if memory is not None:
            if cache is not None and "k" in cache:
                k, v = cache["k"], cache["v"]
            else:
                k, v = (self._split(t) for t in self.key_value(memory).chunk(2, dim=-1))
                if cache is not None:
                    cache["k"], cache["v"] = k, v
            causal = False
        else:
            k, v = (self._split(t) for t in self.key_value(x).chunk(2, dim=-1))
            if cache is not None:
                if "k" in cache:
                    k = torch.cat([cache["k"], k], dim=2)
                    v = torch.cat([cache["v"], v], dim=2)
                cache["k"], cache["v"] = k, v
        mask = None
        if causal and q.shape[2] > 1:
            # Queries are the last t of the keys: each sees the keys up to its own position.
            tq, tk = q.shape[2], k.shape[2]
            mask = torch.ones(tq, tk, dtype=torch.bool, device=x.device).tril(diagonal=tk - tq)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        b, _, t, _ = y.shape
        return self.out(y.transpose(1, 2).reshape(b, t, -1))


class _Block(nn.Module):
    """Pre-norm transformer block: self-attention, optional cross-attention, MLP."""

    def __init__(self, width: int, heads: int, cross: bool) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(width)
        self.self_attention = _Attention(width, heads)
        self.norm_cross = nn.LayerNorm(width) if cross else None
        self.cross_attention = _Attention(width, heads) if cross else None
        self.norm_mlp = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        cache: dict[str, Cache] | None = None,
        causal: bool = True,
    ) -> torch.Tensor:
        own = None if cache is None else cache.setdefault("self", {})
        x = x + self.self_attention(self.norm_self(x), cache=own, causal=causal)
        if self.cross_attention is not None and self.norm_cross is not None:
            if memory is None:
                raise ValueError("a cross-attending block needs memory")
            other = None if cache is None else cache.setdefault("cross", {})
            x = x + self.cross_attention(self.norm_cross(x), memory=memory, cache=other)
        return x + self.mlp(self.norm_mlp(x))


class PointEncoder(nn.Module):
    """Points with normals -> latent tokens: learned queries read the embedded points
    (Perceiver-style, as Michelangelo's shape encoder both upstream models use)."""

    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        w = arch.width
        self.embed = nn.Sequential(nn.Linear(arch.point_features, w), nn.GELU(), nn.Linear(w, w))
        self.queries = nn.Parameter(torch.randn(arch.latents, w) * 0.02)
        self.read = _Block(w, arch.heads, cross=True)
        self.layers = nn.ModuleList(
            _Block(w, arch.heads, cross=False) for _ in range(arch.encoder_layers)
        )
        self.norm = nn.LayerNorm(w)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points : (b,n,point_features) -> (b,latents,width)."""
        features = self.embed(points)
        x = self.queries.unsqueeze(0).expand(points.shape[0], -1, -1)
        x = self.read(x, memory=features, causal=False)
        for layer in self.layers:
            x = layer(x, causal=False)
        out: torch.Tensor = self.norm(x)
        return out


def filter_logits(logits: torch.Tensor, top_k: int, top_p: float) -> torch.Tensor:
    """logits : (b,v) float -> the same with everything outside top-k / top-p set to -inf."""
    if 0 < top_k < logits.shape[-1]:
        kth = torch.topk(logits, top_k, dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if top_p < 1.0:
        ordered, order = torch.sort(logits, dim=-1, descending=True)
        probs = torch.softmax(ordered, dim=-1)
        # Drop a token once the mass before it already exceeds top_p; the best always stays.
        drop = torch.cumsum(probs, dim=-1) - probs > top_p
        ordered = ordered.masked_fill(drop, float("-inf"))
        logits = torch.full_like(logits, float("-inf")).scatter(-1, order, ordered)
    return logits


def next_tokens(
    logits: torch.Tensor,
    temperature: float,
    top_k: int,
    top_p: float,
    generators: Sequence[torch.Generator] | None,
) -> torch.Tensor:
    """logits : (b,v) float -> (b,) long: argmax when temperature is 0, else a sample.

    With ``generators`` (one per row), row i is drawn from ``generators[i]`` alone, so its
    token does not depend on the other rows; with None, all rows from torch's global one.
    """
    if temperature <= 0.0:
        return logits.argmax(dim=-1)
    probs = torch.softmax(filter_logits(logits / temperature, top_k, top_p), dim=-1)
    if generators is None:
        return torch.multinomial(probs, 1).squeeze(1)
    if len(generators) != len(probs):
        raise ValueError(f"{len(generators)} generators for {len(probs)} rows of logits")
    # One draw per row: a batched multinomial would share one stream across the rows.
    picks = [
        torch.multinomial(row, 1, generator=g) for row, g in zip(probs, generators, strict=True)
    ]
    return torch.cat(picks)


class CloudToTokens(nn.Module):
    """Point encoder -> autoregressive token decoder, the interface both generators call.

    ``generate(points (b,n,6), ...)`` returns (b,t) long token ids: each row is what the
    network emitted up to and including its end-of-sequence token, :data:`NONFINITE_TOKEN`
    where its logits went non-finite, and :data:`AFTER_END` after either.
    """

    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        self.architecture = arch
        w = arch.width
        self.cloud_encoder = PointEncoder(arch)
        self.token_embed = nn.Embedding(arch.vocab_size, w)
        self.position_embed = nn.Embedding(arch.max_positions, w)
        self.start = nn.Parameter(torch.randn(w) * 0.02)
        cross = arch.conditioning == "cross"
        self.token_decoder = nn.ModuleList(
            _Block(w, arch.heads, cross=cross) for _ in range(arch.decoder_layers)
        )
        self.final_norm = nn.LayerNorm(w)
        self.head = nn.Linear(w, arch.vocab_size)

    @property
    def _prefix(self) -> int:
        return self.architecture.latents if self.architecture.conditioning == "prefix" else 0

    @property
    def token_capacity(self) -> int:
        """The most tokens one ``generate`` can emit (position embeddings run out after)."""
        return self.architecture.max_positions - self._prefix

    def _decode(
        self,
        x: torch.Tensor,
        offset: int,
        memory: torch.Tensor,
        caches: list[dict[str, Cache]] | None,
    ) -> torch.Tensor:
        positions = torch.arange(offset, offset + x.shape[1], device=x.device)
        x = x + self.position_embed(positions)
        cross = memory if self.architecture.conditioning == "cross" else None
        for i, block in enumerate(self.token_decoder):
            x = block(x, memory=cross, cache=None if caches is None else caches[i], causal=True)
        out: torch.Tensor = self.head(self.final_norm(x))
        return out

    def _first_inputs(self, memory: torch.Tensor) -> torch.Tensor:
        start = self.start.view(1, 1, -1).expand(memory.shape[0], 1, -1).to(memory.dtype)
        return torch.cat([memory, start], dim=1) if self._prefix else start

    def forward(self, points: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: points (b,n,6), tokens (b,t) long -> logits (b,t+1,vocab); row
        ``i`` predicts token ``i`` (the last one what follows the sequence)."""
        memory = self.cloud_encoder(points)
        x = torch.cat([self._first_inputs(memory), self.token_embed(tokens)], dim=1)
        return self._decode(x, 0, memory, None)[:, self._prefix :]

    @torch.no_grad()
    def generate(
        self,
        points: torch.Tensor,
        *,
        max_new_tokens: int,
        temperature: float = 0.0,
        top_k: int = 0,
        top_p: float = 1.0,
        seeds: Sequence[int] | None = None,
    ) -> torch.Tensor:
        """points : (b,n,6) -> (b,t) long, t <= min(max_new_tokens, token_capacity).

        seeds : (b,) int, one per row (None: 0 for every row). Each row samples from its
        own ``torch.Generator`` seeded with its seed, so a row's tokens are the same alone
        or batched with any other rows (up to the float rounding of batched kernels).
        """
        arch = self.architecture
        batch = points.shape[0]
        seeds = [0] * batch if seeds is None else list(seeds)
        if len(seeds) != batch:
            raise ValueError(f"{len(seeds)} seeds for a batch of {batch} rows: need one per row")
        limit = min(max_new_tokens, self.token_capacity)
        memory = self.cloud_encoder(points)
        device = points.device
        rngs = (
            [torch.Generator(device=device).manual_seed(s) for s in seeds]
            if temperature > 0.0
            else None
        )
        out = torch.full((batch, limit), AFTER_END, dtype=torch.long, device=device)
        finished = torch.zeros(batch, dtype=torch.bool, device=device)
        caches: list[dict[str, Cache]] = [{} for _ in self.token_decoder]
        x = self._first_inputs(memory)
        offset = 0
        for t in range(limit):
            logits = self._decode(x, offset, memory, caches)[:, -1].float()
            offset += x.shape[1]
            broken = ~torch.isfinite(logits).all(dim=-1)
            pick = next_tokens(
                logits.masked_fill(broken[:, None], 0.0), temperature, top_k, top_p, rngs
            )
            pick = torch.where(broken, torch.full_like(pick, NONFINITE_TOKEN), pick)
            pick = torch.where(finished, torch.full_like(pick, AFTER_END), pick)
            out[:, t] = pick
            finished |= (pick == arch.eos_token) | broken
            if bool(finished.all()):
                return out[:, : t + 1]
            x = self.token_embed(pick.clamp(0, arch.vocab_size - 1)).unsqueeze(1)
        return out


class TokenNetwork(Protocol):
    """What a generator calls: :class:`CloudToTokens`, an upstream adapter, or a test stub.

    ``generate`` takes points (b,n,6) and ``seeds``, one per row, and returns (b,t) long.
    A network whose rows share one random generator (it cannot give each row its own
    stream) says so with a true ``shares_rng`` attribute; the generator then runs sampled
    rows one by one when ``isolate_rows`` is on.
    """

    def generate(
        self,
        points: torch.Tensor,
        *,
        max_new_tokens: int,
        temperature: float,
        top_k: int,
        top_p: float,
        seeds: Sequence[int],
    ) -> torch.Tensor: ...


# -- checkpoints and loading ----------------------------------------------------------------


@dataclass
class Checkpoint:
    """A state dict read from disk, with the project architecture when it carries one."""

    path: Path
    state: dict[str, torch.Tensor]
    architecture: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(network: CloudToTokens, path: Path) -> None:
    """Write ``network`` as a meshrag checkpoint: ``.safetensors`` (architecture in the
    metadata; needs the safetensors package) or a torch file (``.pt``/``.bin``)."""
    arch = asdict(network.architecture)
    state = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    if path.suffix == ".safetensors":
        save_file = _safetensors("save_file", path)
        save_file(
            state,
            str(path),
            metadata={"format": CHECKPOINT_FORMAT, "architecture": json.dumps(arch)},
        )
    else:
        torch.save({"format": CHECKPOINT_FORMAT, "architecture": arch, "state_dict": state}, path)


def _safetensors(name: str, path: Path) -> Callable[..., Any]:
    try:
        import safetensors.torch as st
    except ImportError:
        raise ModelUnavailable(
            f"{path} holds safetensors data but the safetensors package is not installed: "
            "pip install 'safetensors>=0.4', or use a .pt/.bin checkpoint"
        ) from None
    fn: Callable[..., Any] = getattr(st, name)
    return fn


def checkpoint_file(path: Path) -> Path:
    """The weights file at ``path``: the path itself, or the checkpoint inside a directory."""
    if path.is_file():
        return path
    for name in CHECKPOINT_NAMES:
        if (path / name).is_file():
            return path / name
    found = sorted(
        p
        for p in path.iterdir()
        if p.suffix in (".safetensors", ".pt", ".bin", ".pth") and p.is_file()
    )
    if len(found) == 1:
        return found[0]
    raise ModelUnavailable(
        f"no single checkpoint in {path}: expected one of {', '.join(CHECKPOINT_NAMES)} "
        f"or exactly one .safetensors/.pt/.bin/.pth file, found {[p.name for p in found]}"
    )


def is_safetensors(file: Path) -> bool:
    """Whether ``file`` holds safetensors data, whatever its name (MeshAnything V2's
    released ``350m.pth`` is one): a little-endian u64 header length, then a JSON header."""
    with file.open("rb") as fh:
        head = fh.read(9)
    if len(head) < 9 or head[8:9] != b"{":
        return False
    return 0 < int.from_bytes(head[:8], "little") <= file.stat().st_size - 8


#: a refused global, as torch's weights-only unpickler names it
_REFUSED_GLOBAL = re.compile(r"GLOBAL ([\w.]+) was not an allowed global")
#: at most this many stand-ins per checkpoint (each costs one more read of the file)
MAX_STAND_INS = 32


class StandIn:
    """An inert stand-in for a class a checkpoint pickles beside its tensors (DeepSpeed's
    loss scaler and stage enum in BPT's released file): made with any arguments, it keeps
    nothing, and its module is never imported."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


def load_torch_file(file: Path) -> Any:
    """``torch.load(file, weights_only=True)``, with the non-torch classes it refuses read
    as :class:`StandIn` subclasses (scoped to this call; no checkpoint code ever runs, and
    the tensors load as they are). A refused torch global is an error as it was."""
    import pickle

    stand_ins: list[Any] = []
    while True:
        try:
            with torch.serialization.safe_globals(stand_ins):
                return torch.load(file, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            found = _REFUSED_GLOBAL.search(str(exc))
            name = found.group(1) if found else None
            if name is None or name.startswith("torch") or len(stand_ins) >= MAX_STAND_INS:
                raise
            stand_ins.append((type(name.rsplit(".", 1)[-1], (StandIn,), {}), name))


def load_state(network: Any, state: dict[str, torch.Tensor]) -> None:
    """``network.load_state_dict(state)``, strict but for tied parameters: a key the file
    lacks is fine when its parameter shares storage with one the file has (an OPT
    ``lm_head`` tied to its embedding, which safetensors saves once, as upstream's
    ``safetensors.torch.load_model`` allows). Any other missing or unexpected key raises."""
    result = network.load_state_dict(state, strict=False)
    params = dict(network.state_dict(keep_vars=True))
    loaded = {params[k].data_ptr() for k in state if k in params}
    missing = [k for k in result.missing_keys if params[k].data_ptr() not in loaded]
    if missing or result.unexpected_keys:
        raise RuntimeError(
            f"the checkpoint does not fit the network: missing {missing[:8]}, "
            f"unexpected {list(result.unexpected_keys)[:8]}"
        )


def read_checkpoint(path: Path) -> Checkpoint:
    """Tensors (and the meshrag architecture, if any) from a weights file or directory.

    A safetensors file is told by its bytes, not its name. torch files load with
    ``weights_only=True`` (:func:`load_torch_file`): no code in a checkpoint ever runs. A
    torch file may hold the state dict itself, or a dict with it under
    ``state_dict``/``model``.
    """
    file = checkpoint_file(path)
    if file.suffix == ".safetensors" or is_safetensors(file):
        safe_open = _safetensors("safe_open", file)
        with safe_open(str(file), framework="pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
        arch = json.loads(meta["architecture"]) if meta.get("format") == CHECKPOINT_FORMAT else None
        return Checkpoint(file, state, arch)
    try:
        raw = load_torch_file(file)
    except Exception as exc:
        raise ModelUnavailable(
            f"cannot read {file} as a torch checkpoint with weights_only=True: "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(raw, dict):
        raise ModelUnavailable(f"{file} holds a {type(raw).__name__}, not a state dict")
    if raw.get("format") == CHECKPOINT_FORMAT:
        return Checkpoint(file, dict(raw["state_dict"]), dict(raw["architecture"]))
    for key in ("state_dict", "model"):
        if isinstance(raw.get(key), dict):
            rest = {k: v for k, v in raw.items() if k != key}
            return Checkpoint(file, dict(raw[key]), None, rest)
    return Checkpoint(file, {k: v for k, v in raw.items() if isinstance(v, torch.Tensor)})


def resolve_weights(
    path: Path | None, *, plugin: str, env_var: str, kind: str = "generator"
) -> Path:
    """The configured weights path, or a :class:`ModelUnavailable` naming what to set
    (``kind``: whose config holds the field, generator or segmenter)."""
    hint = (
        f"set the {kind} config field 'weights' or the environment variable {env_var} "
        "to a local checkpoint file or directory (weights are never downloaded)"
    )
    if path is None:
        raise ModelUnavailable(f"{plugin}: no weights configured; {hint}")
    path = path.expanduser()
    if not path.exists():
        raise ModelUnavailable(f"{plugin}: weights path {path} does not exist; {hint}")
    return path


def resolve_device(device: str, *, plugin: str = "", kind: str = "generator") -> torch.device:
    if device == "cuda" and not torch.cuda.is_available():
        raise ModelUnavailable(
            f"{plugin + ': ' if plugin else ''}device 'cuda' was requested but CUDA is not "
            f"available to torch; set the {kind} config field device: cpu (slow) or run on "
            "a GPU worker"
        )
    return torch.device(device)


def resolve_dtype(dtype: str, device: torch.device) -> torch.dtype:
    """'auto' is float16 on CUDA (as both upstream inference scripts) and float32 on CPU."""
    if dtype == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    resolved: torch.dtype = getattr(torch, dtype)
    return resolved


def build_project_network(
    checkpoint: Checkpoint, *, plugin: str, vocab_size: int, eos_token: int
) -> CloudToTokens:
    """A :class:`CloudToTokens` with the checkpoint's weights, checked against the scheme."""
    if checkpoint.architecture is None:
        raise ValueError("not a meshrag checkpoint")
    arch = Architecture(**checkpoint.architecture)
    if arch.vocab_size != vocab_size or arch.eos_token != eos_token:
        raise ModelUnavailable(
            f"{plugin}: checkpoint {checkpoint.path} is for a vocabulary of {arch.vocab_size} "
            f"(eos {arch.eos_token}); this scheme needs {vocab_size} (eos {eos_token})"
        )
    network = CloudToTokens(arch)
    try:
        network.load_state_dict(checkpoint.state, strict=True)
    except RuntimeError as exc:
        raise ModelUnavailable(
            f"{plugin}: checkpoint {checkpoint.path} does not fit: {exc}"
        ) from exc
    return network


# -- the generator loop ---------------------------------------------------------------------


@dataclass(frozen=True)
class DecodedTriangles:
    """corners : (f,3,3) int64 grid coordinates; complete : False when decoding stopped at a
    malformed token or left a partial vertex/triangle (what came before is kept)."""

    corners: IntArray
    complete: bool = True


class TokenMeshGenerator:
    """Normalize each part, run the network once per ``batch_size`` parts, decode each row.

    Subclasses fix the scheme: the class constants below, ``upstream_factory`` and
    ``decode``/``dequantize``. Meshes come back in :data:`OUTPUT_FRAME` (see
    :class:`PartFrame`); ``meta`` carries ``center_*`` and ``scale`` to go back to the world.
    """

    plugin: ClassVar[str]
    env_var: ClassVar[str]
    points_per_part: ClassVar[int]
    input_scale: ClassVar[float]  # model input = unit frame * input_scale
    output_to_unit: ClassVar[float]  # unit frame = model output frame * output_to_unit
    eos_token: ClassVar[int]
    vocab_size: ClassVar[int]
    leading_tokens: ClassVar[tuple[int, ...]] = ()
    normalization: ClassVar[str]
    upstream_key: ClassVar[str]  # a state-dict key that marks an upstream checkpoint
    upstream_name: ClassVar[str]

    output_frame: ClassVar[str] = OUTPUT_FRAME

    def __init__(self, config: AutoregressiveConfig, network: TokenNetwork | None = None) -> None:
        self.config = config
        self.device = resolve_device(config.device, plugin=self.plugin)
        self.dtype = resolve_dtype(config.dtype, self.device)
        self.network: TokenNetwork = (
            network if network is not None else self.load_network(config, self.device, self.dtype)
        )

    @classmethod
    def load_network(
        cls,
        config: AutoregressiveConfig,
        device: torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> TokenNetwork:
        """The network from ``config.weights`` (or ``$env_var``); nothing is downloaded."""
        return load_token_network(
            config,
            plugin=cls.plugin,
            env_var=cls.env_var,
            vocab_size=cls.vocab_size,
            eos_token=cls.eos_token,
            upstream_key=cls.upstream_key,
            upstream_name=cls.upstream_name,
            upstream=cls.upstream_factory,
            device=device,
            dtype=dtype,
        )

    # scheme hooks
    @staticmethod
    def upstream_factory(checkpoint: Checkpoint) -> Any:
        """The adapter for an upstream checkpoint (needs the upstream package)."""
        raise NotImplementedError

    def decode(self, content: IntArray) -> DecodedTriangles:
        raise NotImplementedError

    def dequantize(self, grid: IntArray) -> FloatArray:
        raise NotImplementedError

    # the loop
    def generate(self, batch: list[PointCloud], seeds: Sequence[int]) -> list[PartOutcome]:
        """One outcome per part, same order; a failing part gets ``error`` and no mesh.

        ``seeds[i]`` is part i's seed, for its resampling and its network row; ValueError
        unless ``len(seeds) == len(batch)``.
        """
        check_seeds(batch, seeds)
        outcomes: list[PartOutcome | None] = [None] * len(batch)
        ready: list[tuple[int, np.ndarray, PartFrame]] = []
        for i, part in enumerate(batch):
            try:
                data, frame = model_input(part, self.points_per_part, self.input_scale, seeds[i])
            except PartRejected as exc:
                outcomes[i] = PartOutcome(mesh=None, error=str(exc))
            else:
                ready.append((i, data, frame))
        size = self.config.batch_size
        for start in range(0, len(ready), size):
            chunk = ready[start : start + size]
            rows = self._run([data for _, data, _ in chunk], [seeds[i] for i, _, _ in chunk])
            for (i, _, frame), row in zip(chunk, rows, strict=True):
                if isinstance(row, str):
                    outcomes[i] = PartOutcome(mesh=None, error=row)
                else:
                    outcomes[i] = self._outcome(row, frame, len(batch[i]))
        return [o if o is not None else PartOutcome(None, "not generated") for o in outcomes]

    def _isolated(self) -> bool:
        """Whether rows run one by one: the network shares one generator across its batch
        (``shares_rng``), sampling is on, and config ``isolate_rows`` asks for rows whose
        tokens depend on their own seed only."""
        shared = bool(getattr(self.network, "shares_rng", False))
        return shared and self.config.isolate_rows and self.config.temperature > 0

    def _call(self, inputs: list[np.ndarray], seeds: list[int]) -> list[np.ndarray]:
        points = torch.from_numpy(np.stack(inputs)).to(self.device, self.dtype)
        tokens = self.network.generate(
            points,
            max_new_tokens=self.config.max_new_tokens,
            temperature=self.config.temperature,
            top_k=self.config.top_k,
            top_p=self.config.top_p,
            seeds=seeds,
        )
        rows = tokens.detach().to("cpu", torch.long).numpy()
        if rows.ndim != 2 or rows.shape[0] != len(inputs):
            raise RuntimeError(
                f"network returned tokens of shape {rows.shape} for {len(inputs)} parts"
            )
        return list(rows)

    def _run(self, inputs: list[np.ndarray], seeds: list[int]) -> list[np.ndarray | str]:
        """Token rows (or an error per row) for one network batch; ``seeds``: one per row."""
        if len(inputs) > 1 and self._isolated():  # each row alone, failing alone
            return [self._run([data], [s])[0] for data, s in zip(inputs, seeds, strict=True)]
        try:
            return list(self._call(inputs, seeds))
        # A batch the network cannot run (out of memory, a bad row) is retried part by part,
        # so that only the parts that fail alone are lost.
        except Exception as exc:
            if len(inputs) == 1:
                return [f"network failed: {type(exc).__name__}: {exc}"]
        return [self._run([data], [s])[0] for data, s in zip(inputs, seeds, strict=True)]

    def _outcome(self, row: np.ndarray, frame: PartFrame, n_points: int) -> PartOutcome:
        try:
            content = tokens_before_eos(row, self.eos_token, self.vocab_size, self.leading_tokens)
            decoded = self.decode(content)
            mesh = assemble_faces(decoded.corners, self.config.face_budget)
            if len(mesh.faces) == 0:
                raise DecodeError(
                    f"no valid faces in {len(content)} tokens "
                    f"({mesh.decoded} decoded, {mesh.degenerate} degenerate)"
                )
            vertices = self.dequantize(mesh.vertices) * self.output_to_unit
            if not np.all(np.isfinite(vertices)):
                raise DecodeError("decoded vertices are not finite")
            faces = orient_outward(vertices, mesh.faces)
        # One bad row must never spoil the batch: whatever decoding raises is that part's error.
        except Exception as exc:
            message = str(exc) if isinstance(exc, DecodeError) else f"{type(exc).__name__}: {exc}"
            return PartOutcome(mesh=None, error=f"decode failed: {message}")
        meta = {
            "center_x": float(frame.centre[0]),
            "center_y": float(frame.centre[1]),
            "center_z": float(frame.centre[2]),
            "scale": frame.half_extent,
            "points": float(n_points),
            "tokens": float(len(content)),
            "faces_decoded": float(mesh.decoded),
            "faces_degenerate": float(mesh.degenerate),
            "faces_duplicate": float(mesh.duplicate),
            "faces_truncated": float(mesh.truncated),
            "complete": float(decoded.complete),
        }
        return PartOutcome(
            mesh=MeshData(np.ascontiguousarray(vertices, dtype=np.float64), faces, meta=meta)
        )


__all__ = [
    "AFTER_END",
    "NONFINITE_TOKEN",
    "OUTPUT_FRAME",
    "Architecture",
    "CloudToTokens",
    "DecodeError",
    "DecodedTriangles",
    "ModelUnavailable",
    "PartFrame",
    "PartRejected",
    "TokenMeshGenerator",
    "TokenNetwork",
    "assemble_faces",
    "build_project_network",
    "model_input",
    "read_checkpoint",
    "resample_indices",
    "resolve_weights",
    "save_checkpoint",
    "tokens_before_eos",
]


def load_token_network(
    config: AutoregressiveConfig,
    *,
    plugin: str,
    env_var: str,
    vocab_size: int,
    eos_token: int,
    upstream_key: str,
    upstream_name: str,
    upstream: Callable[[Checkpoint], Any],
    device: torch.device | None = None,
    dtype: torch.dtype | None = None,
) -> TokenNetwork:
    """The network from ``config.weights`` (or ``$env_var``), on its device.

    A meshrag checkpoint (:func:`save_checkpoint`) builds :class:`CloudToTokens`; an
    upstream checkpoint (recognised by ``upstream_key`` in its state dict) goes through
    ``upstream``, which needs the upstream package. Nothing is downloaded.
    """
    path = resolve_weights(config.weights, plugin=plugin, env_var=env_var)
    device = device or resolve_device(config.device)
    dtype = dtype or resolve_dtype(config.dtype, device)
    checkpoint = read_checkpoint(path)
    if checkpoint.architecture is not None:
        network = build_project_network(
            checkpoint, plugin=plugin, vocab_size=vocab_size, eos_token=eos_token
        )
        network.to(device=device, dtype=dtype).eval()
        return network
    if upstream_key not in checkpoint.state:
        raise ModelUnavailable(
            f"{plugin}: {checkpoint.path} is neither a meshrag checkpoint nor an upstream "
            f"{upstream_name} one (no {upstream_key!r})"
        )
    adapter = upstream(checkpoint)
    adapter.net.to(device=device, dtype=dtype).eval()
    return cast(TokenNetwork, adapter)
