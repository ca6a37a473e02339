"""One worker per GPU: device parsing, pinned child commands, restarts, signal forwarding."""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import pytest

from worker.gpus import Supervisor, child_commands, parse_gpus
from worker.tasks import preload


def test_parse_gpus() -> None:
    assert parse_gpus("0,1, 3") == ["0", "1", "3"]
    assert parse_gpus("auto", detect=lambda: 2) == ["0", "1"]
    with pytest.raises(ValueError, match="no NVIDIA GPU"):
        parse_gpus("auto", detect=lambda: 0)
    with pytest.raises(ValueError, match="device numbers"):
        parse_gpus("cuda:0")
    with pytest.raises(ValueError, match="twice"):
        parse_gpus("1,1")


def test_each_child_is_pinned_to_its_device_with_its_own_hostname() -> None:
    cmds = child_commands(["0", "2"], ["meshrag", "worker", "--queues", "gpu"], {"A": "1"})
    assert [env["CUDA_VISIBLE_DEVICES"] for _, env in cmds] == ["0", "2"]
    assert all(env["A"] == "1" for _, env in cmds)
    assert [argv[-1] for argv, _ in cmds] == ["gpu0@%h", "gpu2@%h"]
    assert all(argv[argv.index("--concurrency") + 1] == "1" for argv, _ in cmds)


def _script(tmp: Path, body: str) -> list[str]:
    path = tmp / "child.py"
    path.write_text(body)
    return [sys.executable, str(path)]


def test_children_see_their_device_and_stop_on_sigterm(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    argv = _script(
        tmp_path,
        "import os, signal, sys, time\n"
        f"open(os.path.join({str(out)!r}, os.environ['CUDA_VISIBLE_DEVICES']), 'w').close()\n"
        "signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\n"
        "time.sleep(60)\n",
    )
    sup = Supervisor([(argv, {"CUDA_VISIBLE_DEVICES": g}) for g in ("0", "1")])
    sup.start()
    deadline = time.monotonic() + 20
    while len(list(out.iterdir())) < 2:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert sorted(p.name for p in out.iterdir()) == ["0", "1"]
    sup.stop(signal.SIGTERM)
    while sup.step():
        time.sleep(0.05)
    assert [p.returncode for p in sup.procs] == [0, 0]


def test_a_dead_child_is_restarted_then_given_up(tmp_path: Path) -> None:
    argv = _script(tmp_path, "import sys; sys.exit(3)\n")
    sup = Supervisor([(argv, {"CUDA_VISIBLE_DEVICES": "0"})], max_restarts=2)
    sup.start()
    starts = 1
    deadline = time.monotonic() + 30
    while sup.step():
        assert time.monotonic() < deadline
        starts = 1 + len(sup.restarts[0])
        time.sleep(0.05)
    assert starts == 3 and sup.stopping  # the first start and two restarts, then it stops


def test_preload_builds_named_plugins_once_and_reports_bad_ones(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from worker.pipeline.generate import GENERATORS

    assert preload("generator:hull, segmenter:whole") == ["generator:hull", "segmenter:whole"]
    assert GENERATORS.cached("hull") is GENERATORS.cached("hull", {})  # built once
    assert GENERATORS.cached("hull", {"face_budget": 100}) is not GENERATORS.cached("hull")
    assert preload("generator:nope,oops") == []
    assert "could not preload generator nope" in caplog.text
    assert "expected kind:name" in caplog.text


def test_the_standin_generator_sleeps_once_per_call_and_returns_boxes() -> None:
    import numpy as np

    from worker.pipeline.generate import GENERATORS
    from worker.pipeline.types import PointCloud

    gen = GENERATORS.get("standin").build({"seconds_per_call": 0.2})
    parts = [
        PointCloud(np.random.default_rng(i).normal(size=(50, 3)) * [1, 2, 3]) for i in range(3)
    ]
    t0 = time.perf_counter()
    out = gen.generate(parts, [0, 1, 2])
    took = time.perf_counter() - t0
    assert 0.2 <= took < 0.6  # one sleep for the batch, not one per part
    assert [o.mesh.n_faces for o in out if o.mesh] == [12, 12, 12]
    ext = np.ptp(out[0].mesh.vertices, axis=0)  # type: ignore[union-attr]
    assert ext.max() == 1.0 and ext[2] > ext[0]


def test_warm_up_imports_the_stages_and_opens_the_database(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import logging
    import sys

    import worker.tasks as tasks

    monkeypatch.setenv("MESHRAG_HOME", str(tmp_path))
    monkeypatch.delenv("MESHRAG_DATABASE_URL", raising=False)
    monkeypatch.setattr(tasks, "_runtime", None)
    monkeypatch.setattr(tasks, "WARM_MODULES", (*tasks.WARM_MODULES, "no_such_module_here"))
    with caplog.at_level(logging.INFO, logger="meshrag.tasks"):
        assert tasks.warm_up() >= 0.0
    assert "worker.pipeline.retrieve" in sys.modules and "open3d" in sys.modules
    assert (tmp_path / "meshrag.db").exists()  # opened and migrated before any task
    assert "could not import no_such_module_here" in caplog.text  # logged, not raised
    assert "warmed up in" in caplog.text
