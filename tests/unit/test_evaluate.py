"""`meshrag eval` on a small procedural folder, and the segmentation IoU it reports."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from worker.cli import main
from worker.evaluate import segmentation_iou
from worker.pipeline.samples import chair, chair_boxes, table


def test_segmentation_iou_known_answers() -> None:
    pts = np.arange(12, dtype=float)[:, None] * [1.0, 0.0, 0.0]
    gt = np.array([0] * 6 + [1] * 6)
    assert segmentation_iou(pts, gt.copy(), pts, gt)["iou_gt_to_pred"] == 1.0
    # one segment for everything: each GT part's best IoU is 6/12; the segment's best is 0.5
    one = segmentation_iou(pts, np.zeros(12, np.int64), pts, gt)
    assert one["iou_gt_to_pred"] == pytest.approx(0.5)
    assert one["iou_pred_to_gt"] == pytest.approx(0.5)
    # over-segmentation into pairs: every segment (2 points) lies inside a 6-point part,
    # so IoU is 2/6 whichever way it is matched
    pairs = np.repeat(np.arange(6), 2)
    over = segmentation_iou(pts, pairs, pts, gt)
    assert over["iou_gt_to_pred"] == pytest.approx(2 / 6)
    assert over["iou_pred_to_gt"] == pytest.approx(2 / 6)
    # a split that crosses the boundary: segments {0..3}, {4..7}, {8..11}
    cross = segmentation_iou(pts, np.repeat(np.arange(3), 4), pts, gt)
    assert cross["iou_gt_to_pred"] == pytest.approx(4 / 6)  # part 0 vs {0..3}: 4 / 6
    # {4..7} meets each part in 2 points, union 4 + 6 - 2 = 8: best IoU 2/8
    assert cross["iou_pred_to_gt"] == pytest.approx((4 / 6 + 2 / 8 + 4 / 6) / 3)


def _write_labels(path: Path, seed: int) -> None:
    """Ground-truth part labels for the procedural chair: colour = the box a point is in."""
    mesh = chair(seed)
    pts, _ = trimesh.sample.sample_surface(
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 3000, seed=seed
    )
    colors = np.zeros((len(pts), 4), np.uint8)
    colors[:, 3] = 255
    for k, (lo, hi) in enumerate(chair_boxes(seed).values()):
        inside = np.all((pts >= np.asarray(lo) - 1e-6) & (pts <= np.asarray(hi) + 1e-6), axis=1)
        colors[inside, :3] = [(37 * (k + 1)) % 256, (91 * (k + 1)) % 256, (53 * (k + 1)) % 256]
    trimesh.PointCloud(pts, colors=colors).export(path)


def test_eval_prints_the_tables_and_writes_json_markdown_and_plot(tmp_path: Path) -> None:
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for name, m in (("chair", chair(0)), ("table", table(0))):
        trimesh.Trimesh(m.vertices, m.faces, process=False).export(meshes / f"{name}.obj")
    (meshes / "notes.txt").write_text("not a mesh")
    labels = tmp_path / "part-labels"
    labels.mkdir()
    _write_labels(labels / "chair.ply", 0)
    out = tmp_path / "out"
    out.mkdir()
    code = main(
        [
            "eval",
            str(meshes),
            "--json",
            str(out / "r.json"),
            "--markdown",
            str(out / "r.md"),
            "--plot",
            str(out / "sweep.png"),
            "--sweep",
            "1,4",
            "--samples",
            "5000",
            "--points",
            "4096",
            "--quiet",
        ]
    )
    assert code == 0
    report = json.loads((out / "r.json").read_text())
    assert [o["name"] for o in report["objects"]] == ["chair", "table"]
    summary = report["summary"]
    for method in ("meshrag", "baseline"):
        assert set(summary[method]) >= {"cd_l1", "f_score_002", "normal_consistency", "faces"}
    assert set(summary["ablation"]) == {"unaligned", "coarse", "icp", "pruned"}
    # the method places parts: ICP-aligned beats unaligned parts by a wide margin
    assert (
        summary["ablation"]["icp"]["f_score_002"]
        > summary["ablation"]["unaligned"]["f_score_002"] + 0.3
    )
    assert set(summary["batch_sweep_seconds"]) == {"1", "4"}
    chair_row = report["objects"][0]
    assert chair_row["segmentation"]["iou_gt_to_pred"] > 0.5
    assert report["objects"][1]["segmentation"] is None
    md = (out / "r.md").read_text()
    assert "| Mesh RAG |" in md and "| generator alone (whole) |" in md
    assert "segmentation IoU" in md
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_of_an_empty_folder_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", str(tmp_path), "--quiet"]) == 2
    assert "no meshes" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--segmenter-config", "{not json"], "--segmenter-config must be a JSON object"),
        (["--generator-config", "[1, 2]"], "--generator-config must be a JSON object"),
        (["--generator-config", '{"face_budget": -3}'], "face_budget"),
        (["--segmenter", "nope"], "unknown segmenter 'nope'"),
    ],
)
def test_eval_refuses_bad_options_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    m = table(0)
    trimesh.Trimesh(m.vertices, m.faces, process=False).export(tmp_path / "t.obj")
    assert main(["eval", str(tmp_path), "--quiet", "--sweep", "", *args]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["eval", "--points", "0"], "--points: 0 is out of range (64 to 1000000)"),
        (["eval", "--samples", "0"], "--samples: 0 is out of range"),
        (["eval", "--batch-size", "-3"], "--batch-size: -3 is out of range (1 to 64)"),
        (["eval", "--limit", "-1"], "--limit: -1 is out of range (at least 0)"),
        (["eval", "--markdown", "/nonexistent/dir/x.md"], "the folder /nonexistent/dir does"),
        (["eval-edit", "--samples", "0"], "--samples: 0 is out of range"),
        (["eval-edit", "--size", "100000"], "--size: 100000 is out of range (16 to 8192)"),
    ],
)
def test_eval_options_out_of_range_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    """Refused before any work (they ran, and printed tables of NaN, or failed at the end)."""
    with pytest.raises(SystemExit) as stop:
        main([argv[0], str(tmp_path), *argv[1:]])
    assert stop.value.code == 2
    assert needle in capsys.readouterr().err


def test_eval_prune_out_of_range_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    m = table(0)
    trimesh.Trimesh(m.vertices, m.faces, process=False).export(tmp_path / "t.obj")
    assert main(["eval", str(tmp_path), "--quiet", "--sweep", "", "--prune", "-1"]) == 2
    assert "--prune -1.0: it is 0 to 100" in capsys.readouterr().err
