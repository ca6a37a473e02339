"""The README's commands, run as a user would: `meshrag …` in a subprocess."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

pytestmark = pytest.mark.e2e

SHARED_CHAIR = (
    Path(__file__).resolve().parents[2].parent / "shared/data/meshes/finegrained__ChairNoArms1.obj"
)


def meshrag(home: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env["MESHRAG_HOME"] = str(home)
    proc = subprocess.run(
        [sys.executable, "-m", "worker.cli", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"meshrag {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


def test_demo_writes_a_glb_and_prints_its_path(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "worker.cli", "demo", "--quiet"],
        env={
            **{k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")},
            "MESHRAG_HOME": str(tmp_path / "home"),
        },
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    out = tmp_path / "meshrag-demo.glb"
    assert f"wrote {out.resolve()}" in proc.stdout
    scene = trimesh.load(out, file_type="glb")
    assert len(scene.graph.nodes_geometry) > 1


def _generate_twice_and_history(home: Path, prompt: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.glb"
    first = json.loads(
        meshrag(home, "generate", str(prompt), "--out", str(out), "--json", "--quiet").stdout
    )
    assert first["version"] == 1 and first["parent"] is None and first["parts"] > 1
    scene = trimesh.load(io.BytesIO(out.read_bytes()), file_type="glb")
    assert len(scene.graph.nodes_geometry) == first["parts"]
    assert set(first["stage_seconds"]) >= {"load", "segment", "generate", "retrieve"}

    second = json.loads(
        meshrag(
            home, "generate", str(prompt), "--asset", first["asset"], "--json", "--quiet"
        ).stdout
    )
    assert (second["version"], second["parent"]) == (2, 1)
    history = json.loads(meshrag(home, "history", first["asset"], "--json").stdout)
    assert [(v["number"], v["parent"]) for v in history] == [(1, None), (2, 1)]
    table = meshrag(home, "history", first["asset"]).stdout
    assert table.count(first["job"]) == 1

    exported = tmp_path / "v1.obj"
    meshrag(home, "export", first["asset"], "--version", "1", "--out", str(exported))
    assert trimesh.load(exported, force="mesh").faces.shape[0] == first["faces"]
    status = json.loads(meshrag(home, "status", first["job"], "--json").stdout)
    assert status["state"] == "succeeded"


def test_generate_twice_makes_versions_1_and_2(tmp_path: Path, chair_ply: Path) -> None:
    _generate_twice_and_history(tmp_path / "home", chair_ply, tmp_path)


@pytest.mark.skipif(not SHARED_CHAIR.exists(), reason="../shared/data is not beside the checkout")
def test_readme_acceptance_on_the_shared_chair(tmp_path: Path) -> None:
    _generate_twice_and_history(tmp_path / "home", SHARED_CHAIR, tmp_path)


@pytest.mark.parametrize(
    ("name", "data", "args", "needle"),
    [
        ("empty.ply", b"", [], "empty"),
        ("few.xyz", b"0 0 0\n1 1 1\n", [], "2 points"),
        ("ok.xyz", None, ["--segmenter", "sam9"], "unknown segmenter 'sam9'"),
        ("ok.xyz", None, ["--generator", "nope"], "unknown generator 'nope'"),
    ],
)
def test_bad_input_exits_2_naming_the_problem(
    tmp_path: Path, name: str, data: bytes | None, args: list[str], needle: str
) -> None:
    path = tmp_path / name
    if data is None:
        import numpy as np

        np.savetxt(path, np.random.default_rng(0).normal(size=(200, 3)))
    else:
        path.write_bytes(data)
    proc = meshrag(tmp_path / "home", "generate", str(path), *args, "--quiet", check=False)
    assert proc.returncode == 2, proc.stderr
    assert needle in proc.stderr
    assert "Traceback" not in proc.stderr


def test_directory_prompt_is_refused(tmp_path: Path) -> None:
    proc = meshrag(tmp_path / "home", "generate", str(tmp_path), check=False)
    assert proc.returncode == 2
    assert "is a directory" in proc.stderr


def test_submit_without_a_broker_says_what_to_do(tmp_path: Path, chair_ply: Path) -> None:
    proc = meshrag(tmp_path / "home", "submit", str(chair_ply), check=False)
    assert proc.returncode == 2
    assert "MESHRAG_BROKER_URL" in proc.stderr


def test_render_then_generate_from_images_and_from_text(tmp_path: Path, chair_obj: Path) -> None:
    home = tmp_path / "home"
    renders = meshrag(home, "render", str(chair_obj), "--size", "160", "--out", f"{tmp_path}/")
    paths = {Path(line).stem.rsplit("-", 1)[1]: line for line in renders.stdout.split()}
    assert set(paths) == {"front", "top", "left"}
    images = [a for view, path in paths.items() for a in ("--image", f"{path}:{view}")]
    out = tmp_path / "from-images.glb"
    summary = json.loads(
        meshrag(home, "generate", *images, "--out", str(out), "--json", "--quiet").stdout
    )
    assert summary["version"] == 1 and summary["parts"] > 1 and "lift" in summary["stage_seconds"]
    assert len(trimesh.load(out, file_type="glb").graph.nodes_geometry) == summary["parts"]
    text = json.loads(meshrag(home, "generate", "--text", "a stool", "--json", "--quiet").stdout)
    assert text["version"] == 1 and text["parts"] >= 1


def test_bad_image_and_text_prompts_exit_2(tmp_path: Path, chair_ply: Path) -> None:
    home = tmp_path / "home"
    fake = tmp_path / "fake.png"
    fake.write_text("not an image")
    for args, message in (
        (["--image", str(fake)], "not a PNG, JPEG or WebP"),
        (["--image", f"{fake}:sideways"], "unknown view 'sideways'"),
        (["--text", ""], "must not be empty"),
        (["--text", "y" * 10_000], "at most 1000 characters"),
        (["--text", "a chair", str(chair_ply)], "give one prompt"),
    ):
        proc = meshrag(home, "generate", *args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert message in proc.stderr, (args, proc.stderr)


def test_edit_removes_a_part_and_refuses_a_stale_base(tmp_path: Path, chair_ply: Path) -> None:
    home = tmp_path / "home"
    first = json.loads(meshrag(home, "generate", str(chair_ply), "--json", "--quiet").stdout)
    asset = first["asset"]
    out = tmp_path / "v2.glb"
    edit = json.loads(
        meshrag(
            home, "edit", asset, "--remove-part", "0", "--out", str(out), "--json", "--quiet"
        ).stdout
    )
    assert (edit["version"], edit["parent"]) == (2, 1)
    assert edit["kept"] == first["parts"] - 1 and edit["new_parts"] == 0
    assert len(trimesh.load(out, file_type="glb").graph.nodes_geometry) == first["parts"] - 1
    stale = meshrag(
        home, "edit", asset, "--base", "1", "--remove-part", "1", "--quiet", "--json", check=False
    )
    # refused at submit: no job (a web backend answers 409)
    assert stale.returncode == 2 and "no longer the head" in stale.stderr
    refused = json.loads(stale.stdout)
    assert refused["error"]["code"] == "conflict"
    assert "no longer the head" in refused["error"]["message"]
    branch = json.loads(
        meshrag(
            home,
            "edit",
            asset,
            "--base",
            "1",
            "--remove-part",
            "1",
            "--branch",
            "--json",
            "--quiet",
        ).stdout
    )
    assert (branch["version"], branch["parent"]) == (3, 1)
    unknown = meshrag(home, "edit", asset, "--remove-part", "nope", check=False)
    assert unknown.returncode == 2 and "part 'nope' is not in version 2" in unknown.stderr


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_interrupted_generate_stops_its_job(tmp_path: Path, chair_ply: Path, sig: str) -> None:
    """Ctrl-C (or SIGTERM, or SIGHUP: the terminal closed) during an embedded `generate`: the
    job is canceled and waited for, so it is neither left running nor finished behind the
    user's back; exit 130, no traceback."""
    import re
    import signal
    import time

    home = tmp_path / "home"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHRAG_")}
    env["MESHRAG_HOME"] = str(home)
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "worker.cli", "generate", str(chair_ply), "--json"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
        deadline = time.monotonic() + 120
        while "meshrag: segment" not in log.read_text():  # the job is running
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.02)
        proc.send_signal(getattr(signal, sig))
        out, _ = proc.communicate(timeout=120)
    stderr = log.read_text()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted: stopping job" in stderr
    job_id = re.search(r"stopping job ([0-9a-f-]{36})", stderr)
    assert job_id is not None
    from schemas import JobState
    from worker.client import Client
    from worker.config import Settings

    st = Client(Settings.from_env({"MESHRAG_HOME": str(home)})).status(job_id.group(1))
    assert st.state in (JobState.canceled, JobState.succeeded), st  # finalize may win
    assert f"job {job_id.group(1)} {st.state.value}" in stderr
    assert out == ""  # no summary line: the command did not complete
