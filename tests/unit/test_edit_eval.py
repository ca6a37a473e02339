"""`meshrag eval-edit` (worker.edit_eval): the parts that run without the edit job type."""

from __future__ import annotations

import io
import json
import math
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from worker.cli import cmd_eval_edit, main, parser
from worker.edit_eval import (
    COLUMNS,
    EditEvalReport,
    EditObjectReport,
    cloud_npz,
    composite_rgb,
    image_scores,
    kept_parts,
    split_segments,
)
from worker.pipeline.render import normalize_mesh, render_views
from worker.pipeline.samples import chair
from worker.pipeline.types import MeshData, PointCloud


@pytest.mark.parametrize("n_segments", [2, 3, 4, 7, 12])
@pytest.mark.parametrize("seed", [0, 1, 5])
def test_split_removes_half_and_keeps_some(n_segments: int, seed: int) -> None:
    labels = np.random.default_rng(seed).integers(0, n_segments, 500)
    labels[:n_segments] = np.arange(n_segments)  # every segment present
    keep, removed = split_segments(labels, seed)
    assert len(removed) == n_segments // 2
    assert 1 <= len(removed) < n_segments
    assert keep.dtype == np.bool_ and keep.shape == labels.shape
    assert np.array_equal(keep, ~np.isin(labels, removed))
    assert keep.any() and not keep.all()


def test_split_is_seeded() -> None:
    labels = np.repeat(np.arange(10), 20)
    first = split_segments(labels, 3)
    again = split_segments(labels, 3)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    others = {tuple(split_segments(labels, s)[1]) for s in range(8)}
    assert len(others) > 1  # the seed picks which segments go


def test_split_refuses_a_single_segment() -> None:
    with pytest.raises(ValueError, match="at least two segments"):
        split_segments(np.zeros(50, dtype=np.int64), 0)
    with pytest.raises(ValueError, match=r"\(n,\)"):
        split_segments(np.zeros((5, 2), dtype=np.int64), 0)


def test_cloud_npz_reads_back_as_a_prompt() -> None:
    from worker.pipeline.io import read_prompt

    rng = np.random.default_rng(0)
    normals = rng.normal(size=(100, 3))
    cloud = PointCloud(rng.random((100, 3)), normals / np.linalg.norm(normals, axis=1)[:, None])
    back = read_prompt(cloud_npz(cloud), "npz")
    assert np.allclose(back.points, cloud.points) and back.normals is not None
    assert np.allclose(back.normals, cloud.normals)
    with np.load(io.BytesIO(cloud_npz(PointCloud(cloud.points)))) as npz:
        assert list(npz.keys()) == ["points"]


def test_composite_is_alpha_over_black() -> None:
    rgba = np.array([[[255, 255, 255, 255], [200, 100, 50, 0], [255, 0, 0, 51]]], np.uint8)
    out = composite_rgb(rgba)
    assert out.shape == (1, 3, 3)
    assert np.allclose(out[0, 0], 1.0) and np.allclose(out[0, 1], 0.0)
    assert np.allclose(out[0, 2], [0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match="RGBA"):
        composite_rgb(rgba[..., :3])


def test_image_scores_match_the_gt_renders_only_for_the_gt() -> None:
    gt = normalize_mesh(chair(0))
    views = {k: (composite_rgb(img), cam) for k, (img, cam) in render_views(gt, size=64).items()}
    same = image_scores(gt, views)
    assert same["psnr"] == math.inf and same["ssim"] == pytest.approx(1.0)
    # a shift along x and y is seen in every view (x along the left view's axis would not be)
    moved = MeshData(gt.vertices + np.array([0.05, 0.05, 0.0]), gt.faces)
    off = image_scores(moved, views)
    assert math.isfinite(off["psnr"]) and off["ssim"] < 0.99
    assert set(off) >= {"psnr_front", "psnr_top", "psnr_left", "ssim_front", "ssim_top"}


class _FakeClient:
    """manifest(asset, version) and rt.blobs.get(ref), from part lists: (part id, mesh
    key) or (part id, mesh key, x offset of the part's transform)."""

    def __init__(self, versions: dict[int, list[tuple[Any, ...]]], blobs: dict[str, bytes]):
        self._versions, self._blobs = versions, blobs
        self.rt = SimpleNamespace(blobs=SimpleNamespace(get=lambda ref: self._blobs[ref.key]))

    def manifest(self, asset_id: uuid.UUID, version: int) -> Any:
        parts = []
        for pid, key, *offset in self._versions[version]:
            transform = np.eye(4)
            transform[0, 3] = offset[0] if offset else 0.0
            parts.append(
                SimpleNamespace(part_id=pid, mesh=SimpleNamespace(key=key), transform=transform)
            )
        return SimpleNamespace(parts=parts)


def test_kept_parts_compares_keys_bytes_and_place() -> None:
    blobs = {"k1": b"one", "k2": b"two", "k3": b"three", "k4": b"two"}
    v1 = [("a", "k1"), ("b", "k2")]
    asset = uuid.uuid4()
    ok: Any = _FakeClient({1: v1, 2: [("a", "k1"), ("b", "k2"), ("c", "k3")]}, blobs)
    assert kept_parts(ok, asset, 1, 2) == (2, 1, 0, True)
    # same bytes under another key is not "kept as is"
    rekeyed: Any = _FakeClient({1: v1, 2: [("a", "k1"), ("b", "k4")]}, blobs)
    assert kept_parts(rekeyed, asset, 1, 2) == (2, 0, 0, False)
    changed: Any = _FakeClient({1: v1, 2: [("a", "k1"), ("b", "k3")]}, blobs)
    assert kept_parts(changed, asset, 1, 2) == (2, 0, 0, False)
    # the same mesh moved is not kept as is either: an edit keeps the asset's frame
    moved: Any = _FakeClient({1: v1, 2: [("a", "k1"), ("b", "k2", 0.5)]}, blobs)
    assert kept_parts(moved, asset, 1, 2) == (2, 0, 0, False)
    # parts without an id cannot be matched: counted as added
    dropping: Any = _FakeClient({1: v1, 2: [("b", "k2"), ("c", "k3")]}, blobs)
    assert kept_parts(dropping, asset, 1, 2) == (1, 1, 1, True)
    anonymous: Any = _FakeClient({1: [("", "k1")], 2: [("", "k1")]}, blobs)
    assert kept_parts(anonymous, asset, 1, 2) == (0, 1, 1, True)


def _scores(f002: float, **extra: float) -> dict[str, float]:
    base = {c: 0.5 for c in COLUMNS} | {"f_score_002": f002, "faces": 1234.0, "seconds": 2.5}
    return base | extra


def _row(name: str, edit_f: float, scratch_f: float, identical: bool | None = True) -> Any:
    return EditObjectReport(
        name=name,
        faces_gt=100,
        segments=6,
        removed_segments=3,
        prompt_points=4000,
        initial=_scores(0.4),
        edit=_scores(edit_f, psnr=24.123),
        scratch=_scores(scratch_f),
        kept_parts=3,
        added_parts=2,
        dropped_parts=1,
        kept_identical=identical,
    )


def test_markdown_table_from_hand_made_rows() -> None:
    report = EditEvalReport([_row("chair", 0.9, 0.7), _row("mug", 0.6, 0.8)])
    md = report.to_markdown()
    lines = md.splitlines()
    assert lines[0].startswith("| object | method | F@0.02 | F@0.05 | CD-L1 | PSNR | SSIM |")
    assert (
        "| chair | edit (v1 → v2) | 0.9000 | 0.5000 | 0.5000 | 24.12 | 0.5000 | 1234 | 2.50 |"
        in (lines)
    )
    assert "| **mean** | edit (v1 → v2) | 0.7500 |" in md
    assert "| **mean** | from scratch | 0.7500 |" in md
    assert "edit beats from-scratch on F@0.02: 1 of 2 objects" in md
    assert (
        "kept parts unchanged (bytes and place): yes (6 kept, 4 added, 2 dropped over 2 edits)"
        in md
    )

    bad = EditEvalReport([_row("chair", 0.9, 0.7), _row("mug", 0.9, 0.8, identical=False)])
    assert "edit beats from-scratch on F@0.02: 2 of 2 objects" in bad.to_markdown()
    assert "kept parts unchanged (bytes and place): no" in bad.to_markdown()


def test_a_failed_edit_shows_dashes_and_is_not_counted() -> None:
    failed = _row("lamp", math.nan, 0.7, identical=None)
    failed.edit = {c: math.nan for c in COLUMNS}
    failed.edit_error = "job failed: boom"
    report = EditEvalReport([_row("chair", 0.9, 0.7), failed])
    md = report.to_markdown()
    assert "| lamp | edit (v1 → v2) | – | – | – | – | – | – | – |" in md
    assert "edit beats from-scratch on F@0.02: 1 of 1 objects" in md
    assert "edit failed on lamp: job failed: boom" in md
    assert "| **mean** | edit (v1 → v2) | 0.9000 |" in md  # nan-free mean


def test_json_has_per_object_rows_and_the_summary() -> None:
    data = json.loads(EditEvalReport([_row("chair", 0.9, 0.7)], {"seed": 3}).to_json())
    assert data["settings"] == {"seed": 3}
    (row,) = data["objects"]
    assert row["name"] == "chair" and row["edit"]["f_score_002"] == 0.9
    assert row["kept_identical"] is True and row["added_parts"] == 2
    assert data["summary"]["edit_beats_scratch_f_score_002"] == 1
    assert data["summary"]["mean"]["scratch"]["f_score_002"] == pytest.approx(0.7)


def test_cli_registers_eval_edit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = parser().parse_args(
        ["eval-edit", str(tmp_path), "--limit", "2", "--seed", "4", "--size", "128", "--quiet"]
    )
    assert args.func is cmd_eval_edit
    assert (args.limit, args.seed, args.size, args.quiet) == (2, 4, 128, True)
    assert main(["eval-edit", str(tmp_path)]) == 2  # an empty folder
    assert "no meshes" in capsys.readouterr().err


def test_initial_version_and_from_scratch_run(tmp_path: Path) -> None:
    """The whole flow on the procedural chair, the edit left out."""
    from worker.client import Client
    from worker.config import Settings
    from worker.edit_eval import evaluate_edit_mesh

    client = Client(Settings.from_env({"MESHRAG_HOME": str(tmp_path / "home")}))
    row = evaluate_edit_mesh(client, chair(0), "chair", tmp_path, size=64, samples=5000, edit=False)
    assert row.edit_error == "not run" and row.kept_identical is None
    assert 1 <= row.removed_segments < row.segments
    assert 0 < row.prompt_points < 8192
    for scores in (row.initial, row.scratch):
        assert 0.0 < scores["f_score_005"] <= 1.0 and scores["cd_l1"] < 0.1
        assert math.isfinite(scores["psnr"]) and 0.0 < scores["ssim"] < 1.0
        assert scores["faces"] > 0 and scores["seconds"] > 0
    assert math.isnan(row.edit["f_score_002"])
    # the partial prompt misses parts: the complete object's views recover more of it
    assert row.scratch["f_score_005"] > row.initial["f_score_005"]


def test_a_failed_job_raises_job_failed() -> None:
    from schemas.jobs import JobState
    from worker.edit_eval import JobFailed, _run

    status = SimpleNamespace(
        state=JobState.failed, result=None, error=SimpleNamespace(message="no parts")
    )
    client: Any = SimpleNamespace(submit=lambda request: uuid.uuid4(), wait=lambda *a, **k: status)
    with pytest.raises(JobFailed, match="job failed: no parts"):
        _run(client, None, 1.0)
