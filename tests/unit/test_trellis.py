"""The ``trellis`` lifter on CPU, with a stand-in upstream package.

A fake ``trellis.pipelines`` is put in ``sys.modules``; its pipelines record every call and
return small CPU tensors of known values, so the calling sequence (single vs multi-image,
seeds, sampler parameters), the Z-up → Y-up mapping of structure and mesh, resampling and
the loading errors are checked exactly. No weights, no GPU.
"""

from __future__ import annotations

import subprocess
import sys
import types
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
import torch

from schemas.errors import GenerationFailed, MeshragError
from worker.pipeline.cameras import Camera
from worker.pipeline.lift import LIFTERS, ImageView, TrellisConfig
from worker.pipeline.lift import trellis as lift_trellis
from worker.pipeline.lift.sparse import SparseStructure
from worker.pipeline.lift.trellis import (
    TrellisLifter,
    TrellisUnavailable,
    resample_structure,
)

# A closed tetrahedron, Z up, wound outward (positive signed volume).
TET_VERTICES = torch.tensor(
    [[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 0.2]], dtype=torch.float32
)
TET_FACES = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=torch.int64)
# TRELLIS coords (batch, x, y, z) on its 64³ grid
COORDS = torch.tensor([[0, 1, 2, 3], [0, 10, 20, 30], [0, 63, 0, 5]], dtype=torch.int32)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


class FakeMesh:
    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor) -> None:
        self.vertices = vertices
        self.faces = faces


class FakePipeline:
    """Records calls; ``coords`` / ``mesh`` set what the stages return."""

    loads: ClassVar[list[tuple[str, str]]] = []
    kind = "image"
    fail_load: ClassVar[Exception | None] = None
    coords: ClassVar[torch.Tensor] = COORDS
    vertices: ClassVar[torch.Tensor] = TET_VERTICES
    faces: ClassVar[torch.Tensor] = TET_FACES

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.injected: str | None = None
        self.models: dict[str, Any] = {}

    @classmethod
    def from_pretrained(cls, path: str) -> FakePipeline:
        FakePipeline.loads.append((cls.kind, path))
        if FakePipeline.fail_load is not None:
            raise FakePipeline.fail_load
        return cls()

    def to(self, device: torch.device) -> None:
        self.calls.append(("to", {"device": device}))

    def preprocess_image(self, image: Any) -> Any:
        self.calls.append(("preprocess_image", {"mode": image.mode, "array": np.array(image)}))
        return image

    def get_cond(self, prompts: list[Any]) -> dict[str, torch.Tensor]:
        self.calls.append(("get_cond", {"prompts": list(prompts)}))
        cond = torch.arange(len(prompts), dtype=torch.float32).reshape(-1, 1, 1).expand(-1, 2, 3)
        return {"cond": cond.clone(), "neg_cond": torch.zeros(len(prompts), 2, 3)}

    def sample_sparse_structure(
        self, cond: dict[str, torch.Tensor], num_samples: int = 1, sampler_params: Any = None
    ) -> torch.Tensor:
        self.calls.append(
            (
                "sample_sparse_structure",
                {
                    "num_samples": num_samples,
                    "params": dict(sampler_params or {}),
                    "cond_rows": cond["cond"].shape[0],
                    "neg_rows": cond["neg_cond"].shape[0],
                    "injected": self.injected,
                    "draw": float(torch.rand(1)),  # depends on the seed set before
                    "grad": torch.is_grad_enabled(),
                },
            )
        )
        return type(self).coords.clone()

    def sample_slat(
        self, cond: dict[str, torch.Tensor], coords: torch.Tensor, sampler_params: Any = None
    ) -> str:
        self.calls.append(
            (
                "sample_slat",
                {
                    "params": dict(sampler_params or {}),
                    "coords": coords.clone(),
                    "injected": self.injected,
                },
            )
        )
        return "slat"

    def decode_slat(self, slat: Any, formats: Any = None) -> dict[str, list[FakeMesh]]:
        self.calls.append(("decode_slat", {"slat": slat, "formats": list(formats or [])}))
        return {"mesh": [FakeMesh(type(self).vertices.clone(), type(self).faces.clone())]}

    @contextmanager
    def inject_sampler_multi_image(
        self, sampler_name: str, num_images: int, num_steps: int, mode: str = "stochastic"
    ) -> Iterator[None]:
        self.calls.append(
            ("inject", {"sampler": sampler_name, "k": num_images, "steps": num_steps, "mode": mode})
        )
        self.injected = sampler_name
        try:
            yield
        finally:
            self.injected = None

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]

    def args(self, name: str) -> list[dict[str, Any]]:
        return [a for n, a in self.calls if n == name]


class FakeImagePipeline(FakePipeline):
    kind = "image"


class FakeTextPipeline(FakePipeline):
    kind = "text"


@pytest.fixture
def fake_trellis(monkeypatch: pytest.MonkeyPatch) -> Iterator[types.ModuleType]:
    """A stand-in ``trellis`` package and a fresh per-process pipeline cache."""
    package = types.ModuleType("trellis")
    pipelines = types.ModuleType("trellis.pipelines")
    pipelines.TrellisImageTo3DPipeline = FakeImagePipeline  # type: ignore[attr-defined]
    pipelines.TrellisTextTo3DPipeline = FakeTextPipeline  # type: ignore[attr-defined]
    package.pipelines = pipelines  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "trellis", package)
    monkeypatch.setitem(sys.modules, "trellis.pipelines", pipelines)
    monkeypatch.setattr(lift_trellis, "_PIPELINES", {})
    monkeypatch.setattr(FakePipeline, "loads", [])
    monkeypatch.setattr(FakePipeline, "fail_load", None)
    yield pipelines


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path]:
    image, text = tmp_path / "TRELLIS-image-large", tmp_path / "TRELLIS-text-large"
    for folder in (image, text):
        folder.mkdir()
        (folder / "pipeline.json").write_text("{}")
    return image, text


def make_config(folders: tuple[Path, Path], **overrides: Any) -> TrellisConfig:
    options: dict[str, Any] = {"image_model": folders[0], "text_model": folders[1], "device": "cpu"}
    options.update(overrides)
    return TrellisConfig(**options)


def pipeline_of(kind: str = "image") -> FakePipeline:
    (pipeline,) = [p for (k, _, _), p in lift_trellis._PIPELINES.items() if k == kind]
    assert isinstance(pipeline, FakePipeline)
    return pipeline


def rgba_view(seed: int = 0, label: str = "front", size: int = 6) -> ImageView:
    rng = np.random.default_rng(seed)
    rgba = rng.integers(0, 256, size=(size, size + 1, 4), dtype=np.uint8)
    rgba[1:4, 1:4, 3] = 255  # some object pixels
    rgba[0, 0, 3] = 0  # and some transparency
    return ImageView(rgba, Camera(width=size + 1, height=size), label=label)


# -- loading ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "env_var"),
    [("image", "MESHRAG_TRELLIS_IMAGE_PATH"), ("text", "MESHRAG_TRELLIS_TEXT_PATH")],
)
def test_unset_model_path_names_the_env_var(
    kind: str, env_var: str, monkeypatch: pytest.MonkeyPatch, fake_trellis: types.ModuleType
) -> None:
    monkeypatch.delenv(env_var, raising=False)
    lifter = TrellisLifter(TrellisConfig(device="cpu"))
    with pytest.raises(TrellisUnavailable, match=f"no {kind} model configured.*{env_var}") as info:
        if kind == "image":
            lifter.lift_images([rgba_view()], seed=0)
        else:
            lifter.lift_text("a chair", seed=0)
    assert isinstance(info.value, RuntimeError) and isinstance(info.value, MeshragError)
    assert FakePipeline.loads == []


@pytest.mark.parametrize(
    ("kind", "env_var"),
    [("image", "MESHRAG_TRELLIS_IMAGE_PATH"), ("text", "MESHRAG_TRELLIS_TEXT_PATH")],
)
def test_missing_folder_or_pipeline_json_names_the_env_var(
    kind: str,
    env_var: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    fake_trellis: types.ModuleType,
) -> None:
    monkeypatch.setenv(env_var, str(tmp_path / "absent"))
    config = TrellisConfig(device="cpu")
    assert getattr(config, f"{kind}_model") == tmp_path / "absent"

    def lift(config: TrellisConfig) -> None:
        lifter = TrellisLifter(config)
        if kind == "image":
            lifter.lift_images([rgba_view()], seed=0)
        else:
            lifter.lift_text("a chair", seed=0)

    with pytest.raises(TrellisUnavailable, match=f"absent does not exist.*{env_var}"):
        lift(config)
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv(env_var, str(tmp_path / "empty"))
    with pytest.raises(TrellisUnavailable, match=f"has no pipeline.json.*{env_var}"):
        lift(TrellisConfig(device="cpu"))
    assert FakePipeline.loads == []


def test_missing_trellis_package_says_how_to_install(
    folders: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(lift_trellis, "_PIPELINES", {})
    monkeypatch.setitem(sys.modules, "trellis", None)  # import trellis -> ImportError
    monkeypatch.setitem(sys.modules, "trellis.pipelines", None)
    with pytest.raises(
        TrellisUnavailable, match=r"cannot be imported.*microsoft/TRELLIS.*PYTHONPATH"
    ):
        TrellisLifter(make_config(folders)).lift_text("a chair", seed=0)


def test_cuda_requested_without_cuda_is_refused(
    folders: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, fake_trellis: types.ModuleType
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(TrellisUnavailable, match="CUDA is not available"):
        TrellisLifter(make_config(folders, device="cuda")).lift_images([rgba_view()], seed=0)
    assert FakePipeline.loads == []


def test_a_failing_load_names_the_folder(
    folders: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, fake_trellis: types.ModuleType
) -> None:
    monkeypatch.setattr(FakePipeline, "fail_load", OSError("ckpts/ss_flow.json not found"))
    with pytest.raises(TrellisUnavailable, match=r"TRELLIS-image-large.*ss_flow\.json not found"):
        TrellisLifter(make_config(folders)).lift_images([rgba_view()], seed=0)
    assert lift_trellis._PIPELINES == {}  # a failed load is not cached


def test_pipelines_load_once_per_process(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    config = make_config(folders)
    first, second = TrellisLifter(config), TrellisLifter(config)
    first.lift_images([rgba_view()], seed=1)
    second.lift_images([rgba_view(1), rgba_view(2)], seed=2)
    first.lift_text("a chair", seed=3)
    second.lift_text("a table", seed=4)
    assert FakePipeline.loads == [("image", str(folders[0])), ("text", str(folders[1]))]
    for kind in ("image", "text"):
        assert pipeline_of(kind).args("to") == [{"device": torch.device("cpu")}]


def test_registry_builds_the_lifter(folders: tuple[Path, Path]) -> None:
    spec = LIFTERS.get("trellis")
    lifter = spec.build({"image_model": str(folders[0]), "device": "cpu", "resolution": 32})
    assert isinstance(lifter, TrellisLifter)
    assert lifter.config.image_model == folders[0] and lifter.config.resolution == 32


def test_module_imports_without_torch_or_trellis() -> None:
    code = (
        "import sys, worker.pipeline.lift.trellis\n"
        "assert 'torch' not in sys.modules and 'trellis' not in sys.modules, sorted(sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


# -- outputs ----------------------------------------------------------------------------


def test_coords_land_y_up(folders: tuple[Path, Path], fake_trellis: types.ModuleType) -> None:
    result = TrellisLifter(make_config(folders)).lift_images([rgba_view()], seed=0)
    # TRELLIS (x, y, z) -> ours (x, z, r − 1 − y)
    expected = np.array([[1, 3, 61], [10, 30, 43], [63, 5, 63]])
    np.testing.assert_array_equal(result.structure.coords, expected[np.lexsort(expected.T[::-1])])
    assert result.structure.resolution == 64 and result.structure.coords.dtype == np.int64
    assert result.meta == {"model": "trellis-image", "voxels": 3, "views": 1}
    # the SLAT is sampled on upstream's own coords, untouched
    (slat,) = pipeline_of().args("sample_slat")
    assert torch.equal(slat["coords"], COORDS)


def test_mesh_turns_y_up_and_keeps_its_winding(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    result = TrellisLifter(make_config(folders)).lift_text("a tetrahedron", seed=0)
    v = TET_VERTICES.numpy().astype(np.float64)
    mesh = result.surface
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    np.testing.assert_allclose(mesh.vertices, np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1))
    np.testing.assert_array_equal(mesh.faces, TET_FACES.numpy())
    before = signed_volume(v, TET_FACES.numpy())
    assert before > 0
    assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(before)


def test_structure_is_resampled_to_the_config_resolution(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    coarse = TrellisLifter(make_config(folders, resolution=32)).lift_images([rgba_view()], 0)
    # ours at 64: (1,3,61), (10,30,43), (63,5,63) -> halved
    np.testing.assert_array_equal(coarse.structure.coords, [[0, 1, 30], [5, 15, 21], [31, 2, 31]])
    assert coarse.structure.resolution == 32 and coarse.meta["voxels"] == 3
    fine = TrellisLifter(make_config(folders, resolution=128)).lift_images([rgba_view()], 0)
    assert fine.structure.resolution == 128 and len(fine.structure) == 3 * 8
    assert fine.meta["voxels"] == 24


def test_resample_structure_refines_exactly_and_coarsens_without_loss() -> None:
    rng = np.random.default_rng(7)
    occ = rng.random((16, 16, 16)) < 0.2
    structure = SparseStructure.from_occupancy(occ)
    fine = resample_structure(structure, 48)  # ×3: every cell becomes a 3³ block
    np.testing.assert_array_equal(
        fine.occupancy(), occ.repeat(3, axis=0).repeat(3, axis=1).repeat(3, axis=2)
    )
    np.testing.assert_array_equal(resample_structure(fine, 16).occupancy(), occ)
    coarse = resample_structure(structure, 8)  # a 2³ block is occupied if any cell of it is
    np.testing.assert_array_equal(coarse.occupancy(), occ.reshape(8, 2, 8, 2, 8, 2).any((1, 3, 5)))
    thin = SparseStructure(np.array([[5, 0, 15]]), 16)
    assert len(resample_structure(thin, 5)) == 1  # odd ratio: the lone cell survives
    assert resample_structure(structure, 16) is structure


def test_empty_sparse_structure_fails_before_the_slat(
    folders: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, fake_trellis: types.ModuleType
) -> None:
    monkeypatch.setattr(FakePipeline, "coords", torch.zeros((0, 4), dtype=torch.int32))
    with pytest.raises(GenerationFailed, match="sparse structure is empty"):
        TrellisLifter(make_config(folders)).lift_images([rgba_view()], seed=0)
    assert "sample_slat" not in pipeline_of().names()


def test_empty_mesh_fails(
    folders: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch, fake_trellis: types.ModuleType
) -> None:
    monkeypatch.setattr(FakePipeline, "faces", torch.zeros((0, 3), dtype=torch.int64))
    with pytest.raises(GenerationFailed, match="mesh is empty"):
        TrellisLifter(make_config(folders)).lift_text("a chair", seed=0)


# -- the calling sequence -----------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 12345])
@pytest.mark.parametrize("views", [0, 1, 3])  # 0: text
def test_the_seed_is_set_before_sampling(
    seed: int, views: int, folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    torch.manual_seed(999)  # whatever came before must not matter
    lifter = TrellisLifter(make_config(folders))
    if views:
        lifter.lift_images([rgba_view(i) for i in range(views)], seed=seed)
    else:
        lifter.lift_text("a chair", seed=seed)
    (sampled,) = pipeline_of("image" if views else "text").args("sample_sparse_structure")
    torch.manual_seed(seed)
    assert sampled["draw"] == float(torch.rand(1))
    assert sampled["grad"] is False  # sampled under no_grad, as upstream's run


def test_one_view_takes_the_single_image_path(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    TrellisLifter(make_config(folders, multi_image_mode="multidiffusion")).lift_images(
        [rgba_view()], seed=0
    )
    pipeline = pipeline_of()
    assert pipeline.names() == [
        "to",
        "preprocess_image",
        "get_cond",
        "sample_sparse_structure",
        "sample_slat",
        "decode_slat",
    ]
    (cond,) = pipeline.args("get_cond")
    assert len(cond["prompts"]) == 1
    (sampled,) = pipeline.args("sample_sparse_structure")
    assert sampled["injected"] is None and sampled["num_samples"] == 1
    assert pipeline.args("decode_slat") == [{"slat": "slat", "formats": ["mesh"]}]


@pytest.mark.parametrize("mode", ["stochastic", "multidiffusion"])
def test_several_views_take_the_multi_image_path(
    mode: str, folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    config = make_config(folders, multi_image_mode=mode, sparse_structure_steps=9, slat_steps=7)
    result = TrellisLifter(config).lift_images([rgba_view(i) for i in range(3)], seed=0)
    pipeline = pipeline_of()
    assert pipeline.names() == [
        "to",
        *["preprocess_image"] * 3,
        "get_cond",
        "inject",
        "sample_sparse_structure",
        "inject",
        "sample_slat",
        "decode_slat",
    ]
    assert len(pipeline.args("get_cond")[0]["prompts"]) == 3  # one batched call
    assert pipeline.args("inject") == [
        {"sampler": "sparse_structure_sampler", "k": 3, "steps": 9, "mode": mode},
        {"sampler": "slat_sampler", "k": 3, "steps": 7, "mode": mode},
    ]
    (sampled,) = pipeline.args("sample_sparse_structure")
    assert sampled["injected"] == "sparse_structure_sampler"
    assert (sampled["cond_rows"], sampled["neg_rows"]) == (3, 1)  # one unconditional row
    assert pipeline.args("sample_slat")[0]["injected"] == "slat_sampler"
    assert result.meta["views"] == 3


def test_sampler_params_come_from_the_config(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    config = make_config(
        folders, sparse_structure_steps=25, sparse_structure_cfg=5.0, slat_steps=30, slat_cfg=2.5
    )
    TrellisLifter(config).lift_text("a chair", seed=0)
    pipeline = pipeline_of("text")
    assert pipeline.args("sample_sparse_structure")[0]["params"] == {
        "steps": 25,
        "cfg_strength": 5.0,
    }
    assert pipeline.args("sample_slat")[0]["params"] == {"steps": 30, "cfg_strength": 2.5}


def test_slat_guidance_defaults_to_upstreams_per_pipeline(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    """Upstream's examples guide the SLAT at 3.0 for images and 7.5 for text; the text
    pipeline ran at the image value."""
    lifter = TrellisLifter(make_config(folders))
    lifter.lift_text("a chair", seed=0)
    lifter.lift_images([rgba_view()], seed=0)
    assert pipeline_of("text").args("sample_slat")[0]["params"]["cfg_strength"] == 7.5
    assert pipeline_of("image").args("sample_slat")[0]["params"]["cfg_strength"] == 3.0


def test_text_path(folders: tuple[Path, Path], fake_trellis: types.ModuleType) -> None:
    result = TrellisLifter(make_config(folders)).lift_text("A chair looking like an avocado.", 1)
    pipeline = pipeline_of("text")
    assert pipeline.names() == [
        "to",
        "get_cond",
        "sample_sparse_structure",
        "sample_slat",
        "decode_slat",
    ]
    assert pipeline.args("get_cond") == [{"prompts": ["A chair looking like an avocado."]}]
    assert result.meta == {"model": "trellis-text", "voxels": 3}
    assert FakePipeline.loads == [("text", str(folders[1]))]  # no image model loaded


def test_rgba_reaches_upstream_as_rgba_with_its_alpha(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    views = [rgba_view(3), rgba_view(4)]
    TrellisLifter(make_config(folders)).lift_images(views, seed=0)
    got = pipeline_of().args("preprocess_image")
    assert [g["mode"] for g in got] == ["RGBA", "RGBA"]
    for g, view in zip(got, views, strict=True):
        np.testing.assert_array_equal(g["array"], view.rgba)


def test_an_opaque_view_gets_an_alpha_cut_out_before_upstream(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    """Upstream would send an opaque image to rembg, which downloads weights: never."""
    rgba = np.full((32, 32, 4), 255, np.uint8)  # white, opaque
    rgba[8:24, 10:22, :3] = 40  # a dark block
    view = ImageView(rgba, Camera.view("front", 32), label="front")
    TrellisLifter(make_config(folders)).lift_images([view], seed=0)
    got = pipeline_of().args("preprocess_image")[0]["array"]
    assert got.shape == (32, 32, 4)
    assert (got[8:24, 10:22, 3] == 255).all() and (got[:8, :, 3] == 0).all()
    np.testing.assert_array_equal(got[..., :3], rgba[..., :3])


def test_bad_prompts_are_refused_before_loading(
    folders: tuple[Path, Path], fake_trellis: types.ModuleType
) -> None:
    lifter = TrellisLifter(make_config(folders))
    with pytest.raises(ValueError, match="1 to 8 views, got 0"):
        lifter.lift_images([], seed=0)
    with pytest.raises(ValueError, match="1 to 8 views, got 9"):
        lifter.lift_images([rgba_view(i) for i in range(9)], seed=0)
    faint = rgba_view()
    faint.rgba[:, :, 3] = 100  # transparent everywhere: upstream's crop would be empty
    with pytest.raises(ValueError, match="left view has no pixel with alpha above 80%"):
        lifter.lift_images([ImageView(faint.rgba, faint.camera, label="left")], seed=0)
    with pytest.raises(ValueError, match="text prompt is empty"):
        lifter.lift_text("  \n", seed=0)
    assert FakePipeline.loads == []
