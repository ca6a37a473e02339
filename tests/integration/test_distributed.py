"""The same job end to end on real Redis, PostgreSQL and one celery worker per queue."""

from __future__ import annotations

import io
import re
import threading
import uuid
from pathlib import Path

import pytest
import trimesh
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from schemas import Conflict, GenerateRequest, JobState, JobStatus, PointCloudPrompt
from storage import repo
from storage.db import Database
from storage.models import AssetVersion, Base
from worker.client import Client
from worker.config import Settings
from worker.devcluster import Cluster

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def dclient(cluster: Cluster) -> Client:
    return Client(Settings.from_env(cluster.env))


def test_distributed_job_matches_embedded(
    dclient: Client, cluster: Cluster, chair_ply: Path, tmp_path: Path
) -> None:
    prompt = dclient.upload_prompt(chair_ply)
    job = dclient.submit(GenerateRequest(prompt=prompt, asset_name="chair", seed=3))
    first = dclient.status(job)
    assert first.state in (JobState.queued, JobState.running)
    st = dclient.wait(job, timeout=180)
    assert st.state is JobState.succeeded, st.error
    # Celery's own lines carry the job id in their task ids: a job's log can be grepped
    for name, step in (("front", "plan"), ("gpu", "generate0"), ("finalize", "finalize")):
        assert re.search(rf"\[{job}\.{step}\.[0-9a-f]{{12}}\] received", cluster.log(name)), name
    assert st.result is not None and st.result.version == 1 and st.result.parts > 1
    scene = trimesh.load(io.BytesIO(dclient.rt.blobs.get(st.result.mesh)), file_type="glb")
    assert len(scene.graph.nodes_geometry) == st.result.parts

    embedded = Client(Settings.from_env({"MESHRAG_HOME": str(tmp_path / "embedded")}))
    assert embedded.settings.embedded
    eprompt = embedded.upload_prompt(chair_ply)
    est = embedded.wait(embedded.submit(GenerateRequest(prompt=eprompt, seed=3)), timeout=120)
    assert est.state is JobState.succeeded, est.error
    assert est.result is not None
    assert est.result.parts == st.result.parts
    assert est.result.faces == st.result.faces

    st2 = dclient.wait(
        dclient.submit(GenerateRequest(prompt=prompt, asset_id=st.result.asset_id, seed=3)),
        timeout=180,
    )
    assert st2.state is JobState.succeeded, st2.error
    assert st2.result is not None
    assert (st2.result.version, st2.result.parent_version) == (2, 1)
    assert [(v.number, v.parent) for v in dclient.history(st.result.asset_id)] == [
        (1, None),
        (2, 1),
    ]


def test_worker_side_failure_ends_failed_without_a_version(dclient: Client, tmp_path: Path) -> None:
    import numpy as np

    pts = np.random.default_rng(0).normal(size=(300, 3))
    pts[7, 0] = np.inf
    buf = io.BytesIO()
    np.save(buf, pts)
    ref = dclient.rt.blobs.put(buf.getvalue())
    job = dclient.submit(
        GenerateRequest(prompt=PointCloudPrompt(blob=ref, format="npy")), validate=False
    )
    st = dclient.wait(job, timeout=120)
    assert st.state is JobState.failed
    assert st.error is not None and "inf" in st.error.message.lower()
    with dclient.rt.db.session() as s:
        assert s.query(AssetVersion).filter(AssetVersion.job_id == job).count() == 0


def test_postgres_schema_matches_models(pg_url: str) -> None:
    db = Database(pg_url)
    db.migrate()
    with db.engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
    db.dispose()


def test_concurrent_compare_and_swap_on_postgres(pg_url: str) -> None:
    """Ten writers on the same base: one moves the head, nine get a clear conflict."""
    from schemas import BlobRef

    db = Database(pg_url)
    db.migrate()
    with db.session() as s:
        asset_id = repo.create_asset(s, "cas").id

    def write(n: int):  # type: ignore[no-untyped-def]
        def blobs(number: int, parent: int | None) -> tuple[BlobRef, BlobRef]:
            a, b = BlobRef(key=f"{2 * n:064x}", size=1), BlobRef(key=f"{2 * n + 1:064x}", size=1)
            return a, b

        return blobs

    with db.session() as s:
        base = repo.commit_version(
            s, asset_id=asset_id, job_id=None, write_blobs=write(0), stats={}, message=None
        )
    outcomes: list[str] = []
    barrier = threading.Barrier(10)

    def edit(n: int) -> None:
        barrier.wait()
        try:
            with db.session() as s:
                repo.commit_version(
                    s,
                    asset_id=asset_id,
                    job_id=None,
                    write_blobs=write(n),
                    stats={},
                    message=None,
                    expected_head=base.id,
                )
            outcomes.append("ok")
        except Conflict:
            outcomes.append("conflict")

    threads = [threading.Thread(target=edit, args=(n,)) for n in range(1, 11)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcomes) == ["conflict"] * 9 + ["ok"]
    with db.session() as s:
        assert [v.number for v in repo.versions(s, asset_id)] == [1, 2]

    # with branching, ten concurrent writers on the same (stale) base all land beside it
    outcomes.clear()
    barrier = threading.Barrier(10)

    def branch(n: int) -> None:
        barrier.wait()
        with db.session() as s:
            repo.commit_version(
                s,
                asset_id=asset_id,
                job_id=None,
                write_blobs=write(n),
                stats={},
                message=None,
                expected_head=base.id,
                branch_from=base.id,
            )
        outcomes.append("ok")

    threads = [threading.Thread(target=branch, args=(n,)) for n in range(11, 21)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert outcomes == ["ok"] * 10
    with db.session() as s:
        rows = repo.versions(s, asset_id)
        assert [v.number for v in rows] == list(range(1, 13))  # unique and gapless
        assert all(v.parent_id == base.id for v in rows[2:])
        head = repo.get_asset(s, asset_id).head_version_id
        assert head == rows[1].id  # branches do not move the head
    db.dispose()


def test_unknown_job_is_not_found(dclient: Client) -> None:
    from schemas import NotFound

    with pytest.raises(NotFound):
        dclient.status(uuid.uuid4())


def test_header_task_error_runs_the_error_callback(
    dclient: Client, cluster: Cluster, chair_ply: Path
) -> None:
    """The blob store loses a job's segmentation between plan and generate: the generate
    task fails the job with the reason (the chord's error callback then finds it failed)."""
    import time

    from storage.blobs import LocalBlobStore

    cluster.stop("gpu")
    try:
        prompt = dclient.upload_prompt(chair_ply)
        job = dclient.submit(GenerateRequest(prompt=prompt, segmenter="whole"))
        deadline = time.monotonic() + 60
        while dclient.status(job).stage != "generate":
            assert time.monotonic() < deadline, dclient.status(job)
            time.sleep(0.05)
        with dclient.rt.db.session() as s:
            seg_key = repo.get_job(s, job).segmentation_key
        assert seg_key is not None
        store = dclient.rt.blobs
        assert isinstance(store, LocalBlobStore)
        store.path_for(seg_key).unlink()
    finally:
        cluster.start("gpu", "gpu")
        cluster.wait_ready(["gpu"])
    st = dclient.wait(job, timeout=120)
    assert st.state is JobState.failed
    assert st.error is not None and seg_key in st.error.message
    assert "ChordError" not in st.error.message and st.error.stage == "generate"
    with dclient.rt.db.session() as s:
        assert s.query(AssetVersion).filter(AssetVersion.job_id == job).count() == 0


def test_a_generator_that_cannot_be_built_fails_the_job_with_its_own_message(
    dclient: Client, chair_ply: Path
) -> None:
    """No CUDA or no weights here: the plugin's ModelUnavailable is the job's error, as in
    embedded mode, not the chord's "Dependency … raised …"."""
    prompt = dclient.upload_prompt(chair_ply)
    job = dclient.submit(
        GenerateRequest(prompt=prompt, segmenter="whole", generator="meshanything_v2")
    )
    st = dclient.wait(job, timeout=120)
    assert st.state is JobState.failed and st.error is not None
    assert st.error.message.startswith("meshanything_v2"), st.error.message
    assert "ChordError" not in st.error.message and "Dependency" not in st.error.message
    assert st.error.code.value == "generation_failed", st.error


def test_image_and_text_jobs_run_distributed(dclient: Client, tmp_path: Path) -> None:
    """The lift runs on the front worker; the version records prompt, structure and cloud."""
    from worker.pipeline.lift.sparse import SparseStructure
    from worker.pipeline.render import render_views, to_png
    from worker.pipeline.samples import table

    views = []
    for label, (image, _) in render_views(table(0), ("front", "top", "left"), size=128).items():
        path = tmp_path / f"table-{label}.png"
        path.write_bytes(to_png(image))
        views.append(dclient.upload_image(path, view=label))
    image_job = dclient.submit(
        GenerateRequest(prompt=dclient.image_prompt(views, sample_points=4096), seed=1)
    )
    text_job = dclient.submit(
        GenerateRequest(prompt=dclient.text_prompt("a round table", sample_points=4096))
    )
    for job, kind, lifter in (
        (image_job, "image", "visual_hull"),
        (text_job, "text", "text_library"),
    ):
        st = dclient.wait(job, timeout=180)
        assert st.state is JobState.succeeded, st.error
        assert st.result is not None and st.result.parts >= 1 and "lift" in st.result.stage_seconds
        manifest = dclient.manifest(st.result.asset_id, st.result.version)
        assert (manifest.prompt_kind, manifest.lifter) == (kind, lifter)
        assert manifest.structure is not None and manifest.cloud is not None
        assert manifest.prompt is not None and dclient.rt.blobs.exists(manifest.prompt.key)
        assert len(SparseStructure.from_npz(dclient.rt.blobs.get(manifest.structure))) > 0
        assert dclient.rt.blobs.exists(manifest.cloud.key)
    assert [b.key for b in dclient.manifest(dclient.status(image_job).asset_id, 1).images] == [  # type: ignore[arg-type]
        v.blob.key for v in views
    ]


def test_ten_concurrent_edit_jobs_of_one_base(dclient: Client, chair_ply: Path) -> None:
    """Real workers: without branching one edit becomes the head and nine fail with a
    conflict; with branching all ten become versions whose parent is the base."""
    from concurrent.futures import ThreadPoolExecutor

    from schemas import EditRequest, PartOps

    prompt = dclient.upload_prompt(chair_ply)
    st = dclient.wait(dclient.submit(GenerateRequest(prompt=prompt, seed=5)), timeout=180)
    assert st.state is JobState.succeeded and st.result is not None, st.error
    aid, parts = st.result.asset_id, st.result.parts
    assert parts >= 2

    def edits(branch: bool) -> list[JobStatus]:
        requests = [
            EditRequest(
                asset_id=aid,
                base_version=1,
                guidance=PartOps(remove=[str(n % parts)]),
                branch=branch,
            )
            for n in range(10)
        ]
        with ThreadPoolExecutor(10) as pool:
            jobs = list(pool.map(dclient.submit, requests))
        return [dclient.wait(j, timeout=180) for j in jobs]

    plain = edits(branch=False)
    won = [x for x in plain if x.state is JobState.succeeded]
    lost = [x for x in plain if x.state is JobState.failed]
    assert len(won) == 1 and len(lost) == 9, [x.state for x in plain]
    for x in lost:
        assert x.error is not None and x.error.code.value == "conflict"
        assert "is no longer the head" in x.error.message
    assert won[0].result is not None and won[0].result.version == 2
    assert dclient.asset(aid).head == 2

    branched = edits(branch=True)
    assert all(x.state is JobState.succeeded for x in branched), [x.error for x in branched]
    numbers = sorted(x.result.version for x in branched if x.result)
    assert numbers == list(range(3, 13))
    history = dclient.history(aid)
    assert [v.number for v in history] == list(range(1, 13))  # unique and gapless
    assert all(v.parent == 1 for v in history if v.number >= 2)
    assert dclient.asset(aid).head == 2


def test_health_sees_the_broker_and_a_worker_per_queue(dclient: Client) -> None:
    from worker.ops import health, metrics_text

    report = health(dclient.rt, timeout=5.0)
    assert report["ok"], report
    assert [c["name"] for c in report["checks"]] == ["database", "blobs", "broker", "workers"]
    serving = report["checks"][3]["detail"]
    assert all(serving[q] for q in ("front", "gpu", "finalize"))
    text = metrics_text(dclient.rt)
    assert "meshrag_broker_up 1" in text and 'meshrag_queue_depth{queue="gpu"}' in text


def test_job_events_reach_a_watcher_in_another_process(dclient: Client, chair_ply: Path) -> None:
    """The workers publish each commit's job on the broker: a watcher polling only every
    30 s still sees every stage as it happens, and a backend's own subscriber to the
    channel hears the job from the workers, not only from its own submit."""
    import time

    import redis

    from worker.events import channel, redis_url

    url = redis_url(dclient.settings.broker_url)
    assert url is not None
    raw = redis.Redis.from_url(url).pubsub(ignore_subscribe_messages=True)
    raw.subscribe(channel(url))
    prompt = dclient.upload_prompt(chair_ply)
    t0 = time.monotonic()
    job = dclient.submit(GenerateRequest(prompt=prompt, seed=21))
    seen = list(dclient.events(job, timeout=180, poll=30.0))
    assert time.monotonic() - t0 < 25.0
    assert seen[-1].state is JobState.succeeded, seen[-1].error
    assert seen[-1].version == 1
    stages = [e.stage for e in seen if e.stage is not None]
    assert {"segment", "generate", "retrieve"} <= set(stages)
    named, until = 0, time.monotonic() + 1.0  # None also stands for the subscribe reply
    while time.monotonic() < until:
        message = raw.get_message(timeout=0.2)
        named += message is not None and message["data"] == str(job).encode()
    raw.close()
    assert named >= 5  # submit, then plan's, generate's and finalize's commits


def test_a_process_that_exits_right_after_its_commit_still_publishes(
    dclient: Client, cluster: Cluster
) -> None:
    """`meshrag cancel` (or any script) commits and exits at once: its event is sent at
    exit, not lost with the process's publishing thread."""
    import subprocess
    import sys
    import time

    import redis

    from worker.events import channel, redis_url

    url = redis_url(dclient.settings.broker_url)
    assert url is not None
    raw = redis.Redis.from_url(url).pubsub(ignore_subscribe_messages=True)
    raw.subscribe(channel(url))
    names = []
    for _ in range(3):
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                "from storage import repo\n"
                "from worker.client import Client\n"
                "c = Client()\n"
                "with c.rt.db.session() as s:\n"
                "    job, _ = repo.create_job(s, request={}, request_hash='h', asset_id=None,"
                " idempotency_key=None, priority=0)\n"
                "    jid = job.id\n"
                "    repo.cancel_job(s, jid)\n"
                "print(jid)\n",
            ],
            env=cluster.env,
            capture_output=True,
            text=True,
        )
        assert out.returncode == 0, out.stderr
        names.append(out.stdout.strip().encode())
    heard, until = [], time.monotonic() + 1.0
    while time.monotonic() < until:
        message = raw.get_message(timeout=0.2)
        if message is not None:
            heard.append(message["data"])
    raw.close()
    assert set(names) <= set(heard)


def test_a_watcher_hears_events_again_after_its_subscription_is_cut(
    dclient: Client, chair_ply: Path
) -> None:
    """Redis drops the process's subscription (a restart, a failover, CLIENT KILL): the
    listener subscribes again, and a watcher polling only every 30 s still sees the next
    job's stages as they happen."""
    import os
    import time

    import redis

    from worker import events

    prompt = dclient.upload_prompt(chair_ply)
    first = dclient.submit(GenerateRequest(prompt=prompt, seed=31))
    assert list(dclient.events(first, timeout=180, poll=30.0))[-1].state is JobState.succeeded
    r = redis.Redis.from_url(str(dclient.settings.broker_url))
    name = f"meshrag-events-listen:{os.getpid()}"
    ours = [c["id"] for c in r.client_list() if c.get("name") == name]
    assert len(ours) == 1  # one subscription for the process, however many watchers
    r.execute_command("CLIENT", "KILL", "ID", ours[0])
    t0 = time.monotonic()
    job = dclient.submit(GenerateRequest(prompt=prompt, seed=32))
    seen = list(dclient.events(job, timeout=180, poll=30.0))
    assert seen[-1].state is JobState.succeeded, seen[-1].error
    assert time.monotonic() - t0 < events.BACKOFF_S + 20.0
    assert {"generate", "retrieve"} <= {e.stage for e in seen}
    again = [c["id"] for c in r.client_list() if c.get("name") == name]
    assert len(again) == 1 and again != ours


def test_cancel_a_distributed_job(dclient: Client, chair_ply: Path) -> None:
    """Queued behind a long job on the one front worker, a job is canceled before it runs."""
    prompt = dclient.upload_prompt(chair_ply)
    first = dclient.submit(GenerateRequest(prompt=prompt, seed=11))
    second = dclient.submit(GenerateRequest(prompt=prompt, seed=12))
    st = dclient.cancel(second)
    assert st.state in (JobState.canceled, JobState.running)
    assert dclient.wait(second, timeout=180).state is JobState.canceled
    assert dclient.wait(first, timeout=180).state is JobState.succeeded
    with dclient.rt.db.session() as s:
        assert s.query(AssetVersion).filter_by(job_id=second).count() == 0


def test_delete_with_cancel_stops_a_distributed_job_first(
    dclient: Client, chair_ply: Path, cluster: Cluster
) -> None:
    """An asset whose job is generating on the gpu worker (one part per task, 0.3 s each):
    the delete cancels the job, waits for it to stop, deletes it with the asset; the job's
    tasks still queued find it gone and end quietly, and the workers go on."""
    import time

    from schemas import NotFound

    prompt = dclient.upload_prompt(chair_ply)
    job = dclient.submit(
        GenerateRequest(
            prompt=prompt,
            asset_name="busy",
            generator="standin",
            generator_config={"seconds_per_call": 0.3},
            batch_size=1,
            seed=21,
        )
    )
    deadline = time.monotonic() + 120
    while (st := dclient.status(job)).stage != "generate" or st.progress == 0:
        assert not st.state.finished and time.monotonic() < deadline, st
        time.sleep(0.02)
    assert st.asset_id is not None
    gone = dclient.delete_asset(st.asset_id, cancel=True, timeout=120)
    assert gone.canceled == [job] and gone.jobs == 1 and gone.versions == 0, gone
    with pytest.raises(NotFound):
        dclient.status(job)
    after = dclient.wait(dclient.submit(GenerateRequest(prompt=prompt, seed=22)), timeout=180)
    assert after.state is JobState.succeeded, after.error
    # its finalize, before or after the delete, ends skipped (it used to fail a job gone)
    ended = rf"meshrag.finalize\[{job}\.finalize\.[0-9a-f]+\] succeeded in .*'status': '(\w+)'"
    deadline = time.monotonic() + 60
    while not (found := re.search(ended, cluster.log("finalize"))):
        assert time.monotonic() < deadline, cluster.log("finalize")[-3000:]
        time.sleep(0.1)
    assert found.group(1) == "skipped", found.group(0)
    for name in ("front", "gpu", "finalize"):
        assert not re.search(rf"{job}.*\n(.*\n)?Traceback", cluster.log(name)), name


def test_waiting_counts_a_queues_messages_over_priorities(
    dclient: Client, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the reaper, health and metrics ask the broker: messages of every priority
    waiting in the queue (none for a queue Redis has dropped), read from the priority
    lists by name. No SCAN: it walks the whole database, which a day of result keys fills
    (7 s per health check, measured with 142k keys)."""
    import redis

    queue = f"nobody-{uuid.uuid4().hex[:8]}"
    assert dclient.waiting(queue) == 0
    app = dclient._app()
    for priority in (0, 3, 5, 9):
        app.send_task("meshrag.none", queue=queue, priority=priority)

    def no_scan(*args: object, **kwargs: object) -> None:
        raise AssertionError("queue depths must not SCAN the broker's database")

    monkeypatch.setattr(redis.Redis, "scan_iter", no_scan)
    monkeypatch.setattr(redis.Redis, "scan", no_scan)
    assert dclient.waiting(queue) == 4
    with app.connection_for_write() as conn:
        conn.default_channel.queue_purge(queue)
    assert dclient.waiting(queue) == 0
