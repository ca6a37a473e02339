"""`meshrag eval-edit`: the paper's editing experiment on a folder of meshes.

For each mesh, normalized (box centre at the origin, longest side 1):

1. the *initial version*: 8,192 points with normals sampled from it (seeded), segmented by
   the default segmenter, half the segments removed (seeded; at least one removed and one
   kept, :func:`split_segments`), the rest submitted as a point-cloud prompt → version 1;
2. front, top and left orthographic views of the complete object, uploaded with explicit
   cameras (azimuth, elevation, ortho_scale), so the lift works in the object's own frame;
3. the *edit*: an :class:`~schemas.requests.EditRequest` of version 1 guided by the views
   → version 2; beside it *from scratch*: a generate job on the same views (a new asset);
4. each result scored against the complete object: F-score@0.02 and @0.05 and CD-L1
   (``worker.pipeline.metrics.evaluate``), PSNR and SSIM of shaded renders with the GT
   views' cameras (alpha over black, mean over the three views), face count, and the job's
   wall time from submit to done. For the edit, every part whose ``part_id`` is also in
   version 1 must have the same mesh blob key and the same stored bytes ("kept").

Jobs run through a :class:`~worker.client.Client` (an embedded one in a temporary
MESHRAG_HOME by default), so the whole job path is measured, as a user would see it.
"""

from __future__ import annotations

import io
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from schemas.errors import MeshragError
from schemas.jobs import JobState
from worker.history import MOVED_TOLERANCE
from worker.pipeline.types import FloatArray, IntArray, MeshData, PointCloud

if TYPE_CHECKING:
    from schemas.prompts import ImageViewRef
    from schemas.requests import EditRequest, GenerateRequest
    from worker.client import Client
    from worker.pipeline.cameras import Camera

__all__ = [
    "COLUMNS",
    "METHODS",
    "EditEvalReport",
    "EditObjectReport",
    "JobFailed",
    "PartCheck",
    "composite_rgb",
    "evaluate_edit_mesh",
    "evaluate_edit_object",
    "kept_parts",
    "split_segments",
]

VIEWS = ("front", "top", "left")
#: the rows of each object: the partial version 1, its edit (version 2), from scratch
METHODS = ("initial", "edit", "scratch")
METHOD_NAMES = {"initial": "initial (partial)", "edit": "edit (v1 → v2)", "scratch": "from scratch"}
#: per method, in table order
COLUMNS = ("f_score_002", "f_score_005", "cd_l1", "psnr", "ssim", "faces", "seconds")
HEADERS = ("F@0.02", "F@0.05", "CD-L1", "PSNR", "SSIM", "faces", "seconds")
PROMPT_POINTS = 8192


def split_segments(labels: IntArray, seed: int) -> tuple[NDArray[np.bool_], IntArray]:
    """labels : (n,) int segment per point -> (keep (n,) bool, removed segment ids (r,)).

    Half the segments (rounded down, so at least one is removed and one kept) go, picked by
    a seeded permutation. Raises ValueError with fewer than two segments.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"labels must be (n,), got {labels.shape}")
    segments = np.unique(labels)
    if len(segments) < 2:
        raise ValueError(f"need at least two segments to remove half of them, got {len(segments)}")
    n_remove = len(segments) // 2  # ≥ 1 and < len(segments) for two or more
    removed = np.sort(np.random.default_rng(seed).permutation(segments)[:n_remove])
    return ~np.isin(labels, removed), removed.astype(np.int64)


def cloud_npz(cloud: PointCloud) -> bytes:
    """A cloud as NPZ bytes: ``points`` (n,3) and, when present, ``normals`` (n,3)."""
    arrays = {"points": cloud.points}
    if cloud.normals is not None:
        arrays["normals"] = cloud.normals
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def composite_rgb(rgba: NDArray[np.uint8]) -> FloatArray:
    """(h,w,4) uint8 RGBA -> (h,w,3) float in [0, 1], composited over black."""
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"image must be (h,w,4) RGBA, got {rgba.shape}")
    rgb = rgba[..., :3].astype(np.float64) / 255.0
    out: FloatArray = rgb * (rgba[..., 3:4].astype(np.float64) / 255.0)
    return out


def image_scores(
    pred: MeshData, gt_views: Mapping[str, tuple[FloatArray, Camera]]
) -> dict[str, float]:
    """PSNR and SSIM of ``pred`` rendered with each GT view's camera, mean over views.

    ``pred`` must already be in the frame the GT views were rendered in; ``gt_views`` maps a
    view label to its (h,w,3) float render (see :func:`composite_rgb`) and camera.
    """
    from worker.pipeline.metrics import psnr, ssim
    from worker.pipeline.render import render

    out: dict[str, float] = {}
    for label, (gt_image, camera) in gt_views.items():
        image = composite_rgb(render(pred, camera, "shaded"))
        out[f"psnr_{label}"] = psnr(image, gt_image)
        out[f"ssim_{label}"] = ssim(image, gt_image)
    out["psnr"] = float(np.mean([out[f"psnr_{v}"] for v in gt_views]))
    out["ssim"] = float(np.mean([out[f"ssim_{v}"] for v in gt_views]))
    return out


def score_mesh(
    pred: MeshData,
    gt: MeshData,
    gt_views: Mapping[str, tuple[FloatArray, Camera]],
    *,
    samples: int,
    seed: int,
) -> dict[str, float]:
    """Geometry (in GT-box units) and image scores of ``pred`` against the normalized ``gt``."""
    from worker.pipeline.metrics import evaluate, normalize_pair

    m = evaluate(pred, gt, samples=samples, seed=seed)
    # the same similarity evaluate applies; gt is normalized already, so it is ~identity
    pred_n, _ = normalize_pair(pred, gt)
    return {
        "f_score_002": m.f_score_002,
        "f_score_005": m.f_score_005,
        "cd_l1": m.cd_l1,
        "faces": float(m.faces),
        **image_scores(pred_n, gt_views),
    }


class PartCheck(NamedTuple):
    """Parts of an edited version against its base, by ``part_id``."""

    kept: int
    added: int
    dropped: int
    #: every kept part has the base part's mesh blob key, the same stored bytes and the
    #: same transform (an edit keeps the asset's frame: a kept part does not move)
    identical: bool


def kept_parts(client: Client, asset_id: uuid.UUID, base: int, version: int) -> PartCheck:
    """Compare ``version`` with ``base`` of one asset: a part whose ``part_id`` is in both is
    kept, one only in ``version`` added, one only in ``base`` dropped. Parts without an id
    cannot be matched and count as added (or dropped)."""
    old = {p.part_id: p for p in client.manifest(asset_id, base).parts if p.part_id}
    kept = added = 0
    identical = True
    seen: set[str] = set()
    for part in client.manifest(asset_id, version).parts:
        before = old.get(part.part_id) if part.part_id else None
        if before is None:
            added += 1
            continue
        kept += 1
        seen.add(part.part_id)
        moved = np.max(np.abs(np.subtract(part.transform, before.transform))) > MOVED_TOLERANCE
        if (
            moved
            or part.mesh.key != before.mesh.key
            or client.rt.blobs.get(part.mesh) != client.rt.blobs.get(before.mesh)
        ):
            identical = False
    dropped = len(client.manifest(asset_id, base).parts) - len(seen)
    return PartCheck(kept, added, dropped, identical)


@dataclass
class EditObjectReport:
    """One object: its three results' scores (``METHODS`` → ``COLUMNS`` and per-view
    image scores), the split of the prompt, and the kept-part check of the edit.

    Parts are counted by ``part_id`` against version 1 (:func:`kept_parts`).
    ``edit_error`` is set (and the edit's scores are nan) when the edit job was refused or
    failed; ``kept_identical`` is then None.
    """

    name: str
    faces_gt: int
    segments: int
    removed_segments: int
    prompt_points: int
    initial: dict[str, float]
    edit: dict[str, float]
    scratch: dict[str, float]
    kept_parts: int = 0
    added_parts: int = 0
    dropped_parts: int = 0
    kept_identical: bool | None = None
    edit_error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if v == v]
    return float(np.mean(finite)) if finite else float("nan")


@dataclass
class EditEvalReport:
    objects: list[EditObjectReport]
    settings: dict[str, Any] = field(default_factory=dict)

    def mean(self, method: str, column: str) -> float:
        return _nanmean([getattr(o, method).get(column, float("nan")) for o in self.objects])

    def summary(self) -> dict[str, Any]:
        both = [
            o
            for o in self.objects
            if o.edit.get("f_score_002", float("nan")) == o.edit.get("f_score_002")
            and o.edit_error is None
        ]
        checked = [o.kept_identical for o in self.objects if o.kept_identical is not None]
        return {
            "objects": len(self.objects),
            "mean": {m: {c: self.mean(m, c) for c in COLUMNS} for m in METHODS},
            "edited": len(both),
            "edit_beats_scratch_f_score_002": sum(
                o.edit["f_score_002"] > o.scratch["f_score_002"] for o in both
            ),
            "kept_identical": all(checked) if checked else None,
            "kept_parts": sum(o.kept_parts for o in self.objects),
            "added_parts": sum(o.added_parts for o in self.objects),
            "dropped_parts": sum(o.dropped_parts for o in self.objects),
            "edit_errors": {o.name: o.edit_error for o in self.objects if o.edit_error},
        }

    def to_json(self) -> str:
        from worker.evaluate import report_json

        return report_json(self.settings, self.summary(), [o.as_dict() for o in self.objects])

    def to_markdown(self) -> str:
        s = self.summary()
        lines = [
            "| object | method | " + " | ".join(HEADERS) + " |",
            "|---" * (len(HEADERS) + 2) + "|",
        ]
        for o in self.objects:
            for m in METHODS:
                lines.append(f"| {o.name} | {METHOD_NAMES[m]} | {_cells(getattr(o, m))} |")
        for m in METHODS:
            lines.append(f"| **mean** | {METHOD_NAMES[m]} | {_cells(s['mean'][m])} |")
        identical = {True: "yes", False: "no", None: "n/a (no edit ran)"}[s["kept_identical"]]
        lines += [
            "",
            f"edit beats from-scratch on F@0.02: {s['edit_beats_scratch_f_score_002']} of "
            f"{s['edited']} objects",
            f"kept parts unchanged (bytes and place): {identical} ({s['kept_parts']} kept, "
            f"{s['added_parts']} added, {s['dropped_parts']} dropped over {s['edited']} edits)",
        ]
        for name, error in s["edit_errors"].items():
            lines.append(f"edit failed on {name}: {error}")
        return "\n".join(lines) + "\n"


def _cells(values: Mapping[str, float]) -> str:
    cells = []
    for column in COLUMNS:
        v = values.get(column, float("nan"))
        if v != v:
            cells.append("–")
        elif column == "faces":
            cells.append(f"{v:.0f}")
        elif column in ("psnr", "seconds"):
            cells.append(f"{v:.2f}")
        else:
            cells.append(f"{v:.4f}")
    return " | ".join(cells)


def _nan_scores(views: tuple[str, ...] = VIEWS) -> dict[str, float]:
    nan = float("nan")
    return {c: nan for c in COLUMNS} | {f"{k}_{v}": nan for k in ("psnr", "ssim") for v in views}


class JobFailed(ValueError):
    """A job of the experiment finished without a version."""


def _run(
    client: Client, request: GenerateRequest | EditRequest, timeout: float
) -> tuple[uuid.UUID, int, float]:
    """Submit and wait: (asset id, version, seconds from submit to done); JobFailed else."""
    t0 = time.perf_counter()
    job = client.submit(request)
    st = client.wait(job, timeout=timeout, poll=0.05)
    seconds = time.perf_counter() - t0
    if st.state is not JobState.succeeded or st.result is None:
        why = st.error.message if st.error else st.state.value
        raise JobFailed(f"job {st.state.value}: {why}")
    return st.result.asset_id, st.result.version, seconds


def _load_version(client: Client, asset_id: uuid.UUID, version: int, workdir: Path) -> MeshData:
    from worker.evaluate import load_mesh

    out = client.export(asset_id, workdir / f"{asset_id}-v{version}.glb", version=version)
    return load_mesh(out)


def evaluate_edit_mesh(
    client: Client,
    mesh: MeshData,
    name: str,
    workdir: Path,
    *,
    seed: int = 0,
    size: int = 256,
    samples: int = 30_000,
    points: int = PROMPT_POINTS,
    timeout: float = 600.0,
    edit: bool = True,
) -> EditObjectReport:
    """The experiment on one mesh (see the module doc); files go to ``workdir``.

    Raises ValueError (:class:`JobFailed` for a failed job) or MeshragError when the initial
    version or the from-scratch run cannot be made; a refused or failed edit is recorded in
    the report instead.
    ``edit=False`` skips the edit (its scores are nan, ``edit_error`` says so).
    """
    from schemas.prompts import CameraSpec
    from schemas.requests import EditRequest, GenerateRequest
    from worker.pipeline.render import normalize_mesh, render_views, to_png
    from worker.pipeline.sampling import sample_mesh
    from worker.pipeline.segment import SEGMENTERS

    gt = normalize_mesh(mesh)
    pts, nrm = sample_mesh(gt, points, np.random.default_rng(seed))
    cloud = PointCloud(pts, nrm)
    labels = SEGMENTERS.get("convex").build({}).segment(cloud, seed)
    keep, removed = split_segments(labels, seed)
    prompt = client.upload_prompt(cloud_npz(cloud.subset(keep)), filename="partial.npz")
    try:
        asset, v1, t_initial = _run(
            client, GenerateRequest(prompt=prompt, asset_name=name, seed=seed), timeout
        )
    except JobFailed as exc:
        raise JobFailed(f"initial version: {exc}") from None

    rendered = render_views(gt, VIEWS, size=size)
    views: list[ImageViewRef] = []
    for label, (image, cam) in rendered.items():
        spec = CameraSpec(
            azimuth=cam.azimuth,
            elevation=cam.elevation,
            projection="orthographic",
            ortho_scale=cam.ortho_scale,
        )
        views.append(
            client.upload_image(to_png(image), camera=spec, filename=f"{name}-{label}.png")
        )
    image_prompt = client.image_prompt(views)
    gt_views = {label: (composite_rgb(image), cam) for label, (image, cam) in rendered.items()}

    def scored(asset_id: uuid.UUID, version: int, seconds: float) -> dict[str, float]:
        pred = _load_version(client, asset_id, version, workdir)
        return score_mesh(pred, gt, gt_views, samples=samples, seed=seed) | {"seconds": seconds}

    initial = scored(asset, v1, t_initial)
    edited, check = _nan_scores(), None
    edit_error: str | None = "not run"
    if edit:
        try:
            _, v2, t_edit = _run(
                client,
                EditRequest(asset_id=asset, base_version=v1, guidance=image_prompt, seed=seed),
                timeout,
            )
            edit_error = None
        except JobFailed as exc:
            edit_error = str(exc)
        except MeshragError as exc:
            edit_error = f"refused: {exc.code.value}: {exc.message}"
    if edit_error is None:
        edited = scored(asset, v2, t_edit)
        check = kept_parts(client, asset, v1, v2)

    try:
        s_asset, s_version, t_scratch = _run(
            client,
            GenerateRequest(prompt=image_prompt, asset_name=f"{name} (from scratch)", seed=seed),
            timeout,
        )
    except JobFailed as exc:
        raise JobFailed(f"from scratch: {exc}") from None
    return EditObjectReport(
        name=name,
        faces_gt=mesh.n_faces,
        segments=len(np.unique(labels)),
        removed_segments=len(removed),
        prompt_points=int(keep.sum()),
        initial=initial,
        edit=edited,
        scratch=scored(s_asset, s_version, t_scratch),
        kept_parts=check.kept if check else 0,
        added_parts=check.added if check else 0,
        dropped_parts=check.dropped if check else 0,
        kept_identical=check.identical if check else None,
        edit_error=edit_error,
    )


def evaluate_edit_object(
    client: Client, path: Path, workdir: Path, **kwargs: Any
) -> EditObjectReport:
    """:func:`evaluate_edit_mesh` on a mesh file (named by its stem)."""
    from worker.evaluate import load_mesh

    return evaluate_edit_mesh(client, load_mesh(path), path.stem, workdir, **kwargs)
