"""A point-cloud prompt becomes a versioned mesh, embedded (SQLite + local blobs)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from schemas import GenerateRequest, InvalidPrompt, JobState, UnknownPlugin
from schemas.errors import InvalidRequest, NotFound
from storage import repo
from storage.models import AssetVersion
from worker.client import Client
from worker.config import Settings


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


def _run(client: Client, prompt_path: Path, **kw: object):  # type: ignore[no-untyped-def]
    prompt = client.upload_prompt(prompt_path)
    job = client.submit(GenerateRequest(prompt=prompt, **kw))  # type: ignore[arg-type]
    return client.wait(job, timeout=120)


def test_chair_becomes_version_1_then_2_with_parent(
    client: Client, chair_ply: Path, tmp_path: Path
) -> None:
    st = _run(client, chair_ply, asset_name="chair")
    assert st.state is JobState.succeeded, st.error
    r1 = st.result
    assert r1 is not None and r1.version == 1 and r1.parent_version is None
    assert r1.parts > 1
    assert r1.faces <= 800 * r1.parts
    assert set(r1.stage_seconds) >= {"load", "segment", "generate", "retrieve", "assemble"}
    assert st.attempts == 1
    assert set(st.task_seconds) == {"plan", "generate", "finalize"}

    glb = client.rt.blobs.get(r1.mesh)
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert len(scene.graph.nodes_geometry) == r1.parts

    manifest = client.manifest(r1.asset_id, 1)
    assert [p.index for p in manifest.parts] == sorted(p.index for p in manifest.parts)
    assert len(manifest.parts) == r1.parts
    for part in manifest.parts:
        assert np.asarray(part.transform).shape == (4, 4)
        assert client.rt.blobs.exists(part.mesh.key)

    st2 = _run(client, chair_ply, asset_id=r1.asset_id)
    assert st2.state is JobState.succeeded, st2.error
    assert st2.result is not None
    assert (st2.result.version, st2.result.parent_version) == (2, 1)
    history = client.history(r1.asset_id)
    assert [(v.number, v.parent) for v in history] == [(1, None), (2, 1)]
    # same prompt, same seed: the same bytes, so the same content-addressed mesh
    assert st2.result.mesh == r1.mesh

    out = client.export(r1.asset_id, tmp_path / "v1.obj", version=1)
    assert trimesh.load(out, force="mesh").faces.shape[0] == r1.faces
    # one OBJ object per part, in part order, placed as the GLB places them
    objects = [line.split()[1] for line in out.read_text().splitlines() if line[:2] == "o "]
    assert objects == [f"part_{i:03d}" for i in range(r1.parts)]
    glb = trimesh.load(client.export(r1.asset_id, tmp_path / "v1.glb", version=1))
    np.testing.assert_allclose(trimesh.load(out, force="mesh").bounds, glb.bounds, atol=1e-5)


def test_a_mesh_prompt_is_sampled(client: Client, chair_obj: Path) -> None:
    st = _run(client, chair_obj)
    assert st.state is JobState.succeeded, st.error
    assert st.result is not None and st.result.parts > 1


def test_same_idempotency_key_same_job(client: Client, chair_ply: Path) -> None:
    prompt = client.upload_prompt(chair_ply)
    req = GenerateRequest(prompt=prompt, idempotency_key="abc", segmenter="whole")
    a = client.submit(req)
    b = client.submit(req)
    assert a == b
    client.wait(a, timeout=60)
    with pytest.raises(InvalidRequest, match="idempotency key 'abc'"):
        client.submit(req.model_copy(update={"seed": 7}))


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("segmenter", "nope", r"unknown segmenter 'nope'; known: .*convex.*whole"),
        ("generator", "meshanything9", r"unknown generator 'meshanything9'; known: .*hull"),
    ],
)
def test_unknown_plugin_refused_at_submit(
    client: Client, chair_ply: Path, field: str, value: str, match: str
) -> None:
    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(UnknownPlugin, match=match):
        client.submit(GenerateRequest(prompt=prompt, **{field: value}))  # type: ignore[arg-type]
    with client.rt.db.session() as s:
        assert s.query(repo.Job).count() == 0


def test_bad_plugin_config_refused_at_submit(client: Client, chair_ply: Path) -> None:
    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(InvalidRequest, match="face_budget"):
        client.submit(GenerateRequest(prompt=prompt, generator_config={"face_budget": -1}))


def test_unknown_asset_refused(client: Client, chair_ply: Path) -> None:
    import uuid

    prompt = client.upload_prompt(chair_ply)
    with pytest.raises(NotFound, match="does not exist"):
        client.submit(GenerateRequest(prompt=prompt, asset_id=uuid.uuid4()))


BAD_FILES = [
    ("empty.ply", b"", "empty"),
    (
        "trunc.ply",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 100,
        "truncated",
    ),
    ("few.xyz", b"\n".join(b"%d 0 %d" % (i, i * i) for i in range(10)), "10 points"),
    ("nan.xyz", b"\n".join([b"nan 0 0"] + [b"%d %d 1" % (i, i % 7) for i in range(100)]), "NaN"),
    ("inf.xyz", b"\n".join([b"inf 0 0"] + [b"%d %d 1" % (i, i % 7) for i in range(100)]), "inf"),
    ("junk.glb", np.random.default_rng(0).bytes(4096), "glb"),
    ("junk.obj", np.random.default_rng(1).bytes(4096), "obj"),
    ("cloud.vtk", b"# vtk DataFile", "vtk"),
]


@pytest.mark.parametrize(("name", "data", "match"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_prompt_refused_with_its_problem(
    client: Client, tmp_path: Path, name: str, data: bytes, match: str
) -> None:
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InvalidPrompt, match=f"(?i){match}"):
        client.upload_prompt(path)


def test_directory_and_too_many_points_refused(
    home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_MAX_POINTS", "500")
    client = Client(Settings.from_env())
    with pytest.raises(InvalidPrompt, match="is a directory"):
        client.upload_prompt(tmp_path)
    big = tmp_path / "big.npy"
    np.save(big, np.random.default_rng(0).normal(size=(600, 3)))
    with pytest.raises(InvalidPrompt, match="600"):
        client.upload_prompt(big)


def test_job_failing_inside_the_worker_ends_failed_and_leaves_no_version(
    client: Client, tmp_path: Path
) -> None:
    """A prompt that slips past submit (validate=False, as an old client might) is still
    refused by the worker's own validation: the job fails with the reason, no version."""
    bad = tmp_path / "nan.npy"
    pts = np.random.default_rng(0).normal(size=(300, 3))
    pts[5, 1] = np.nan
    np.save(bad, pts)
    data = bad.read_bytes()
    ref = client.rt.blobs.put(data)
    from schemas import PointCloudPrompt

    req = GenerateRequest(prompt=PointCloudPrompt(blob=ref, format="npy"), asset_name="x")
    job = client.submit(req, validate=False)
    st = client.wait(job, timeout=60)
    assert st.state is JobState.failed
    assert st.error is not None and "NaN" in st.error.message
    assert st.error.stage == "load"
    with client.rt.db.session() as s:
        assert s.query(AssetVersion).count() == 0
        assert client.asset(st.asset_id).head is None  # type: ignore[arg-type]


def test_status_json_round_trips(client: Client, chair_ply: Path) -> None:
    st = _run(client, chair_ply, segmenter="whole")
    again = type(st).model_validate(json.loads(st.model_dump_json()))
    assert again == st
