"""Ordinary mistakes on the command line and in the environment: exit 2 and one line that
names the problem, never a traceback, and nothing written."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import pytest

from schemas.errors import InvalidPrompt, InvalidRequest, MeshragError
from schemas.requests import GenerateRequest
from worker.cli import main
from worker.client import Client, parse_id
from worker.config import ConfigError, Settings
from worker.pipeline.samples import sample_surface, write_ply
from worker.pipeline.samples import table as table_mesh


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    for name in [k for k in __import__("os").environ if k.startswith("MESHRAG_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("MESHRAG_HOME", str(tmp_path / "home"))
    return tmp_path / "home"


@pytest.fixture
def cloud(tmp_path: Path) -> Path:
    path = tmp_path / "table.ply"
    path.write_bytes(write_ply(sample_surface(table_mesh(0), 2048, seed=0)))
    return path


def _fails(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("meshrag: "), err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize(
    ("option", "needles"),
    [
        (["--batch-size", "0"], ["batch_size", "greater than or equal to 1", "(got 0)"]),
        (["--seed", "-1"], ["seed", "(got -1)"]),
        (["--priority", "10"], ["priority", "less than or equal to 9"]),
        (["--prune", "nan"], ["prune"]),
        (["--segmenter", ""], ["segmenter", "at least 1 character"]),
        (["--asset", "not-a-uuid"], ["asset id 'not-a-uuid' is not an id"]),
    ],
)
def test_generate_option_out_of_range_exits_2(
    home: Path,
    cloud: Path,
    capsys: pytest.CaptureFixture[str],
    option: list[str],
    needles: list[str],
) -> None:
    _fails(capsys, ["generate", str(cloud), "--quiet", *option], *needles)
    with Client(Settings.from_env()).rt.db.session() as s:  # no job, no asset
        from storage.models import Asset, Job

        assert s.query(Job).count() == 0 and s.query(Asset).count() == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["status", "xyz"],
        ["history", "xyz"],
        ["export", "xyz", "--out", "x.glb"],
        ["cancel", "xyz"],
        ["edit", "xyz", "--remove-part", "0"],
    ],
)
def test_a_malformed_id_exits_2_naming_it(
    home: Path, capsys: pytest.CaptureFixture[str], argv: list[str]
) -> None:
    _fails(capsys, argv, "'xyz' is not an id")


def test_edit_base_that_is_not_a_version_number(
    home: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    asset = str(uuid.uuid4())
    _fails(capsys, ["edit", asset, "--base", "abc", "--remove-part", "0"], "--base 'abc'")
    _fails(capsys, ["edit", asset, "--base", "0", "--remove-part", "0"], "start at 1")


BLOBS = "MESHRAG_BLOB_URL / MESHRAG_S3_ENDPOINT_URL cannot be used: "


@pytest.mark.parametrize(
    ("env", "needle"),
    [
        ({"MESHRAG_MAX_POINTS": "abc"}, "MESHRAG_MAX_POINTS must be a whole number, not 'abc'"),
        ({"MESHRAG_MAX_POINTS": "-5"}, "MESHRAG_MAX_POINTS must be >= 64, not '-5'"),
        ({"MESHRAG_PART_LEASE_S": "inf"}, "MESHRAG_PART_LEASE_S must be a finite number"),
        ({"MESHRAG_MAX_PROMPT_MB": "0"}, "MESHRAG_MAX_PROMPT_MB must be > 0"),
        ({"MESHRAG_CROSS_JOB": "maybe"}, "MESHRAG_CROSS_JOB must be 0 or 1"),
        ({"MESHRAG_MAX_POINTS": "9" * 400}, "MESHRAG_MAX_POINTS is too large"),
        ({"MESHRAG_BLOB_URL": "s3:///prefix"}, BLOBS + "s3 blob store URL has no bucket"),
        ({"MESHRAG_BLOB_URL": "gs://bucket/p"}, BLOBS + "unsupported blob store URL 'gs://"),
        (
            {"MESHRAG_BLOB_URL": "s3://bucket/p", "MESHRAG_S3_ENDPOINT_URL": "127.0.0.1:5077"},
            BLOBS + "MESHRAG_S3_ENDPOINT_URL must look like http://host:port",
        ),
    ],
)
def test_bad_environment_names_the_variable(
    home: Path,
    cloud: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    env: dict[str, str],
    needle: str,
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ConfigError, match=needle):
        Settings.from_env()
    _fails(capsys, ["generate", str(cloud), "--quiet"], "configuration: " + needle)


def test_parse_id() -> None:
    job = uuid.uuid4()
    assert parse_id(job, "job") is job and parse_id(f" {job} ", "job") == job
    with pytest.raises(InvalidRequest, match="job id 'nope' is not an id"):
        parse_id("nope", "job")


def test_client_refuses_a_malformed_id(home: Path) -> None:
    client = Client(Settings.from_env())
    with pytest.raises(InvalidRequest, match="job id 'xyz'"):
        client.status("xyz")
    with pytest.raises(InvalidRequest, match="asset id 'xyz'"):
        client.history("xyz")


def test_infinite_config_value_is_refused_at_the_schema(cloud: Path) -> None:
    """JSON has no inf: stored, it would reach the worker as null and fail the job there."""
    from schemas.blobs import BlobRef
    from schemas.prompts import PointCloudPrompt

    prompt = PointCloudPrompt(blob=BlobRef(key="0" * 64, size=1), format="ply")
    for field in ("segmenter_config", "generator_config"):
        with pytest.raises(ValueError, match=r"concavity is inf: a config holds finite"):
            GenerateRequest(prompt=prompt, **{field: {"concavity": float("inf")}})
    with pytest.raises(ValueError, match=r"a\.b\[1\] is nan"):
        GenerateRequest(prompt=prompt, generator_config={"a": {"b": [1.0, float("nan")]}})
    assert GenerateRequest(prompt=prompt, generator_config={"concavity": 0.1})


def test_mesh_sample_count_above_the_limit_is_refused_at_submit(
    home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Submit samples fewer points to be quick, but checks the count the worker will sample."""
    import trimesh

    monkeypatch.setenv("MESHRAG_MAX_POINTS", "3000")
    client = Client(Settings.from_env())
    box = tmp_path / "box.obj"
    box.write_text(trimesh.creation.box().export(file_type="obj"))
    with pytest.raises(InvalidPrompt, match="sample_points=5000 is out of range"):
        client.upload_prompt(box, sample_points=5000)
    assert client.upload_prompt(box, sample_points=3000).sample_points == 3000
    # a cloud is not sampled: its count is checked, not sample_points
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(500, 3)))
    assert client.upload_prompt(cloud, sample_points=5000).sample_points == 5000


def test_export_to_a_directory_is_refused_and_leaves_nothing(
    home: Path, cloud: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    client = Client(Settings.from_env())
    assert main(["generate", str(cloud), "--quiet", "--json"]) == 0
    import json

    asset = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["asset"]
    target = tmp_path / "adir.ply"
    target.mkdir()
    with pytest.raises(InvalidRequest, match="is a directory"):
        client.export(asset, target)
    assert list(tmp_path.glob("*.part")) == []


def test_an_export_that_fails_while_writing_leaves_no_part_file(
    home: Path, cloud: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    client = Client(Settings.from_env())
    assert main(["generate", str(cloud), "--quiet", "--out", str(tmp_path / "first.glb")]) == 0
    from storage.models import Asset

    with client.rt.db.session() as s:
        asset = s.query(Asset).one().id

    def disk_full(self: Path, target: Path) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "replace", disk_full)
    with pytest.raises(MeshragError, match=r"cannot write .*No space left") as caught:
        client.export(asset, tmp_path / "x.glb")
    assert caught.value.code.value == "internal"  # the machine's trouble, not a bad path
    assert not (tmp_path / "x.glb").exists() and list(tmp_path.glob("*.part")) == []


@pytest.mark.parametrize(
    ("out", "needle"), [("x.stl", "cannot export as 'stl'"), (".", "directory")]
)
def test_bad_out_is_refused_before_the_job_runs(
    home: Path, cloud: Path, capsys: pytest.CaptureFixture[str], out: str, needle: str
) -> None:
    """Refused after the job, the version would exist while the command reports failure."""
    _fails(capsys, ["generate", str(cloud), "--quiet", "--out", out], needle)
    with Client(Settings.from_env()).rt.db.session() as s:
        from storage.models import Job

        assert s.query(Job).count() == 0


def test_eval_of_a_missing_folder_or_a_bad_sweep_exits_2(
    home: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _fails(capsys, ["eval", str(tmp_path / "nowhere")], "is not a directory of meshes")
    _fails(capsys, ["eval-edit", str(tmp_path / "nowhere")], "is not a directory of meshes")
    import trimesh

    (tmp_path / "box.obj").write_text(trimesh.creation.box().export(file_type="obj"))
    _fails(capsys, ["eval", str(tmp_path), "--sweep", "1,x"], "--sweep '1,x'")


def test_the_job_an_interrupted_submit_created_is_found(home: Path, cloud: Path) -> None:
    """Ctrl-C inside submit, after the job row was inserted: the CLI finds it to cancel."""
    from worker.cli import _job_of

    client = Client(Settings.from_env())
    prompt = client.upload_prompt(cloud)
    request = GenerateRequest(prompt=prompt, seed=7)
    assert _job_of(client, request) is None
    job, _ = client._insert_job(request)
    client._insert_job(GenerateRequest(prompt=prompt, seed=8))  # a later, other job
    assert _job_of(client, request) == job


def test_a_closed_pipe_stops_the_command_quietly(home: Path) -> None:
    """`meshrag schema | head -c 1` and the like: the reader is gone before the output is
    written; the command ends as if killed by SIGPIPE, with no traceback."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "worker.cli", "schema"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 128 + signal.SIGPIPE
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_an_unreachable_broker_exits_75_naming_the_retry(
    home: Path, cloud: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_BROKER_URL", "redis://127.0.0.1:9/0")  # discard port: closed
    assert main(["submit", str(cloud), "--idempotency-key", "web-42"]) == 75
    err = capsys.readouterr().err
    assert err.startswith("meshrag: unavailable: could not enqueue job "), err
    assert "again with the same idempotency key" in err and "Traceback" not in err


def test_a_refusal_with_json_prints_the_error_on_stdout_too(
    home: Path, cloud: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    assert main(["generate", str(cloud), "--quiet", "--json", "--batch-size", "0"]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("meshrag: invalid_request: ")
    (line,) = captured.out.splitlines()
    error = json.loads(line)["error"]
    assert error["code"] == "invalid_request" and "batch_size" in error["message"]


def test_a_database_that_does_not_answer_exits_75_in_one_line(
    home: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MESHRAG_DATABASE_URL", "postgresql+psycopg://u@127.0.0.1:9/none")
    assert main(["status", str(uuid.uuid4())]) == 75
    err = capsys.readouterr().err
    assert err.startswith("meshrag: unavailable: the database did not answer: ")
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_wait_polls_through_a_database_blip(home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`status --wait` and Client.wait outlive a database restart: the job runs on."""
    import sqlalchemy.exc

    from schemas import JobState, JobStatus, Unavailable

    client = Client(Settings.from_env())
    job = uuid.uuid4()
    from datetime import UTC, datetime

    now = datetime.now(UTC)
    done = JobStatus(
        job_id=job, asset_id=None, state=JobState.succeeded, created_at=now, updated_at=now
    )
    answers: list[object] = [sqlalchemy.exc.OperationalError("SELECT", {}, OSError("gone"))] * 2
    answers.append(done)

    def status(job_id: object, within_s: float | None = None) -> JobStatus:
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        assert isinstance(answer, JobStatus)
        return answer

    from worker.client import _answers

    monkeypatch.setattr(client, "_status", _answers(status))  # as the real one is wrapped
    assert client.wait(job, timeout=30, poll=0.01) == done
    answers[:] = [sqlalchemy.exc.OperationalError("SELECT", {}, OSError("gone"))] * 10
    with pytest.raises(Unavailable, match=r"status for 0\.6 s: the database did not answer: gone"):
        client.wait(job, timeout=0.6, poll=0.01)
