"""Shared fixtures: an isolated MESHRAG_HOME, procedural prompts, service checks."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from worker.config import Settings

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require_service(name: str, available: bool, why: str = "") -> None:
    """Skip on a laptop without the service; fail in CI, where it must be there."""
    if available:
        return
    message = f"{name} is not reachable{': ' + why if why else ''}"
    if IN_CI:
        pytest.fail(f"{message} (CI=true: integration services are required)")
    pytest.skip(message)


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty MESHRAG_HOME; embedded mode (no broker), SQLite, local blobs."""
    for var in (
        "MESHRAG_BROKER_URL",
        "MESHRAG_RESULT_BACKEND",
        "MESHRAG_DATABASE_URL",
        "MESHRAG_BLOB_URL",
    ):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MESHRAG_HOME", str(tmp_path / "home"))
    return tmp_path / "home"


@pytest.fixture
def settings(home: Path) -> Settings:
    return Settings.from_env()


@pytest.fixture(scope="session")
def chair_ply(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The procedural chair sampled to 8192 points with normals, as a binary PLY."""
    from worker.pipeline.samples import chair, sample_surface, write_ply

    path = tmp_path_factory.mktemp("prompts") / "chair.ply"
    path.write_bytes(write_ply(sample_surface(chair(0), 8192, seed=0)))
    return path


@pytest.fixture(scope="session")
def chair_obj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The procedural chair as an OBJ mesh (a mesh prompt, sampled by the pipeline)."""
    import trimesh

    from worker.pipeline.samples import chair

    m = chair(1)
    path = tmp_path_factory.mktemp("prompts") / "chair.obj"
    trimesh.Trimesh(m.vertices, m.faces, process=False).export(path)
    return path
