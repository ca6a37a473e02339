"""Incremental editing: the pure steps (align, explain, specks) and edit jobs (embedded)."""

from __future__ import annotations

import uuid
from collections.abc import Callable

import numpy as np
import pytest

from schemas import Conflict, EditRequest, GenerateRequest, JobState, PartOps, VersionManifest
from schemas.errors import InvalidRequest, NotFound
from storage.models import AssetVersion, Job
from worker import service
from worker.client import Client
from worker.config import Settings
from worker.pipeline.cameras import VIEWS
from worker.pipeline.edit import (
    align_base,
    base_hull,
    drop_specks,
    explained,
    residual_of,
    sample_parts,
    silhouette_views,
)
from worker.pipeline.lift import ImageView, LiftResult, VisualHullConfig
from worker.pipeline.lift.visual_hull import VisualHullLifter
from worker.pipeline.retrieve import apply_transform
from worker.pipeline.samples import chair, chair_boxes, sample_surface, write_ply
from worker.pipeline.types import MeshData, PointCloud


def _box_mesh(lo: tuple[float, ...], hi: tuple[float, ...]) -> MeshData:
    import trimesh

    lo_a, hi_a = np.asarray(lo), np.asarray(hi)
    m = trimesh.creation.box(extents=hi_a - lo_a)
    m.apply_translation((lo_a + hi_a) / 2)
    return MeshData(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))


# -- pure steps ---------------------------------------------------------------------------


def test_identity_wins_when_the_guidance_is_in_the_base_frame() -> None:
    """The base is the seat of a chair whose guidance is the whole chair: the box start
    would stretch the seat over the chair; the identity must be kept."""
    seat = _box_mesh((-0.3, 0.0, -0.3), (0.3, 0.05, 0.3))
    back = _box_mesh((-0.3, 0.05, 0.25), (0.3, 0.6, 0.3))
    guidance = sample_parts([seat, back], 6000, seed=1)
    base = sample_parts([seat], 2000, seed=2)
    a = align_base(base, guidance)
    assert a.start == "identity"
    np.testing.assert_allclose(a.transform, np.eye(4), atol=0.02)


def test_the_box_start_recovers_a_rescaled_frame() -> None:
    """Guidance in another frame (scaled 2×, shifted), base the whole object: box wins."""
    parts = [
        _box_mesh((-0.3, 0.0, -0.3), (0.3, 0.05, 0.3)),
        _box_mesh((-0.3, 0.05, 0.25), (0.3, 0.6, 0.3)),
    ]
    base = sample_parts(parts, 3000, seed=3)
    moved = [MeshData(2.0 * p.vertices + [1.0, -0.5, 0.2], p.faces) for p in parts]
    guidance = sample_parts(moved, 6000, seed=4)
    a = align_base(base, guidance)
    assert a.start == "box"
    probe = np.array([[0.1, 0.2, 0.3], [-0.2, 0.0, 0.1]])
    np.testing.assert_allclose(
        apply_transform(probe, a.transform), 2.0 * probe + [1.0, -0.5, 0.2], atol=0.02
    )


def test_explained_mask_uses_the_threshold_of_the_box_diagonal() -> None:
    guidance = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.5, 0.5, 0]])
    base = np.array([[0.0, 0, 0.01], [1.0, 0, 0.05]])
    diag = np.sqrt(2)
    mask = explained(guidance, base, threshold=0.02 / diag)  # 0.02 in absolute units
    assert mask.tolist() == [True, False, False, False]
    assert explained(guidance, base, threshold=0.06 / diag).tolist() == [True, True, False, False]


def test_specks_are_dropped_and_regions_kept() -> None:
    rng = np.random.default_rng(0)
    region = rng.uniform(0, 0.2, (400, 3))
    speck = rng.uniform(0, 0.01, (10, 3)) + 0.8
    background = rng.uniform(0, 1, (2000, 3))
    pts = np.concatenate([region, speck, background])
    keep = np.zeros(len(pts), bool)
    keep[: len(region) + len(speck)] = True
    out = drop_specks(pts, keep, min_points=48)
    assert out[: len(region)].all()
    assert not out[len(region) : len(region) + len(speck)].any()
    assert not out[len(region) + len(speck) :].any()


def test_residual_is_what_the_base_does_not_explain() -> None:
    boxes = list(chair_boxes(0).values())
    meshes = [_box_mesh(lo, hi) for lo, hi in boxes]
    guidance = sample_parts(meshes, 8000, seed=5)
    base = meshes[: len(meshes) // 2]
    r = residual_of(base, guidance, threshold=0.02, min_points=32, seed=0)
    missing = sample_parts(meshes[len(meshes) // 2 :], 4000, seed=6).points
    from scipy.spatial import cKDTree

    d, _ = cKDTree(missing).query(guidance.points[r.residual])
    assert np.median(d) < 0.02  # the residual lies on the missing parts
    assert 0.2 < r.residual_share < 0.8


def _apron_table() -> list[MeshData]:
    """A table (Y up) whose top rests on four aprons between its legs, normalized as the
    renders are (box centre at 0, longest side 1): the space under the top is enclosed,
    so no silhouette carves it. Its parts: top, four legs, four aprons."""
    w, d, h, t, leg, apron = 1.0, 0.6, 0.7, 0.04, 0.06, 0.15
    boxes = [((0.0, h, 0.0), (w, h + t, d))]
    boxes += [((x, 0.0, z), (x + leg, h, z + leg)) for x in (0.0, w - leg) for z in (0.0, d - leg)]
    for z0, z1 in ((0.0, 0.02), (d - 0.02, d)):  # along x, at the front and the back
        boxes.append(((leg, h - apron, z0), (w - leg, h, z1)))
    for x0, x1 in ((0.0, 0.02), (w - 0.02, w)):  # along z, at the sides
        boxes.append(((x0, h - apron, leg), (x1, h, d - leg)))
    centre = np.array([w / 2, (h + t) / 2, d / 2])
    return [
        _box_mesh(tuple((np.asarray(lo) - centre) / w), tuple((np.asarray(hi) - centre) / w))
        for lo, hi in boxes
    ]


FRONT_TOP_LEFT = [VIEWS["front"], VIEWS["top"], VIEWS["left"]]


def _lifted(meshes: list[MeshData], resolution: int = 64) -> PointCloud:
    """What image guidance of ``meshes`` (front, top and left, with their cameras) lifts
    to with visual_hull: its surface sampled, with normals."""
    views = silhouette_views(meshes, FRONT_TOP_LEFT)
    surface = _lift(resolution)(views).world_surface()
    return sample_parts([surface], 8192, seed=3)


def _lift(resolution: int = 64) -> Callable[[list[ImageView]], LiftResult]:
    lifter = VisualHullLifter(VisualHullConfig(resolution=resolution))
    return lambda views: lifter.lift_images(views, 0)


def _scaled(meshes: list[MeshData], scale: float, shift: float = 0.0) -> list[MeshData]:
    return [MeshData(m.vertices * scale + shift, m.faces) for m in meshes]


def test_the_base_hull_explains_what_no_silhouette_carves() -> None:
    """Image guidance of an unchanged apron table: its visual hull fills the enclosed
    space under the top, which the base's surface does not explain (a fifth of the points
    were residual, and became parts); the base's own hull from the same directions does.
    A vase added on top is still residual, and only it."""
    table = _apron_table()
    guidance = _lifted(table)
    before = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0)
    assert before.residual_share > 0.1
    hull = base_hull(table, FRONT_TOP_LEFT, _lift())
    assert hull is not None and len(hull) == 16384
    after = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0, hull=hull)
    assert after.hull_used and after.residual_share < 0.01
    top = 0.37  # the table top's upper face, normalized
    vase = _box_mesh((-0.05, top, -0.05), (0.05, top + 0.2, 0.05))  # on its middle
    guidance = _lifted([*table, vase])
    added = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0, hull=hull)
    alone = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0)
    on_vase = guidance.points[:, 1] > top + 0.03  # clear of the top
    found = np.count_nonzero(added.residual & on_vase)
    assert found > 100 and found >= 0.9 * np.count_nonzero(alone.residual & on_vase)
    assert np.all(guidance.points[added.residual, 1] > top - 0.02)  # nothing under the top
    assert np.count_nonzero(alone.residual & ~on_vase) > 500  # which the hull explains


def test_a_base_hull_of_nothing_is_none() -> None:
    assert base_hull([], FRONT_TOP_LEFT, _lift()) is None
    assert base_hull(_apron_table(), [], _lift()) is None
    flat = [MeshData(m.vertices * [1.0, 0.0, 1.0], m.faces) for m in _apron_table()]
    assert base_hull(flat, [VIEWS["front"]], _lift()) is None  # a line seen edge-on


@pytest.mark.parametrize(("scale", "shift"), [(100.0, 0.0), (1e3, 1e6), (1e-3, 0.0)])
def test_the_hull_of_a_large_or_distant_base_explains_as_well(scale: float, shift: float) -> None:
    """The carve kept only cells in front of each camera's eye, orthographic ones too,
    whose eye is 2 units from the centre: a hull more than 4 units across lost its near
    sides, and one 100 across explained nothing (guidance lifted with explicit cameras
    of a large object was cut the same way)."""
    table = _scaled(_apron_table(), scale, shift)
    guidance = _lifted(table)
    np.testing.assert_allclose(
        np.ptp(guidance.points, axis=0), [scale, 0.74 * scale, 0.6 * scale], rtol=0.06
    )
    r = residual_of(
        table,
        guidance,
        threshold=0.02,
        min_points=48,
        seed=0,
        hull=base_hull(table, FRONT_TOP_LEFT, _lift()),
    )
    assert r.hull_used and r.residual_share < 0.01


def test_a_coarse_hull_is_aligned_with_the_guidance_not_by_the_surface() -> None:
    """At resolution 16 the lift is very fat: ICP slid the base's surface 12% of its size
    into the fat, the hull went with it, and a third of an unchanged object was residual.
    The hull is aligned with the guidance (like with like) instead."""
    table = _apron_table()
    guidance = _lifted(table, resolution=16)
    hull = base_hull(table, FRONT_TOP_LEFT, _lift(16))
    r = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0, hull=hull)
    assert r.hull_used and r.residual_share < 0.01
    np.testing.assert_allclose(r.alignment.transform, np.eye(4), atol=0.01)


def test_a_hull_that_does_not_fit_the_guidance_is_not_used() -> None:
    """A hull that does not fit the guidance however it is aligned (the table's, against
    views of a chair) would explain what it happens to cover; it is left out, as if there
    were none."""
    table = _apron_table()
    boxes = list(chair_boxes(0).values())
    chair_parts = [_box_mesh(lo, hi) for lo, hi in boxes]
    guidance = _lifted(chair_parts)
    hull = base_hull(table, FRONT_TOP_LEFT, _lift())
    with_off = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0, hull=hull)
    alone = residual_of(table, guidance, threshold=0.02, min_points=48, seed=0)
    assert not with_off.hull_used
    np.testing.assert_array_equal(with_off.residual, alone.residual)


# -- edit jobs ----------------------------------------------------------------------------


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _cloud_prompt(client: Client, cloud: PointCloud, name: str = "p.ply"):  # type: ignore[no-untyped-def]
    return client.upload_prompt(write_ply(cloud), filename=name)


def _half_chair(client: Client) -> tuple[object, PointCloud, PointCloud]:
    """Version 1 from half a chair's boxes: (status, the full cloud, the removed half)."""
    boxes = list(chair_boxes(0).values())
    meshes = [_box_mesh(lo, hi) for lo, hi in boxes]
    full = sample_parts(meshes, 8192, seed=0)
    half = sample_parts(meshes[: len(meshes) // 2], 4096, seed=1)
    st = client.wait(client.submit(GenerateRequest(prompt=_cloud_prompt(client, half))), 120)
    assert st.state is JobState.succeeded, st.error
    return st, full, half


def _part_bytes(client: Client, asset: object, version: int) -> dict[str, bytes]:
    m = client.manifest(asset, version)  # type: ignore[arg-type]
    return {p.part_id: client.rt.blobs.get(p.mesh) for p in m.parts}


def test_a_point_cloud_edit_keeps_the_base_and_generates_only_the_residual(
    client: Client,
) -> None:
    st, full, _ = _half_chair(client)
    assert st.result is not None  # type: ignore[attr-defined]
    aid = st.result.asset_id  # type: ignore[attr-defined]
    before = _part_bytes(client, aid, 1)
    edit = EditRequest(asset_id=aid, guidance=_cloud_prompt(client, full, "full.ply"))
    est = client.wait(client.submit(edit), 120)
    assert est.state is JobState.succeeded, est.error
    assert est.result is not None and (est.result.version, est.result.parent_version) == (2, 1)
    after = _part_bytes(client, aid, 2)
    assert set(before) <= set(after)  # every base part kept ...
    assert all(after[k] == v for k, v in before.items())  # ... byte for byte
    m2 = client.manifest(aid, 2)
    assert m2.base_version == 1 and m2.edit is not None
    assert m2.edit["alignment_start"] == "identity"
    assert 0 < m2.edit["residual_points"] < m2.edit["guidance_points"]
    assert m2.edit["new_parts"] == len(after) - len(before) > 0
    # the new version covers the whole chair
    from worker.pipeline.metrics import f_score
    from worker.pipeline.sampling import sample_mesh

    glb = client.export(aid, client.settings.home / "v2.obj", version=2)
    import trimesh

    mesh = trimesh.load(glb, force="mesh")
    pts = sample_mesh(
        MeshData(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
        8000,
        np.random.default_rng(0),
    )[0]
    assert f_score(pts, full.points, 0.03) > 0.8


def _edit_with_the_chair_elsewhere(
    client: Client, drop: str | None
) -> tuple[uuid.UUID, VersionManifest, VersionManifest]:
    """Version 1 from the chair's boxes (without ``drop``), then an edit guided by the whole
    chair at half size and moved, as named views lift it: (asset, manifest 1, manifest 2)."""
    meshes = {name: _box_mesh(lo, hi) for name, (lo, hi) in chair_boxes(0).items()}
    full = sample_parts(list(meshes.values()), 8192, seed=0)
    base = (
        full
        if drop is None
        else sample_parts([m for name, m in meshes.items() if name != drop], 8192, seed=1)
    )
    st = client.wait(client.submit(GenerateRequest(prompt=_cloud_prompt(client, base))), 120)
    assert st.state is JobState.succeeded and st.result is not None, st.error
    aid = st.result.asset_id
    other = PointCloud(0.5 * full.points + np.array([0.3, -0.2, 0.1]), full.normals)
    edit = EditRequest(asset_id=aid, guidance=_cloud_prompt(client, other, "other.ply"))
    est = client.wait(client.submit(edit), 120)
    assert est.state is JobState.succeeded, est.error
    m1, m2 = client.manifest(aid, 1), client.manifest(aid, 2)
    assert m2.edit is not None and m2.edit["alignment_start"] == "box"
    return aid, m1, m2


def test_an_image_edit_of_an_unchanged_object_adds_next_to_nothing(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Views of the very object version 1 was made from: the base's surface left the
    enclosed space under the top unexplained, and the edit added parts there (7 here; 16
    to 24 on real tables, chairs and a teapot); the base's hull explains that space."""
    from worker import edits
    from worker.pipeline.render import to_png

    table = _apron_table()
    first = client.wait(
        client.submit(GenerateRequest(prompt=_cloud_prompt(client, sample_parts(table, 8192, 0)))),
        120,
    )
    assert first.state is JobState.succeeded and first.result is not None, first.error
    asset, parts = first.result.asset_id, first.result.parts
    views = [
        client.upload_image(
            to_png(v.rgba),
            camera={
                "azimuth": v.camera.azimuth,
                "elevation": v.camera.elevation,
                "ortho_scale": v.camera.ortho_scale,
            },
            filename=f"view{n}.png",
        )
        for n, v in enumerate(silhouette_views(table, FRONT_TOP_LEFT))
    ]
    added = {}
    for hull in ("with", "without"):
        if hull == "without":  # as before: the base's surface alone
            monkeypatch.setattr(edits, "_base_hull", lambda *_: None)
        request = EditRequest(
            asset_id=asset, base_version=1, branch=True, guidance=client.image_prompt(views)
        )
        st = client.wait(client.submit(request), 120)
        assert st.state is JobState.succeeded and st.result is not None, st.error
        added[hull] = st.result.parts - parts
        edit = client.manifest(asset, st.result.version).edit or {}
        assert edit.get("base_hull_points") == (16384 if hull == "with" else None)
        assert edit.get("base_hull_used") is (True if hull == "with" else None)
    assert added["with"] <= 1 and added["without"] >= 4


def test_guidance_in_another_frame_leaves_the_version_in_the_assets_frame(
    client: Client,
) -> None:
    """Named image views are lifted into a unit frame of their own: the guidance is the
    asset at another size and place. The base is aligned to it to find the residual, but
    the new version stays where the asset is: kept parts keep their transforms, new parts
    come back by the inverse alignment (such an edit shrank the whole asset before)."""
    import trimesh

    aid, m1, m2 = _edit_with_the_chair_elsewhere(client, drop=None)
    assert m2.edit is not None and np.asarray(m2.edit["alignment"])[0, 0] == pytest.approx(
        0.5, abs=0.05
    )
    before = {p.part_id: p.transform for p in m1.parts}
    assert set(before) <= {p.part_id for p in m2.parts}
    assert all(p.transform == before[p.part_id] for p in m2.parts if p.part_id in before)
    bounds = [
        trimesh.load(client.export(aid, client.settings.home / f"v{v}.glb", version=v)).bounds
        for v in (1, 2)
    ]
    np.testing.assert_allclose(bounds[1], bounds[0], atol=0.02)  # not half the size


def test_the_residual_of_guidance_in_another_frame_lands_in_the_assets_frame(
    client: Client,
) -> None:
    """The base lacks a leg; the guidance is the whole chair at half size, elsewhere. The
    new parts are generated from the residual brought back by the inverse alignment: where
    the leg is in the asset's frame, not where it is in the guidance's."""
    import trimesh

    aid, m1, m2 = _edit_with_the_chair_elsewhere(client, drop="leg1")
    boxes = chair_boxes(0)
    old = {p.part_id for p in m1.parts}
    new = {f"part_{p.index:03d}" for p in m2.parts if p.part_id not in old}
    assert new
    scene = trimesh.load(client.export(aid, client.settings.home / "v2.glb", version=2))
    lo, hi = (np.asarray(v, dtype=np.float64) for v in boxes["leg1"])
    for node in new:
        transform, geometry = scene.graph[node]
        placed = trimesh.transform_points(scene.geometry[geometry].vertices, transform)
        centre = placed.mean(axis=0)
        assert np.all(centre > lo - 0.05) and np.all(centre < hi + 0.05), (node, centre, lo, hi)


def test_part_operations_remove_regenerate_add(client: Client) -> None:
    st, _, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    m1 = client.manifest(aid, 1)
    assert len(m1.parts) >= 2
    drop, redo = m1.parts[0].part_id, str(m1.parts[1].index)
    ops = PartOps(remove=[drop], regenerate=[redo], generator="hull", seed=7)
    est = client.wait(client.submit(EditRequest(asset_id=aid, guidance=ops)), 120)
    assert est.state is JobState.succeeded, est.error
    m2 = client.manifest(aid, 2)
    ids = [p.part_id for p in m2.parts]
    assert drop not in ids and m1.parts[1].part_id not in ids
    kept = {p.part_id for p in m1.parts[2:]}
    assert kept <= set(ids)
    new = [p for p in m2.parts if p.part_id not in kept]
    assert len(new) == 1 and new[0].generator == "hull" and new[0].seed == 7
    # add a region given as points; only it is generated
    extra = sample_surface(chair(3), 2000, seed=9)
    shifted = PointCloud(extra.points + np.array([3.0, 0.0, 0.0]), extra.normals)
    add = PartOps(add=_cloud_prompt(client, shifted, "extra.ply"))
    est3 = client.wait(client.submit(EditRequest(asset_id=aid, guidance=add)), 120)
    assert est3.state is JobState.succeeded, est3.error
    m3 = client.manifest(aid, 3)
    assert {p.part_id for p in m2.parts} <= {p.part_id for p in m3.parts}
    added = [p for p in m3.parts if p.part_id not in {q.part_id for q in m2.parts}]
    assert added and all(np.asarray(p.transform)[0, 3] > 2.0 for p in added)
    # remove-only: nothing generated
    only = PartOps(remove=[added[0].part_id])
    est4 = client.wait(client.submit(EditRequest(asset_id=aid, guidance=only)), 60)
    assert est4.state is JobState.succeeded, est4.error
    assert est4.result is not None and est4.result.parts == len(m3.parts) - 1
    assert "generate" not in est4.result.stage_seconds


def test_stale_base_conflicts_unless_it_branches_and_failures_leave_no_version(
    client: Client,
) -> None:
    st, full, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    first = client.manifest(aid, 1).parts[0].part_id
    ok = client.wait(client.submit(EditRequest(asset_id=aid, guidance=PartOps(remove=[first]))), 60)
    assert ok.state is JobState.succeeded and ok.result is not None and ok.result.version == 2
    stale = EditRequest(asset_id=aid, base_version=1, guidance=PartOps(remove=[first]))
    # refused at submit (a web backend answers 409), no job made
    with client.rt.db.session() as s:
        jobs = s.query(Job).count()
    with pytest.raises(Conflict, match=r"base version 1 is no longer the head.*head is version 2"):
        client.submit(stale)
    with client.rt.db.session() as s:
        assert s.query(Job).count() == jobs
    # the head moving between submit and plan: the job fails with the conflict
    with client.rt.db.session() as s:
        v1 = s.query(AssetVersion).filter_by(asset_id=aid, number=1).one().id
    raced, _ = client._insert_job(stale, v1)
    with pytest.raises(Conflict, match="base version 1 is no longer the head"):
        service.plan(client.rt, raced)
    branched = client.wait(client.submit(stale.model_copy(update={"branch": True})), 60)
    assert branched.state is JobState.succeeded, branched.error
    assert branched.result is not None
    assert (branched.result.version, branched.result.parent_version) == (3, 1)
    assert client.asset(aid).head == 2  # a branch does not move the head
    assert [(v.number, v.parent) for v in client.history(aid)] == [(1, None), (2, 1), (3, 1)]
    # an edit that fails in the worker (its guidance blob vanished) leaves head and versions
    head, versions = client.asset(aid).head, len(client.history(aid))
    guidance = _cloud_prompt(client, full, "full.ply")
    client.rt.blobs.delete(guidance.blob.key)
    failed = client.wait(
        client.submit(EditRequest(asset_id=aid, guidance=guidance), validate=False), 60
    )
    assert failed.state is JobState.failed and failed.error is not None
    assert guidance.blob.key in failed.error.message
    assert client.asset(aid).head == head and len(client.history(aid)) == versions
    with client.rt.db.session() as s:
        assert s.query(AssetVersion).filter_by(job_id=failed.job_id).count() == 0


def test_bad_edits_are_refused_at_submit(client: Client) -> None:
    st, _, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    with pytest.raises(InvalidRequest, match="part 'nope' is not in version 1; its parts are"):
        client.submit(EditRequest(asset_id=aid, guidance=PartOps(remove=["nope"])))
    with pytest.raises(NotFound, match="has no version 9"):
        client.submit(EditRequest(asset_id=aid, base_version=9, guidance=PartOps(remove=["0"])))
    import uuid

    with pytest.raises(NotFound, match="does not exist"):
        client.submit(EditRequest(asset_id=uuid.uuid4(), guidance=PartOps(remove=["0"])))
    every = [str(p.index) for p in client.manifest(aid, 1).parts]
    with pytest.raises(InvalidRequest, match="removes every part"):
        client.submit(EditRequest(asset_id=aid, guidance=PartOps(remove=every)))
    with pytest.raises(ValueError, match="at least one of remove, regenerate, add"):
        PartOps()
    assert Conflict  # the conflict error is part of the wire contract


def test_a_retried_edit_returns_its_job_even_after_it_changed_the_head(client: Client) -> None:
    """The web backend's retry after a timeout: the same edit and key, sent again once the
    edit has made its version (so "head" is the edit's own result, without the removed
    part), is the same job, not a 400 for a part that is no longer there."""
    st, _, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    edit = EditRequest(asset_id=aid, guidance=PartOps(remove=["0"]), idempotency_key="edit-1")
    job = client.submit(edit)
    assert client.wait(job, 60).state is JobState.succeeded
    assert client.submit(edit) == job
    assert client.asset(aid).head == 2  # not run again
    other = edit.model_copy(update={"guidance": PartOps(remove=["1"])})
    with pytest.raises(InvalidRequest, match="idempotency key 'edit-1' was used for a different"):
        client.submit(other)


def test_parts_named_twice_count_once_and_a_part_both_removed_and_regenerated_is_refused(
    client: Client,
) -> None:
    st, _, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    m1 = client.manifest(aid, 1)
    p = m1.parts[1]
    with pytest.raises(InvalidRequest, match=f"part {p.index} .* both removed and regenerated"):
        both = PartOps(remove=[str(p.index)], regenerate=[p.part_id])
        client.submit(EditRequest(asset_id=aid, guidance=both))
    twice = PartOps(regenerate=[str(p.index), p.part_id, str(p.index)], generator="hull")
    est = client.wait(client.submit(EditRequest(asset_id=aid, guidance=twice)), 120)
    assert est.state is JobState.succeeded, est.error
    m2 = client.manifest(aid, 2)
    assert len(m2.parts) == len(m1.parts)  # one part made again, not three copies
    assert m2.edit is not None and m2.edit["regenerated"] == [p.part_id]


def test_a_head_edit_naming_a_part_the_head_just_lost_is_a_conflict(client: Client) -> None:
    """The backend read the head (version 1), another edit removed the part (version 2),
    then the backend's edit of "head" names it: the head moved (409), not a bad request
    (400); a part id no version had is still a bad request."""
    st, _, _ = _half_chair(client)
    aid = st.result.asset_id  # type: ignore[attr-defined]
    part = client.manifest(aid, 1).parts[0].part_id
    first = client.wait(client.submit(EditRequest(asset_id=aid, guidance=PartOps(remove=[part]))))
    assert first.state is JobState.succeeded
    late = EditRequest(asset_id=aid, guidance=PartOps(regenerate=[part]))
    with pytest.raises(Conflict, match=f"part {part} is in version 1 but not in the head, vers"):
        client.submit(late)
    with pytest.raises(InvalidRequest, match="part 'no-such-part' is not in version 2"):
        client.submit(EditRequest(asset_id=aid, guidance=PartOps(remove=["no-such-part"])))
