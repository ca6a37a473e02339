"""The edit job's front stage with persistence around it (called by ``service.plan``).

An edit job names its base version (resolved to a version id at submit) and one kind of
guidance. Planning decides what is kept and what must be generated, and writes it on the
job (``jobs.edit``): the alignment of the base onto the guidance, the kept parts (same
mesh blobs, part ids and transforms: the version stays in the asset's frame), and the
cloud of the parts to generate, brought from the guidance's frame into the asset's by the
inverse alignment. Generation and placement then run as for any job; ``service.finalize``
adds the kept parts back and commits the version with the base as its expected head.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.errors import Conflict, InvalidRequest
from schemas.prompts import ImagePrompt, PointCloudPrompt
from schemas.requests import EditRequest, PartOps
from schemas.results import PartManifest, VersionManifest
from storage import repo
from storage.blobs import BlobRef
from worker.pipeline.types import MeshData, PointCloud


@dataclass
class EditPlan:
    """What planning decided. cloud : the points to segment and generate (None: nothing);
    presegmented : labels for ``cloud`` when the parts are already known (regenerate)."""

    record: dict[str, Any]
    cloud: PointCloud | None
    presegmented: np.ndarray | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)
    lift_record: dict[str, Any] | None = None
    blobs: list[BlobRef] = field(default_factory=list)


def load_base(rt: Any, version_id: uuid.UUID) -> tuple[int, VersionManifest, list[MeshData]]:
    """(number, manifest, placed part meshes) of the base version."""
    from storage.models import AssetVersion
    from worker.pipeline.assemble import mesh_from_bytes, place

    with rt.db.session() as s:
        version = s.get(AssetVersion, version_id)
        if version is None:
            raise InvalidRequest(f"base version {version_id} does not exist")
        number, manifest_key = version.number, version.manifest_key
    manifest = VersionManifest.model_validate_json(rt.blobs.get(manifest_key))
    placed = [
        place(mesh_from_bytes(rt.blobs.get(p.mesh)), np.asarray(p.transform, dtype=np.float64))
        for p in manifest.parts
    ]
    return number, manifest, placed


def resolve_parts(manifest: VersionManifest, refs: list[str]) -> list[int]:
    """Positions in ``manifest.parts`` of parts named by part id or by index."""
    by_id = {p.part_id: n for n, p in enumerate(manifest.parts) if p.part_id}
    by_index = {str(p.index): n for n, p in enumerate(manifest.parts)}
    out = []
    for ref in refs:
        pos = by_id.get(ref, by_index.get(ref))
        if pos is None:
            known = ", ".join(
                f"{p.index} ({p.part_id[:8]})" if p.part_id else str(p.index)
                for p in manifest.parts
            )
            raise InvalidRequest(
                f"part {ref!r} is not in version {manifest.version}; its parts are: {known}"
            )
        out.append(pos)
    return out


def resolve_ops(manifest: VersionManifest, ops: PartOps) -> tuple[list[int], list[int]]:
    """Positions in ``manifest.parts`` of the parts ``ops`` removes and regenerates, each
    part once (a part named twice, by id and by index or repeated, counts once). A part
    both removed and regenerated, however it is named, is refused (InvalidRequest)."""
    removed = list(dict.fromkeys(resolve_parts(manifest, ops.remove)))
    regenerated = list(dict.fromkeys(resolve_parts(manifest, ops.regenerate)))
    both = set(removed) & set(regenerated)
    if both:
        part = manifest.parts[min(both)]
        raise InvalidRequest(
            f"part {part.index} ({part.part_id or 'no id'}) of version {manifest.version} is "
            "both removed and regenerated"
        )
    return removed, regenerated


def _kept(parts: list[PartManifest]) -> list[dict[str, Any]]:
    """The base's parts an edit keeps, as they are (the version stays in the asset's frame)."""
    return [p.model_dump(mode="json") for p in parts]


def _guidance_cloud(
    rt: Any, request: EditRequest, job_id: uuid.UUID
) -> tuple[PointCloud, dict[str, float], dict[str, Any] | None, list[BlobRef]]:
    """P_edited in the asset's frame (when the guidance fixes one): (cloud, seconds, lift
    record, blobs written)."""
    from worker.service import load_prompt

    guidance = request.guidance
    assert isinstance(guidance, PointCloudPrompt | ImagePrompt)
    return load_prompt(rt, job_id, guidance, request.lifter, request.lifter_config, request.seed)


def plan_edit(rt: Any, job_id: uuid.UUID, request: EditRequest, base_id: uuid.UUID) -> EditPlan:
    """Decide what the edit keeps and what it generates (see the module docstring)."""
    from worker.pipeline.edit import residual_of, sample_parts, to_frame
    from worker.pipeline.sampling import surface_area

    _check_base_is_head(rt, request, base_id)
    number, manifest, placed = load_base(rt, base_id)
    record: dict[str, Any] = {
        "base_version": number,
        "base_version_id": str(base_id),
        "guidance": request.guidance.kind,
        "explained": request.explained,
        "generator": request.generator,
        "seed": request.seed,
    }
    guidance = request.guidance
    if isinstance(guidance, PartOps):
        removed, regenerated = resolve_ops(manifest, guidance)
        gone = set(removed) | set(regenerated)
        kept = [p for n, p in enumerate(manifest.parts) if n not in gone]
        record.update(
            alignment=np.eye(4).tolist(),
            kept=_kept(kept),
            removed=[manifest.parts[n].part_id or str(manifest.parts[n].index) for n in removed],
            regenerated=[
                manifest.parts[n].part_id or str(manifest.parts[n].index) for n in regenerated
            ],
        )
        if guidance.generator:
            record["generator"] = guidance.generator
        if guidance.seed is not None:
            record["seed"] = guidance.seed
        clouds: list[PointCloud] = []
        labels: list[np.ndarray] = []
        for k, n in enumerate(regenerated):
            if not surface_area(placed[n]) > 0.0:
                part = manifest.parts[n]
                raise InvalidRequest(
                    f"part {part.index} ({part.part_id or 'no id'}) of version {number} has no "
                    "surface area (its triangles are degenerate): there is nothing to "
                    "regenerate it from; remove it instead"
                )
            points = max(256, manifest.parts[n].points or 0)
            part_cloud = sample_parts([placed[n]], points, request.seed + k)
            clouds.append(part_cloud)
            labels.append(np.full(len(part_cloud), k, dtype=np.int64))
        plan = EditPlan(record=record, cloud=None)
        if guidance.add is not None:
            add_cloud, seconds, _, _ = _guidance_cloud(
                rt, request.model_copy(update={"guidance": guidance.add}), job_id
            )
            plan.stage_seconds.update(seconds)
            record["added_points"] = len(add_cloud)
            clouds.append(add_cloud)
            labels.append(np.full(len(add_cloud), -1, dtype=np.int64))  # segmented later
        if not clouds:
            if not kept:
                raise InvalidRequest("the edit removes every part: nothing would be left")
            return plan
        plan.cloud = PointCloud(
            np.concatenate([c.points for c in clouds]),
            np.concatenate([c.normals for c in clouds if c.normals is not None])
            if all(c.normals is not None for c in clouds)
            else None,
        )
        plan.presegmented = np.concatenate(labels)
        return plan

    if not any(surface_area(p) > 0.0 for p in placed):
        raise InvalidRequest(
            f"version {number} has no surface area (every triangle of its parts is "
            "degenerate): it cannot be aligned to the guidance; generate a new asset from "
            "the guidance instead"
        )
    cloud, seconds, lift_record, refs = _guidance_cloud(rt, request, job_id)
    t0 = time.perf_counter()
    hull = _base_hull(request, placed)
    residual = residual_of(
        placed,
        cloud,
        threshold=request.explained,
        min_points=request.min_residual_points,
        seed=request.seed,
        hull=hull,
    )
    seconds["align"] = time.perf_counter() - t0
    if hull is not None:
        record["base_hull_points"] = len(hull)
        record["base_hull_used"] = residual.hull_used
    alignment = residual.alignment.transform
    record.update(
        alignment=alignment.tolist(),
        alignment_start=residual.alignment.start,
        alignment_residual=residual.alignment.residual,
        # the version stays in the asset's frame: kept parts where they were, the residual
        # brought back from the guidance's frame (named views have no absolute size)
        kept=_kept(list(manifest.parts)),
        removed=[],
        regenerated=[],
        guidance_points=len(cloud),
        explained_points=int(residual.explained.sum()),
        residual_points=int(residual.residual.sum()),
    )
    plan = EditPlan(
        record=record, cloud=None, stage_seconds=seconds, lift_record=lift_record, blobs=refs
    )
    if residual.residual.sum() >= max(64, request.min_residual_points):
        plan.cloud = to_frame(
            cloud.subset(residual.residual), np.linalg.inv(alignment).astype(np.float64)
        )
    return plan


def _base_hull(request: EditRequest, placed: list[MeshData]) -> PointCloud | None:
    """For image guidance carved by ``visual_hull``: the base's own visual hull from the
    directions of the guidance's known views (:func:`worker.pipeline.edit.base_hull`),
    points with normals in the asset's frame; None for other guidance, or no hull. Its
    time counts in the edit's ``align`` seconds (about that of the guidance's lift)."""
    from worker.pipeline.edit import base_hull
    from worker.pipeline.lift import LIFTERS, lifter_for
    from worker.pipeline.lift.views import camera_for

    guidance = request.guidance
    if not isinstance(guidance, ImagePrompt):
        return None
    name = lifter_for("image", request.lifter).name
    if name != "visual_hull":
        return None
    # each view's direction as the lift reads it; an "unknown" view's is a guess: not used
    cameras = [camera_for(v, 1, 1) for v in guidance.views]
    directions = [(cam.azimuth, cam.elevation) for cam, _, known in cameras if known]
    lifter = LIFTERS.cached(name, request.lifter_config)
    return base_hull(
        placed, directions, lambda views: lifter.lift_images(views, request.seed), seed=request.seed
    )


def _check_base_is_head(rt: Any, request: EditRequest, base_id: uuid.UUID) -> None:
    """Fail early (before generating) when the base is no longer the head and the edit
    does not ask for a branch; the commit checks again (compare-and-swap) for races."""
    from storage.models import Asset

    if request.branch:
        return
    with rt.db.session() as s:
        asset = s.get(Asset, request.asset_id)
        if asset is not None and asset.head_version_id != base_id:
            raise Conflict(
                repo.head_moved_message(s, request.asset_id, base_id, asset.head_version_id)
            )


def check_edit(rt: Any, request: EditRequest) -> uuid.UUID:
    """Submit-time checks of an edit; returns the base version's id.

    The asset and base version exist; a base given by number is still the head unless
    the edit branches (Conflict); part operations name parts the base has, none both
    removed and regenerated.
    """
    with rt.db.session() as s:
        version = repo.get_version(
            s, request.asset_id, None if request.base_version == "head" else request.base_version
        )
        base_id, manifest_key = version.id, version.manifest_key
    if request.base_version != "head":
        _check_base_is_head(rt, request, base_id)
    guidance = request.guidance
    if isinstance(guidance, PartOps):
        manifest = VersionManifest.model_validate_json(rt.blobs.get(manifest_key))
        try:
            removed, _ = resolve_ops(manifest, guidance)
        except InvalidRequest:
            if request.base_version == "head":
                _check_head_moved_past(rt, request.asset_id, version.parent_id, manifest, guidance)
            raise
        if len(removed) == len(manifest.parts) and not (guidance.add or guidance.regenerate):
            raise InvalidRequest("the edit removes every part: nothing would be left")
    return base_id


#: how many versions back a part the head lacks is looked for (:func:`_check_head_moved_past`)
HEAD_RACE_DEPTH = 5


def _check_head_moved_past(
    rt: Any,
    asset_id: uuid.UUID,
    parent_id: uuid.UUID | None,
    head: VersionManifest,
    ops: PartOps,
) -> None:
    """A "head" edit naming a part id the head lacks: when one of the head's last few
    ancestors has it, the head moved after the caller read it (another edit removed or
    regenerated the part), a Conflict (409) naming both versions, not a bad request."""
    from storage.models import AssetVersion

    known = {p.part_id for p in head.parts if p.part_id}
    missing = [r for r in [*ops.remove, *ops.regenerate] if r not in known and not r.isdigit()]
    for _ in range(HEAD_RACE_DEPTH):
        if parent_id is None or not missing:
            return
        with rt.db.session() as s:
            row = s.get(AssetVersion, parent_id)
            if row is None:
                return
            number, key, parent_id = row.number, row.manifest_key, row.parent_id
        ancestor = VersionManifest.model_validate_json(rt.blobs.get(key))
        had = {p.part_id for p in ancestor.parts} & set(missing)
        if had:
            raise Conflict(
                f"part {sorted(had)[0]} is in version {number} but not in the head, version "
                f"{head.version}: the head moved after it was read; edit the new head, or "
                f"give base_version={number} with branch"
            )
