"""The ``trellis`` lifter: TRELLIS image-to-3D and text-to-3D, from local weights (GPU).

The upstream package (github.com/microsoft/TRELLIS, ``trellis.pipelines``) is imported only
when a lift first needs it; torch likewise, so this module imports on a CPU box without
either. Its calling sequence (``trellis/pipelines/trellis_image_to_3d.py``,
``…/trellis_text_to_3d.py``) is followed stage by stage rather than through ``run``, so
that both the sparse structure and the decoded mesh come back:

- one image: ``preprocess_image`` → ``get_cond([image])`` → ``torch.manual_seed(seed)`` →
  ``sample_sparse_structure`` → ``sample_slat`` → ``decode_slat(formats=["mesh"])``;
- several images (as ``run_multi_image``): every image preprocessed, one batched
  ``get_cond(images)`` whose ``neg_cond`` is cut to its first row, the seed, then each
  sampler run inside ``inject_sampler_multi_image(…, mode)`` (``stochastic``: one view per
  step, in turn; ``multidiffusion``: the views' predictions averaged at every step);
- text: ``get_cond([text])`` → seed → the same three stages.

Sampler ``steps`` and ``cfg_strength`` come from the config; what the config does not set
(``cfg_interval``, ``rescale_t``) stays as the model's ``pipeline.json`` has it.

Frames. TRELLIS works Z up on [−0.5, 0.5]³: the sparse structure is ``coords (N,4) =
(batch, x, y, z)`` on the SLAT grid (64³), and the mesh decoder's vertices lie in the same
cube. Both are turned Y up by (x, y, z) → (x, z, −y), the rotation upstream's ``to_glb``
applies on export. It is proper (determinant +1), so the faces keep their order and stay
wound as the decoder wound them. When ``config.resolution`` is not the model's grid, the
occupancy is resampled (:func:`resample_structure`).

Preprocessing is upstream's, given an alpha channel: an image whose alpha is not all 255
is cut out by its alpha; a fully opaque one first gets an alpha from the border-colour
silhouette the visual hull uses, so upstream's ``rembg`` background removal (whose
``u2net`` weights it would download) is never reached. Loading reads the model folder
(``pipeline.json``, ``ckpts/``) with the Hugging Face libraries held offline; the image
model's DINOv2 encoder comes from the torch hub cache and the text model's CLIP encoder
from the Hugging Face cache, so both must be there beforehand.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from schemas.errors import GenerationFailed
from worker.pipeline.lift import ImageView, LiftResult, TrellisConfig
from worker.pipeline.lift.sparse import SparseStructure, from_trellis_coords, zup_to_yup
from worker.pipeline.plugins import hub_offline
from worker.pipeline.types import IntArray, MeshData

if TYPE_CHECKING:
    from PIL import Image

PLUGIN = "trellis"
IMAGE_ENV_VAR = "MESHRAG_TRELLIS_IMAGE_PATH"
TEXT_ENV_VAR = "MESHRAG_TRELLIS_TEXT_PATH"
#: the SLAT grid of every released TRELLIS model; read from the pipeline when it says
MODEL_RESOLUTION = 64
MAX_VIEWS = 8
#: upstream's preprocess_image crops to the pixels with alpha above 0.8 * 255
OPAQUE_ALPHA = 0.8 * 255

PipelineKind = Literal["image", "text"]


class TrellisUnavailable(GenerationFailed, RuntimeError):
    """The TRELLIS pipeline cannot be loaded (no weights, no package, no CUDA...)."""


@dataclass(frozen=True)
class _Model:
    kind: PipelineKind
    upstream_class: str
    env_var: str
    field: str
    folder: str  # the released model a folder usually holds
    name: str  # what ``LiftResult.meta["model"]`` says


_MODELS: dict[PipelineKind, _Model] = {
    "image": _Model(
        "image",
        "TrellisImageTo3DPipeline",
        IMAGE_ENV_VAR,
        "image_model",
        "TRELLIS-image-large",
        "trellis-image",
    ),
    "text": _Model(
        "text",
        "TrellisTextTo3DPipeline",
        TEXT_ENV_VAR,
        "text_model",
        "TRELLIS-text-large (or -base, -xlarge)",
        "trellis-text",
    ),
}

# One pipeline per (kind, folder, device) in a process: loading takes minutes and GBs.
_PIPELINES: dict[tuple[PipelineKind, str, str], Any] = {}
_LOAD_LOCK = threading.Lock()
# inject_sampler_multi_image swaps a method on the shared sampler: one lift at a time.
_RUN_LOCK = threading.Lock()
#: upstream's SLAT guidance per pipeline (its example.py and example_text.py)
SLAT_CFG = {"image": 3.0, "text": 7.5}


def model_folder(path: Path | None, kind: PipelineKind) -> Path:
    """The configured model folder, or a :class:`TrellisUnavailable` naming what to set."""
    model = _MODELS[kind]
    hint = (
        f"set the lifter config field {model.field!r} or the environment variable "
        f"{model.env_var} to a local {model.folder} folder holding pipeline.json and "
        "ckpts/ (weights are never downloaded)"
    )
    if path is None:
        raise TrellisUnavailable(f"{PLUGIN}: no {kind} model configured; {hint}")
    path = path.expanduser()
    if not path.exists():
        raise TrellisUnavailable(f"{PLUGIN}: {kind} model folder {path} does not exist; {hint}")
    if not (path / "pipeline.json").is_file():
        raise TrellisUnavailable(f"{PLUGIN}: {path} has no pipeline.json; {hint}")
    return path


def load_pipeline(config: TrellisConfig, kind: PipelineKind) -> Any:
    """The upstream pipeline for ``kind`` on ``config.device``, loaded once per process."""
    model = _MODELS[kind]
    path = model_folder(config.image_model if kind == "image" else config.text_model, kind)
    key = (kind, str(path.resolve()), config.device)
    with _LOAD_LOCK:
        if key in _PIPELINES:
            return _PIPELINES[key]
        import torch

        try:
            import trellis.pipelines as upstream
        except ImportError as exc:
            raise TrellisUnavailable(
                f"{PLUGIN}: the upstream `trellis` package cannot be imported: clone "
                "https://github.com/microsoft/TRELLIS, install its dependencies with its "
                "setup.sh (--basic --xformers or --flash-attn --spconv --kaolin --nvdiffrast) "
                "and put the checkout on PYTHONPATH so that `import trellis.pipelines` works "
                f"({type(exc).__name__}: {exc})"
            ) from exc
        if config.device.startswith("cuda") and not torch.cuda.is_available():
            raise TrellisUnavailable(
                f"{PLUGIN}: device {config.device!r} was requested but CUDA is not available "
                "to torch; run on a GPU worker"
            )
        try:
            with hub_offline():
                pipeline = getattr(upstream, model.upstream_class).from_pretrained(str(path))
            pipeline.to(torch.device(config.device))  # upstream's ``to`` returns None
        except Exception as exc:
            raise TrellisUnavailable(
                f"{PLUGIN}: cannot load {model.upstream_class} from {path} (every model "
                "pipeline.json names must be in the folder or the Hugging Face cache, and "
                "the conditioning encoder in its cache: DINOv2 in the torch hub's for "
                f"images, CLIP in Hugging Face's for text): {type(exc).__name__}: {exc}"
            ) from exc
        _PIPELINES[key] = pipeline
        return pipeline


def grid_resolution(pipeline: Any) -> int:
    """The grid the pipeline's sparse structure lives on (its SLAT flow model's)."""
    flow = getattr(pipeline, "models", {}).get("slat_flow_model")
    return int(getattr(flow, "resolution", MODEL_RESOLUTION))


def to_pil(view: ImageView) -> Image.Image:
    """rgba : (h,w,4) uint8 -> an RGBA PIL image (upstream crops by its alpha).

    Raises ValueError for an image with transparency but no pixel upstream counts as the
    object (alpha above 80 %): its crop would be empty.
    """
    from PIL import Image

    rgba = view.rgba
    alpha = rgba[:, :, 3]
    if np.all(alpha == 255):
        # No alpha: cut the object out by the border colour ourselves, as the visual hull
        # does, so upstream never reaches rembg (which would download its u2net weights).
        from worker.pipeline.lift.visual_hull import silhouette

        mask = silhouette(rgba)
        if not mask.any():
            raise ValueError(f"{PLUGIN}: the {view.label} view shows no object")
        rgba = rgba.copy()
        rgba[:, :, 3] = np.where(mask, 255, 0).astype(np.uint8)
        alpha = rgba[:, :, 3]
    if not np.any(alpha > OPAQUE_ALPHA):
        raise ValueError(
            f"{PLUGIN}: the {view.label} view has no pixel with alpha above 80%: nothing to lift"
        )
    image = Image.fromarray(np.ascontiguousarray(rgba))
    if image.mode != "RGBA":
        raise ValueError(f"{PLUGIN}: expected an RGBA image, got mode {image.mode}")
    return image


def resample_structure(structure: SparseStructure, resolution: int) -> SparseStructure:
    """The same occupancy on a ``resolution³`` grid over the same cube.

    A target cell is occupied when an occupied source cell's centre lies in it (no source
    cell is lost going coarser) or when its own centre lies in an occupied source cell
    (nearest cell going finer). Either way round the other rule adds nothing, so an integer
    refinement is exact and a coarsening is the union of the cells each target covers.
    """
    r, big_r = structure.resolution, resolution
    if r == big_r:
        return structure
    c = structure.coords
    forward = (2 * c + 1) * big_r // (2 * r)  # target cell holding each source centre
    occ = np.zeros((big_r,) * 3, dtype=bool)
    occ[forward[:, 0], forward[:, 1], forward[:, 2]] = True
    source = (2 * np.arange(big_r) + 1) * r // (2 * big_r)  # source cell at each target centre
    occ |= structure.occupancy()[np.ix_(source, source, source)]
    return SparseStructure.from_occupancy(occ)


def mesh_to_yup(vertices: Any, faces: Any) -> MeshData:
    """A TRELLIS mesh (vertices (v,3) Z up, faces (f,3), tensors or arrays) -> ours, Y up."""
    v = _numpy(vertices).astype(np.float64)
    f = _numpy(faces).astype(np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise GenerationFailed(
            f"{PLUGIN}: decoded mesh has vertices {v.shape} and faces {f.shape}; "
            "expected (v,3) and (f,3)"
        )
    if len(f) == 0 or len(v) == 0:
        raise GenerationFailed(f"{PLUGIN}: the decoded mesh is empty")
    if not np.all(np.isfinite(v)) or f.min() < 0 or f.max() >= len(v):
        raise GenerationFailed(f"{PLUGIN}: the decoded mesh has non-finite vertices or bad faces")
    # a proper rotation: the winding (and so the outward side) is unchanged
    return MeshData(np.ascontiguousarray(zup_to_yup(v)), np.ascontiguousarray(f))


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, wherever it lives
        value = value.detach().cpu().numpy()
    return np.asarray(value)


class TrellisLifter:
    """TRELLIS image/text to 3D; see the module docstring for the stages and frames."""

    def __init__(self, config: TrellisConfig) -> None:
        self.config = config

    # -- the Lifter protocol ------------------------------------------------------------

    def lift_images(self, views: list[ImageView], seed: int) -> LiftResult:
        """1 to 8 views of one object -> its structure (multi-image sampling for several)."""
        if not 1 <= len(views) <= MAX_VIEWS:
            raise ValueError(f"{PLUGIN}: takes 1 to {MAX_VIEWS} views, got {len(views)}")
        images = [to_pil(view) for view in views]
        pipeline = load_pipeline(self.config, "image")
        import torch

        with _RUN_LOCK, torch.no_grad():
            prepared = [pipeline.preprocess_image(image) for image in images]
            cond = pipeline.get_cond(prepared)
            if len(prepared) == 1:
                torch.manual_seed(seed)
                structure, coords = self._sparse_structure(pipeline, cond)
                slat = pipeline.sample_slat(cond, coords, sampler_params=self._slat_params("image"))
            else:
                # as run_multi_image: one unconditional row serves every view
                cond["neg_cond"] = cond["neg_cond"][:1]
                torch.manual_seed(seed)
                mode, k = self.config.multi_image_mode, len(prepared)
                ss_steps = self.config.sparse_structure_steps
                with pipeline.inject_sampler_multi_image(
                    "sparse_structure_sampler", k, ss_steps, mode=mode
                ):
                    structure, coords = self._sparse_structure(pipeline, cond)
                with pipeline.inject_sampler_multi_image(
                    "slat_sampler", k, self.config.slat_steps, mode=mode
                ):
                    slat = pipeline.sample_slat(
                        cond, coords, sampler_params=self._slat_params("image")
                    )
            surface = self._surface(pipeline, slat)
        meta: dict[str, str | float | int] = {
            "model": _MODELS["image"].name,
            "voxels": len(structure),
            "views": len(views),
        }
        return LiftResult(structure=structure, surface=surface, meta=meta)

    def lift_text(self, text: str, seed: int) -> LiftResult:
        """A description -> its structure (CLIP conditioning, as upstream's ``run``)."""
        if not text.strip():
            raise ValueError(f"{PLUGIN}: the text prompt is empty")
        pipeline = load_pipeline(self.config, "text")
        import torch

        with _RUN_LOCK, torch.no_grad():
            cond = pipeline.get_cond([text])
            torch.manual_seed(seed)
            structure, coords = self._sparse_structure(pipeline, cond)
            slat = pipeline.sample_slat(cond, coords, sampler_params=self._slat_params("text"))
            surface = self._surface(pipeline, slat)
        meta: dict[str, str | float | int] = {
            "model": _MODELS["text"].name,
            "voxels": len(structure),
        }
        return LiftResult(structure=structure, surface=surface, meta=meta)

    # -- stages -------------------------------------------------------------------------

    def _ss_params(self) -> dict[str, float | int]:
        c = self.config
        return {"steps": c.sparse_structure_steps, "cfg_strength": c.sparse_structure_cfg}

    def _slat_params(self, kind: str) -> dict[str, float | int]:
        """The SLAT sampler's steps and guidance (``kind`` image or text: the default
        guidance is upstream's for that pipeline, :data:`SLAT_CFG`)."""
        cfg = self.config.slat_cfg
        return {
            "steps": self.config.slat_steps,
            "cfg_strength": SLAT_CFG[kind] if cfg is None else cfg,
        }

    def _sparse_structure(self, pipeline: Any, cond: dict[str, Any]) -> tuple[SparseStructure, Any]:
        """(our structure on config.resolution, upstream's coords tensor for the SLAT)."""
        coords = pipeline.sample_sparse_structure(
            cond, num_samples=1, sampler_params=self._ss_params()
        )
        r = grid_resolution(pipeline)
        cells: IntArray = _numpy(coords).astype(np.int64)
        if cells.ndim != 2 or cells.shape[1] != 4:
            raise GenerationFailed(
                f"{PLUGIN}: sparse structure coords are {cells.shape}, expected (N,4)"
            )
        if len(cells) == 0:
            raise GenerationFailed(f"{PLUGIN}: the sampled sparse structure is empty")
        if cells[:, 1:].min() < 0 or cells[:, 1:].max() >= r:
            raise GenerationFailed(f"{PLUGIN}: sparse structure coords leave the {r}³ grid")
        structure = resample_structure(from_trellis_coords(cells, r), self.config.resolution)
        return structure, coords

    def _surface(self, pipeline: Any, slat: Any) -> MeshData:
        meshes = pipeline.decode_slat(slat, formats=["mesh"])["mesh"]
        if not meshes:
            raise GenerationFailed(f"{PLUGIN}: the mesh decoder returned nothing")
        return mesh_to_yup(meshes[0].vertices, meshes[0].faces)


__all__ = [
    "IMAGE_ENV_VAR",
    "MODEL_RESOLUTION",
    "TEXT_ENV_VAR",
    "TrellisLifter",
    "TrellisUnavailable",
    "grid_resolution",
    "load_pipeline",
    "mesh_to_yup",
    "model_folder",
    "resample_structure",
    "to_pil",
]
