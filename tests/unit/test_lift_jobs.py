"""Image and text prompts as jobs (embedded): what is recorded, and what is refused at submit."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import trimesh

from schemas import GenerateRequest, InvalidPrompt, JobState
from schemas.errors import InvalidRequest
from storage.models import Job
from tests.unit import badimages
from worker.client import Client
from worker.config import Settings
from worker.pipeline.lift.sparse import SparseStructure
from worker.pipeline.render import render_views, to_png
from worker.pipeline.samples import chair


@pytest.fixture
def client(settings: Settings) -> Client:
    return Client(settings)


@pytest.fixture(scope="module")
def chair_views(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("views")
    out = {}
    for label, (image, _) in render_views(chair(0), ("front", "top", "left"), size=160).items():
        out[label] = folder / f"chair-{label}.png"
        out[label].write_bytes(to_png(image))
    return out


def _jobs(client: Client) -> int:
    with client.rt.db.session() as s:
        return s.query(Job).count()


def test_an_image_job_records_prompt_structure_and_cloud(
    client: Client, chair_views: dict[str, Path]
) -> None:
    views = [client.upload_image(path, view=label) for label, path in chair_views.items()]
    prompt = client.image_prompt(views, sample_points=4096)
    st = client.wait(client.submit(GenerateRequest(prompt=prompt, asset_name="chair")), 120)
    assert st.state is JobState.succeeded, st.error
    assert st.result is not None and st.result.parts > 1
    assert "lift" in st.result.stage_seconds
    manifest = client.manifest(st.result.asset_id, 1)
    assert manifest.prompt_kind == "image" and manifest.lifter == "visual_hull"
    assert [b.key for b in manifest.images] == [v.blob.key for v in views]
    assert manifest.structure is not None and manifest.cloud is not None and manifest.prompt
    structure = SparseStructure.from_npz(client.rt.blobs.get(manifest.structure))
    assert structure.resolution == 64 and len(structure) > 100
    cloud = trimesh.load(io.BytesIO(client.rt.blobs.get(manifest.cloud)), file_type="ply")
    assert len(cloud.vertices) == 4096
    recorded = client.rt.blobs.get(manifest.prompt).decode()
    assert '"kind": "image"' in recorded and views[0].blob.key in recorded
    # the chair's seat and back: the lifted cloud spans the chair's proportions
    ext = np.ptp(np.asarray(cloud.vertices), axis=0)
    gt = np.ptp(chair(0).vertices, axis=0)
    np.testing.assert_allclose(ext / ext.max(), gt / gt.max(), atol=0.08)


def test_a_single_unknown_view_still_makes_a_version(
    client: Client, chair_views: dict[str, Path]
) -> None:
    view = client.upload_image(chair_views["front"])  # no label: unknown
    assert view.view == "unknown"
    req = GenerateRequest(prompt=client.image_prompt([view], sample_points=2048))
    st = client.wait(client.submit(req), 120)
    assert st.state is JobState.succeeded, st.error


def test_bad_images_are_refused_at_submit_and_nothing_is_created(
    client: Client, tmp_path: Path, chair_views: dict[str, Path]
) -> None:
    cases = {
        "truncated.png": (badimages.truncated_png(badimages.disc(128)), "truncated or corrupt"),
        "notes.png": (b"these are my notes, not an image\n", "not a PNG, JPEG or WebP"),
        "huge.png": (badimages.huge_png_header(), "30000x30000"),
        "empty.png": (b"", "is empty"),
    }
    before = _jobs(client)
    for name, (data, message) in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(InvalidPrompt, match=message):
            client.upload_image(path, view="front")
    with pytest.raises(InvalidPrompt, match="is a directory"):
        client.upload_image(tmp_path)
    with pytest.raises(InvalidPrompt, match="unknown view 'sideways'"):
        client.upload_image(chair_views["front"], view="sideways")
    with pytest.raises(InvalidPrompt, match="1 to 8 views, got 0"):
        client.image_prompt([])
    one = client.upload_image(chair_views["front"], view="front")
    with pytest.raises(InvalidPrompt, match="1 to 8 views, got 9"):
        client.image_prompt([one] * 9)
    with pytest.raises(InvalidPrompt, match="must not be empty"):
        client.text_prompt("")
    with pytest.raises(InvalidPrompt, match="at most 1000 characters, got 10000"):
        client.text_prompt("x" * 10_000)
    with pytest.raises(InvalidRequest, match="not text prompts"):
        client.submit(GenerateRequest(prompt=client.text_prompt("a chair"), lifter="visual_hull"))
    assert _jobs(client) == before


def test_an_image_blob_that_was_never_uploaded_is_refused(client: Client) -> None:
    from schemas.blobs import BlobRef
    from schemas.prompts import ImagePrompt, ImageViewRef

    missing = ImageViewRef(blob=BlobRef(key="a" * 64, size=10), view="front")
    with pytest.raises(InvalidPrompt, match="not stored; upload it with upload_image"):
        client.submit(GenerateRequest(prompt=ImagePrompt(views=[missing])))


def test_a_bad_image_that_reaches_the_worker_fails_the_job_cleanly(client: Client) -> None:
    """Bytes stored behind the client's back (another writer) fail at lift, no version."""
    from schemas.prompts import ImagePrompt, ImageViewRef
    from worker.service import put_blob

    ref = put_blob(client.rt, b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, "image/png")
    prompt = ImagePrompt(views=[ImageViewRef(blob=ref, view="front")])
    st = client.wait(client.submit(GenerateRequest(prompt=prompt), validate=False), 60)
    assert st.state is JobState.failed
    assert st.error is not None and st.error.stage == "lift" and "PNG" in st.error.message
    assert st.asset_id is not None
    assert client.history(st.asset_id) == []


def test_a_text_job_records_prompt_structure_and_cloud(client: Client) -> None:
    prompt = client.text_prompt("a tall wooden chair with arms", sample_points=4096)
    st = client.wait(client.submit(GenerateRequest(prompt=prompt)), 120)
    assert st.state is JobState.succeeded, st.error
    assert st.result is not None and st.result.parts > 1
    manifest = client.manifest(st.result.asset_id, 1)
    assert manifest.prompt_kind == "text" and manifest.lifter == "text_library"
    assert manifest.images == []
    assert manifest.structure is not None and manifest.cloud is not None and manifest.prompt
    assert "a tall wooden chair with arms" in client.rt.blobs.get(manifest.prompt).decode()
    structure = SparseStructure.from_npz(client.rt.blobs.get(manifest.structure))
    assert len(structure) > 100
    with client.rt.db.session() as s:
        job = s.get(Job, st.job_id)
        assert job is not None and job.lift is not None
        assert job.lift["meta"]["template"] in ("armchair", "chair")


def test_a_text_no_template_matches_is_refused_at_submit(client: Client) -> None:
    before = _jobs(client)
    with pytest.raises(InvalidPrompt, match="no template of the text library matches"):
        client.submit(GenerateRequest(prompt=client.text_prompt("zzzz qqqq")))
    assert _jobs(client) == before


def test_an_image_over_32_mib_is_refused_whatever_the_prompt_limit(
    client: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The image limit is 32 MiB as the README says; MESHRAG_MAX_PROMPT_MB (512 by
    default) only lowers it. It used to replace it, so a 33 MiB image was taken."""
    from worker.config import Settings

    big = b"\x89PNG\r\n\x1a\n" + bytes(33 * 1024 * 1024)
    with pytest.raises(InvalidPrompt, match=r"big.png is 33.0 MiB; the limit is 32 MiB"):
        client.upload_image(big, filename="big.png")
    monkeypatch.setenv("MESHRAG_MAX_PROMPT_MB", "1")
    small = Client(Settings.from_env())
    with pytest.raises(InvalidPrompt, match=r"the limit is 1 MiB"):
        small.upload_image(b"\x89PNG\r\n\x1a\n" + bytes(2 * 1024 * 1024), filename="b.png")
