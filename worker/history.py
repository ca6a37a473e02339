"""An asset's history: import a mesh as a new asset, diff two versions, revert, list.

Each function takes a :class:`worker.service.Runtime`. Blobs are content-addressed and
written before the transaction (as finalize does); the version, the asset it may create
and the blob rows it refers to are one transaction, so a failure leaves no version.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from schemas.blobs import BlobRef
from schemas.errors import InvalidPrompt, InvalidRequest
from schemas.fields import MAX_MESSAGE_CHARS, AssetName, Message, Text
from schemas.results import PartManifest, VersionDiff, VersionInfo, VersionManifest
from storage import repo
from storage.blobs import put_many
from storage.models import AssetVersion, as_utc
from worker.service import Runtime

#: A kept part whose transform differs by more than this (any entry) counts as moved.
MOVED_TOLERANCE = 1e-9


def checked_field(kind: Any, value: str, what: str) -> str:
    """``value`` checked as the request models check their ``kind`` field (an asset name,
    a version message): InvalidRequest naming ``what`` otherwise."""
    from pydantic import TypeAdapter, ValidationError

    try:
        return str(TypeAdapter(kind).validate_python(value))
    except ValidationError as exc:
        problem = exc.errors()[0]["msg"].removeprefix("Value error, ")
        raise InvalidRequest(f"{what} {value[:40]!r}: {problem}") from None


def checked_name(name: str) -> str:
    """An asset name checked as a request's ``asset_name`` is (InvalidRequest otherwise)."""
    return checked_field(AssetName, name, "the asset name")


def version_info(
    session: Session,
    version: AssetVersion,
    parent: int | None,
    refs: dict[str, BlobRef] | None = None,
) -> VersionInfo:
    """The wire form of one version row (``parent``: the parent's number; ``refs``: its
    blobs' refs when read already, else read here)."""
    if refs is None:
        refs = repo.blob_refs(session, [version.mesh_key, version.manifest_key])
    stats = version.stats or {}
    return VersionInfo(
        asset_id=version.asset_id,
        version_id=version.id,
        number=version.number,
        parent=parent,
        job_id=version.job_id,
        created_at=as_utc(version.created_at),
        message=version.message,
        parts=int(stats.get("parts", 0)),
        faces=int(stats.get("faces", 0)),
        mesh=refs[version.mesh_key],
        manifest=refs[version.manifest_key],
    )


def history(rt: Runtime, asset_id: uuid.UUID) -> list[VersionInfo]:
    """Every version of the asset, by number, each with its parent's number."""
    with rt.db.session() as s:
        rows = repo.versions(s, asset_id)
        numbers = {v.id: v.number for v in rows}
        # every version's blobs in one query, not two per version (history grows)
        refs = repo.blob_refs(s, [k for v in rows for k in (v.mesh_key, v.manifest_key)])
        return [
            version_info(s, v, numbers.get(v.parent_id) if v.parent_id else None, refs)
            for v in rows
        ]


def manifest(rt: Runtime, asset_id: uuid.UUID, number: int | None = None) -> VersionManifest:
    """Version ``number``'s manifest (the head's when None)."""
    with rt.db.session() as s:
        key = repo.get_version(s, asset_id, number).manifest_key
    return VersionManifest.model_validate_json(rt.blobs.get(key))


def _manifest_bytes(m: VersionManifest) -> bytes:
    return json.dumps(m.model_dump(mode="json"), sort_keys=True).encode()


# -- import -------------------------------------------------------------------------------


def import_mesh(rt: Runtime, data: bytes, filename: str, name: str | None = None) -> VersionInfo:
    """Make an existing mesh file version 1 of a new asset (``worker.pipeline.importer``).

    Stores the file (as the manifest's prompt), each part's mesh (PLY, own frame), the GLB
    (one node per part, ``part_000``…) and a manifest (segmenter and generator
    ``"import"``, fresh part ids). The asset and its version are one transaction. Bad input
    (not a mesh, empty, no triangles, over the prompt size limit) is InvalidPrompt before
    anything is written.
    """
    from worker.pipeline.assemble import export_scene, mesh_to_ply, place
    from worker.pipeline.importer import flat_nodes, import_format, load_mesh_file, split_parts

    limit = rt.settings.max_prompt_bytes
    if len(data) > limit:
        raise InvalidPrompt(f"{filename} is {len(data)} bytes; the limit is {limit}")
    filename = checked_field(Text, filename, "the file name")  # it names the asset and version
    if name is not None:
        name = checked_name(name)
    try:
        fmt = import_format(filename)
        if not data:
            raise ValueError(f"{filename} is empty (0 bytes)")
        loaded = load_mesh_file(data, fmt)
        parts = split_parts(loaded)
        left_out = flat_nodes(loaded) if fmt in ("glb", "gltf") else []
    except ValueError as exc:
        message = str(exc)
        raise InvalidPrompt(message if filename in message else f"{filename}: {message}") from None

    placed = [place(mesh, transform) for mesh, transform in parts]
    names = [f"part_{i:03d}" for i in range(len(parts))]
    glb = export_scene(placed, "glb", names=names)
    part_refs = put_many(rt.blobs, [(mesh_to_ply(mesh), "application/x-ply") for mesh, _ in parts])
    (prompt_ref,) = put_many(rt.blobs, [(data, "application/octet-stream")])
    manifests = [
        PartManifest(
            part_id=uuid.uuid4().hex,
            index=i,
            mesh=ref,
            transform=np.asarray(transform, np.float64).tolist(),
            segment=i,
            points=0,
            generator="import",
            seed=0,
            faces=mesh.n_faces,
        )
        for i, ((mesh, transform), ref) in enumerate(zip(parts, part_refs, strict=True))
    ]
    stats = {
        "parts": len(parts),
        "faces": sum(m.n_faces for m in placed),
        "vertices": sum(len(m.vertices) for m in placed),
        "source": Path(filename).name,
    }
    message = f"import {Path(filename).name}"
    if left_out:  # said where history shows it: the file had more nodes than the asset
        stats["left_out_nodes"] = len(left_out)
        shown = [repr(n)[:80] for n in left_out[:5]]  # repr: no control character
        more = ", …" if len(left_out) > 5 else ""
        message += f" ({len(left_out)} node(s) with no surface left out: {', '.join(shown)}{more})"
    with rt.db.session() as s:
        asset = repo.create_asset(s, name if name is not None else Path(filename).stem[:200])
        asset_id = asset.id

        def write_blobs(number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
            m = VersionManifest(
                asset_id=asset_id,
                version=number,
                parent_version=parent,
                job_id=None,
                segmenter="import",
                generator="import",
                seed=0,
                prompt=prompt_ref,
                prompt_kind="mesh",
                parts=manifests,
            )
            mesh_ref, manifest_ref = put_many(
                rt.blobs, [(glb, "model/gltf-binary"), (_manifest_bytes(m), "application/json")]
            )
            return mesh_ref, manifest_ref

        repo.record_blobs(s, [*part_refs, prompt_ref])
        version = repo.commit_version(
            s,
            asset_id=asset_id,
            job_id=None,
            write_blobs=write_blobs,
            stats=stats,
            message=message[:MAX_MESSAGE_CHARS],
            expected_head=None,
        )
        return version_info(s, version, None)


# -- diff ---------------------------------------------------------------------------------


def _label(part: PartManifest) -> str:
    """How a part is named in a diff: its id, or its mesh blob key for older manifests."""
    return part.part_id or part.mesh.key


def diff_manifests(a: VersionManifest, b: VersionManifest) -> VersionDiff:
    """Parts of ``b`` against ``a``, by part id.

    A part of b matches the part of a with the same id; a part without an id (older
    manifests) matches an unmatched part of a with the same mesh blob. A match with the
    same mesh blob is kept (and moved when its transform differs beyond
    ``MOVED_TOLERANCE``); a match whose mesh changed is listed as removed and added.
    Lists follow the parts' order in their version.
    """
    a_by_id = {p.part_id: j for j, p in enumerate(a.parts) if p.part_id}
    match: dict[int, int] = {}  # index in b.parts -> index in a.parts
    taken: set[int] = set()
    for k, p in enumerate(b.parts):
        j = a_by_id.get(p.part_id) if p.part_id else None
        if j is not None and j not in taken:
            match[k] = j
            taken.add(j)
    for k, p in enumerate(b.parts):
        if k in match:
            continue
        for j, q in enumerate(a.parts):
            if j not in taken and (not p.part_id or not q.part_id) and q.mesh.key == p.mesh.key:
                match[k] = j
                taken.add(j)
                break

    added: list[str] = []
    kept: list[str] = []
    moved: list[str] = []
    still: set[int] = set()  # parts of a that are kept in b
    for k, p in enumerate(b.parts):
        j = match.get(k)
        if j is None or a.parts[j].mesh.key != p.mesh.key:
            added.append(_label(p))
            continue
        still.add(j)
        kept.append(_label(p))
        ta = np.asarray(a.parts[j].transform, np.float64)
        tb = np.asarray(p.transform, np.float64)
        if ta.shape != tb.shape or np.max(np.abs(ta - tb)) > MOVED_TOLERANCE:
            moved.append(_label(p))
    removed = [_label(q) for j, q in enumerate(a.parts) if j not in still]
    return VersionDiff(
        asset_id=b.asset_id,
        a=a.version,
        b=b.version,
        added=added,
        removed=removed,
        kept=kept,
        moved=moved,
    )


def diff(rt: Runtime, asset_id: uuid.UUID, a: int, b: int) -> VersionDiff:
    """Version ``b`` of the asset against version ``a`` (:func:`diff_manifests`)."""
    return diff_manifests(manifest(rt, asset_id, a), manifest(rt, asset_id, b))


# -- revert -------------------------------------------------------------------------------


def revert(
    rt: Runtime, asset_id: uuid.UUID, number: int, message: str | None = None
) -> VersionInfo:
    """A new version equal to version ``number`` by reference, on top of the current head.

    The same GLB blob, the same parts (mesh blobs, transforms, ids); a new manifest with
    the new number, the head as parent, ``base_version = number`` and no job. The message
    is ``"revert to N"`` unless given.
    """
    if message is not None:
        message = checked_field(Message, message, "the message")
    with rt.db.session() as s:
        target = repo.get_version(s, asset_id, number)
        glb = repo.blob_ref(s, target.mesh_key)
        source = VersionManifest.model_validate_json(rt.blobs.get(target.manifest_key))
        stats = {**(target.stats or {}), "reverted_from": number}

        def write_blobs(new_number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
            m = source.model_copy(
                update={
                    "version": new_number,
                    "parent_version": parent,
                    "job_id": None,
                    "base_version": number,
                    "edit": None,
                }
            )
            (manifest_ref,) = put_many(rt.blobs, [(_manifest_bytes(m), "application/json")])
            return glb, manifest_ref

        version = repo.commit_version(
            s,
            asset_id=asset_id,
            job_id=None,
            write_blobs=write_blobs,
            stats=stats,
            message=message if message is not None else f"revert to {number}",
        )
        parent = s.get(AssetVersion, version.parent_id) if version.parent_id else None
        return version_info(s, version, parent.number if parent else None)
