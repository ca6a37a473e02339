"""`meshrag eval`: the paper's evaluation on a folder of meshes.

For each mesh: sample the prompt (8,192 points with normals, seeded), run the method, and
score the result against the mesh (``worker.pipeline.metrics``). Beside it, the generator
alone on the whole object (the ``whole`` segmenter, same face budget per generator call):
the baseline of the paper's Table 1. Also a stage ablation like its Table 3 (generated parts
unaligned, after the coarse box step, after ICP, after pruning unsupported faces) and a
batch-size sweep of generation time like its Figure 4. Where ``part-labels/<stem>.ply``
exists (colour = ground-truth part), segmentation is scored by mean best-match IoU both ways.

The image lift is scored too (:func:`evaluate_lift`): orthographic front, top and left
views rendered from the mesh (as PNGs, decoded as a user's upload would be) are lifted at
64³ with the default image lifter, and the cloud sampled from the result is scored by
F-score@0.05 against the mesh, with the three views and with the front view alone. Named
views carry no absolute scale, so both clouds are normalized by their own bounding box
(centre at origin, longest side 1) before scoring.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from schemas.requests import DEFAULT_GENERATOR, DEFAULT_PRUNE, DEFAULT_SEGMENTER
from worker.pipeline.metrics import MeshMetrics
from worker.pipeline.types import IntArray, MeshData, PointCloud

MESH_SUFFIXES = {".obj", ".ply", ".stl", ".off", ".glb", ".gltf"}
METRICS = tuple(f.name for f in fields(MeshMetrics))
#: True where a larger value is better
HIGHER_IS_BETTER = {
    "normal_consistency": True,
    "f_score_002": True,
    "f_score_005": True,
    "edge_f_score": True,
}


def report_json(
    settings: dict[str, Any], summary: dict[str, Any], objects: list[dict[str, Any]]
) -> str:
    """An evaluation report as JSON: its settings, its summary, one row per object."""
    return json.dumps(
        {"settings": settings, "summary": summary, "objects": objects}, indent=2, default=float
    )


def load_mesh(path: Path) -> MeshData:
    """Any mesh file trimesh reads (scenes are concatenated in their world frame)."""
    import trimesh

    loaded: Any = trimesh.load(path, force="mesh", process=False)
    if not hasattr(loaded, "faces") or len(loaded.faces) == 0:
        raise ValueError(f"{path} holds no triangles")
    return MeshData(np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64))


def find_meshes(folder: Path) -> list[Path]:
    if not folder.is_dir():
        from schemas.errors import InvalidRequest

        raise InvalidRequest(f"{folder} is not a directory of meshes")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)


def meshes_or_samples(folder: Path, limit: int) -> dict[str, MeshData]:
    """Name -> mesh: the first ``limit`` meshes of ``folder``, or, where it is missing (a
    clone without ``../shared``), the project's procedural samples, said on stderr."""
    if folder.is_dir():
        return {p.stem: load_mesh(p) for p in find_meshes(folder)[:limit]}
    import sys

    from worker.pipeline.samples import SAMPLES

    print(f"{folder} not found: using the procedural samples", file=sys.stderr)
    return {name: make(0) for name, make in SAMPLES.items()}


def read_part_labels(path: Path) -> tuple[np.ndarray, IntArray]:
    """A labelled PLY: points (n,3) and one integer label per distinct vertex colour."""
    import trimesh

    pc: Any = trimesh.load(path, process=False)
    colors = np.asarray(pc.colors)[:, :3] if getattr(pc, "colors", None) is not None else None
    if colors is None or len(colors) != len(pc.vertices):
        raise ValueError(f"{path} has no per-vertex colours")
    _, labels = np.unique(colors, axis=0, return_inverse=True)
    return np.asarray(pc.vertices, np.float64), labels.reshape(-1).astype(np.int64)


def segmentation_iou(
    prompt: np.ndarray, predicted: IntArray, gt_points: np.ndarray, gt_labels: IntArray
) -> dict[str, float]:
    """Mean best-match IoU both ways, on the labelled points (predicted labels carried over
    from the prompt by nearest neighbour): per GT part the best segment, per segment the best
    GT part."""
    from scipy.spatial import cKDTree

    _, nn = cKDTree(prompt).query(gt_points)
    pred = predicted[nn]
    gts, segs = np.unique(gt_labels), np.unique(pred)
    inter = np.zeros((len(gts), len(segs)))
    np.add.at(inter, (np.searchsorted(gts, gt_labels), np.searchsorted(segs, pred)), 1)
    area_g = inter.sum(axis=1, keepdims=True)
    area_s = inter.sum(axis=0, keepdims=True)
    iou = inter / (area_g + area_s - inter)
    return {
        "iou_gt_to_pred": float(iou.max(axis=1).mean()),
        "iou_pred_to_gt": float(iou.max(axis=0).mean()),
        "gt_parts": float(len(gts)),
        "segments": float(len(segs)),
    }


@dataclass
class ObjectReport:
    name: str
    faces_gt: int
    meshrag: dict[str, float]
    baseline: dict[str, float]
    ablation: dict[str, dict[str, float]]
    seconds: dict[str, float]
    baseline_seconds: float
    parts: int
    generator_calls: int
    segmentation: dict[str, float] | None = None
    retrieve_ms_per_part: float = 0.0
    lift: dict[str, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


@dataclass
class EvalReport:
    objects: list[ObjectReport]
    sweep: dict[int, float] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def mean(self, which: str, metric: str) -> float:
        values = [getattr(o, which)[metric] for o in self.objects]
        values = [v for v in values if v == v]  # nan-free
        return float(np.mean(values)) if values else float("nan")

    def summary(self) -> dict[str, Any]:
        objs = self.objects
        lifted = [o.lift for o in objs if o.lift]
        per_object_s = [sum(o.seconds.values()) for o in objs]
        return {
            "objects": len(objs),
            "meshrag": {m: self.mean("meshrag", m) for m in METRICS},
            "baseline": {m: self.mean("baseline", m) for m in METRICS},
            "ablation": {
                stage: {m: float(np.nanmean([o.ablation[stage][m] for o in objs])) for m in METRICS}
                for stage in ("unaligned", "coarse", "icp", "pruned")
            }
            if objs
            else {},
            "median_seconds_per_object": statistics.median(per_object_s) if objs else 0.0,
            "median_segment_seconds": statistics.median(o.seconds["segment"] for o in objs)
            if objs
            else 0.0,
            "median_retrieve_ms_per_part": statistics.median(o.retrieve_ms_per_part for o in objs)
            if objs
            else 0.0,
            "median_faces": statistics.median(o.meshrag["faces"] for o in objs) if objs else 0,
            "median_baseline_seconds": statistics.median(o.baseline_seconds for o in objs)
            if objs
            else 0.0,
            "segmentation": {
                k: float(np.mean([o.segmentation[k] for o in objs if o.segmentation]))
                for k in ("iou_gt_to_pred", "iou_pred_to_gt")
            }
            if any(o.segmentation for o in objs)
            else None,
            "batch_sweep_seconds": self.sweep,
            "lift": {
                "f_score_005_three_views": float(
                    np.mean([x["f_score_005_three_views"] for x in lifted])
                ),
                "f_score_005_front_view": float(
                    np.mean([x["f_score_005_front_view"] for x in lifted])
                ),
                "median_seconds_three_views": statistics.median(
                    x["seconds_three_views"] for x in lifted
                ),
                "median_seconds_front_view": statistics.median(
                    x["seconds_front_view"] for x in lifted
                ),
            }
            if lifted
            else None,
        }

    def to_json(self) -> str:
        return report_json(self.settings, self.summary(), [o.as_dict() for o in self.objects])

    def to_markdown(self) -> str:
        s = self.summary()
        lines = [
            "| method | " + " | ".join(METRICS) + " | seconds |",
            "|---" * (len(METRICS) + 2) + "|",
        ]

        def row(name: str, values: dict[str, float], seconds: float) -> str:
            cells = [f"{values[m]:.0f}" if m == "faces" else f"{values[m]:.4f}" for m in METRICS]
            return f"| {name} | " + " | ".join(cells) + f" | {seconds:.2f} |"

        lines.append(row("generator alone (whole)", s["baseline"], s["median_baseline_seconds"]))
        lines.append(row("Mesh RAG", s["meshrag"], s["median_seconds_per_object"]))
        lines += [
            "",
            "Stage ablation (mean over objects):",
            "",
            "| stage | " + " | ".join(METRICS) + " |",
            "|---" * (len(METRICS) + 1) + "|",
        ]
        for stage, values in s["ablation"].items():
            cells = [f"{values[m]:.0f}" if m == "faces" else f"{values[m]:.4f}" for m in METRICS]
            lines.append(f"| {stage} | " + " | ".join(cells) + " |")
        lines += [
            "",
            f"median seconds per object {s['median_seconds_per_object']:.2f}; "
            f"segmentation {s['median_segment_seconds']:.2f} s; retrieval "
            f"{s['median_retrieve_ms_per_part']:.2f} ms per part; median faces "
            f"{s['median_faces']:.0f}",
        ]
        if s["segmentation"]:
            lines.append(
                f"segmentation IoU vs part labels: GT→pred "
                f"{s['segmentation']['iou_gt_to_pred']:.3f}, pred→GT "
                f"{s['segmentation']['iou_pred_to_gt']:.3f}"
            )
        if s["lift"]:
            lift = s["lift"]
            lines += [
                "",
                "Image lift at 64³ (visual_hull; clouds box-normalized), mean F-score@0.05: "
                f"three views (front, top, left) {lift['f_score_005_three_views']:.3f}, "
                f"front view alone {lift['f_score_005_front_view']:.3f}; median lift "
                f"{lift['median_seconds_three_views']:.2f} s (three views), "
                f"{lift['median_seconds_front_view']:.2f} s (one)",
            ]
        if self.sweep:
            lines += ["", "| batch size | generation seconds |", "|---|---|"]
            lines += [f"| {b} | {t:.3f} |" for b, t in self.sweep.items()]
        lines += [
            "",
            "| object | parts | faces | F@0.02 | CD-L1 | NC | base F@0.02 | seconds |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for o in self.objects:
            lines.append(
                f"| {o.name} | {o.parts} | {o.meshrag['faces']:.0f} | "
                f"{o.meshrag['f_score_002']:.3f} | {o.meshrag['cd_l1']:.4f} | "
                f"{o.meshrag['normal_consistency']:.3f} | "
                f"{o.baseline['f_score_002']:.3f} | {sum(o.seconds.values()):.2f} |"
            )
        return "\n".join(lines) + "\n"


def _score(placed: Sequence[MeshData], gt: MeshData, samples: int, seed: int) -> dict[str, float]:
    from worker.pipeline.metrics import evaluate

    if not placed:
        return {m: float("nan") for m in METRICS} | {"faces": 0.0}
    merged = MeshData(
        np.vstack([m.vertices for m in placed]),
        np.vstack(
            [
                m.faces + off
                for m, off in zip(
                    placed, np.cumsum([0] + [len(m.vertices) for m in placed[:-1]]), strict=True
                )
            ]
        ),
    )
    return {
        k: float(v) for k, v in evaluate(merged, gt, samples=samples, seed=seed).as_dict().items()
    }


def _box_normalized(points: np.ndarray) -> np.ndarray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    out: np.ndarray = (points - (lo + hi) / 2) / max(float((hi - lo).max()), 1e-12)
    return out


def evaluate_lift(
    gt: MeshData, *, seed: int = 0, samples: int = 30_000, size: int = 256, resolution: int = 64
) -> dict[str, float]:
    """F-score@0.05 of the image lift from three views and from the front view alone.

    The views are rendered (``worker.pipeline.render``), encoded as PNG and lifted through
    the same path as an uploaded image prompt (``views.lift``); seconds include decoding.
    """
    from schemas.blobs import BlobRef
    from schemas.prompts import ImagePrompt, ImageViewRef
    from worker.pipeline.lift.views import lift
    from worker.pipeline.metrics import f_score
    from worker.pipeline.render import render_views, to_png
    from worker.pipeline.sampling import sample_mesh

    rng = np.random.default_rng(seed)
    gt_pts = _box_normalized(sample_mesh(gt, samples, rng)[0])
    rendered = render_views(gt, ("front", "top", "left"), size=size)
    pngs = {label: to_png(image) for label, (image, _) in rendered.items()}
    out: dict[str, float] = {}
    for name, labels in (("three_views", ("front", "top", "left")), ("front_view", ("front",))):
        dummy = BlobRef(key="0" * 64, size=1)
        prompt = ImagePrompt(views=[ImageViewRef(blob=dummy, view=v) for v in labels])  # type: ignore[arg-type]
        t0 = time.perf_counter()
        result = lift(
            prompt, None, {"resolution": resolution}, seed, images=[pngs[v] for v in labels]
        )
        out[f"seconds_{name}"] = time.perf_counter() - t0
        pred = sample_mesh(result.surface, samples, np.random.default_rng(seed))[0]
        out[f"f_score_005_{name}"] = f_score(_box_normalized(pred), gt_pts, 0.05)
    return out


def evaluate_object(
    path: Path,
    *,
    points: int = 8192,
    seed: int = 0,
    segmenter: str = DEFAULT_SEGMENTER,
    generator: str = DEFAULT_GENERATOR,
    batch_size: int = 8,
    samples: int = 30_000,
    labels_dir: Path | None = None,
    segmenter_config: dict[str, Any] | None = None,
    generator_config: dict[str, Any] | None = None,
    lift: bool = True,
    prune: float = DEFAULT_PRUNE,
) -> ObjectReport:
    from worker.pipeline.assemble import place
    from worker.pipeline.run import run_pipeline
    from worker.pipeline.sampling import sample_mesh

    gt = load_mesh(path)
    pts, nrm = sample_mesh(gt, points, np.random.default_rng(seed))
    cloud = PointCloud(pts, nrm)

    result = run_pipeline(
        cloud,
        segmenter=segmenter,
        segmenter_config=segmenter_config,
        generator=generator,
        generator_config=generator_config,
        batch_size=batch_size,
        seed=seed,
        prune=prune,
    )
    t0 = time.perf_counter()
    from worker.pipeline.assemble import export_scene

    export_scene(result.placed, "glb")  # assembly counts in the method's seconds
    seconds = {**result.seconds, "assemble": time.perf_counter() - t0}
    ok = [i for i, m in enumerate(result.meshes) if m is not None]
    meshes = [result.meshes[i] for i in ok]
    poses = [result.poses[i] for i in ok]
    ablation = {
        "unaligned": _score(meshes, gt, samples, seed),  # type: ignore[arg-type]
        "coarse": _score(
            [place(m, p.coarse) for m, p in zip(meshes, poses, strict=True)],  # type: ignore[arg-type, union-attr]
            gt,
            samples,
            seed,
        ),
    }
    ablation["icp"] = _score(result.unpruned, gt, samples, seed)
    ablation["pruned"] = _score(result.placed, gt, samples, seed)

    base = run_pipeline(
        cloud,
        segmenter="whole",
        generator=generator,
        generator_config=generator_config,
        batch_size=batch_size,
        seed=seed,
        prune=prune,
    )
    seg = None
    if labels_dir is not None and (labels_dir / f"{path.stem}.ply").exists():
        gt_pts, gt_lab = read_part_labels(labels_dir / f"{path.stem}.ply")
        seg = segmentation_iou(cloud.points, result.labels, gt_pts, gt_lab)
    n_retrieved = max(1, len(ok))
    return ObjectReport(
        name=path.stem,
        faces_gt=gt.n_faces,
        meshrag=ablation["pruned"],
        baseline=_score(base.placed, gt, samples, seed),
        ablation=ablation,
        seconds=seconds,
        baseline_seconds=sum(base.seconds.values()),
        parts=len(result.parts),
        generator_calls=result.generator_calls,
        segmentation=seg,
        retrieve_ms_per_part=1000 * seconds["retrieve"] / n_retrieved,
        lift=evaluate_lift(gt, seed=seed, samples=samples) if lift else None,
    )


def batch_sweep(
    paths: Iterable[Path],
    sizes: Sequence[int] = (1, 2, 4, 8, 16),
    *,
    points: int = 8192,
    seed: int = 0,
    segmenter: str = DEFAULT_SEGMENTER,
    generator: str = DEFAULT_GENERATOR,
    repeats: int = 3,
) -> dict[int, float]:
    """Generation seconds for all parts of all objects at each batch size (same parts),
    the median of ``repeats`` interleaved rounds."""
    from worker.pipeline.run import generate_parts, segment_cloud
    from worker.pipeline.sampling import sample_mesh

    parts = []
    for path in paths:
        gt = load_mesh(path)
        pts, nrm = sample_mesh(gt, points, np.random.default_rng(seed))
        parts += segment_cloud(PointCloud(pts, nrm), segmenter, None, seed)[1]
    # sizes interleaved over `repeats` rounds, median per size: a shared machine's noise
    # then hits every size alike instead of whichever ran during a busy moment
    times: dict[int, list[float]] = {int(s): [] for s in sizes}
    for _ in range(repeats):
        for size in sizes:
            t0 = time.perf_counter()
            generate_parts(parts, generator, None, size, seed)
            times[int(size)].append(time.perf_counter() - t0)
    return {size: statistics.median(ts) for size, ts in times.items()}


def plot_sweep(sweep: dict[int, float], out: Path, title: str = "") -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise RuntimeError("the sweep plot needs matplotlib: pip install 'meshrag[eval]'") from exc
    fig, ax = plt.subplots(figsize=(5, 3.5))
    sizes = sorted(sweep)
    ax.plot(sizes, [sweep[s] for s in sizes], marker="o")
    ax.set_xscale("log", base=2)
    ax.set_xticks(sizes, [str(s) for s in sizes])
    ax.set_xlabel("batch size (parts per generator call)")
    ax.set_ylabel("generation seconds (all parts)")
    ax.set_title(title or "generation time vs batch size")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
