"""The client side imports nothing heavy: a web backend must not pay for torch or open3d."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_client_imports_no_torch_open3d_or_scipy() -> None:
    code = (
        "import sys, json\n"
        "import schemas, storage.blobs, storage.repo, storage.db, worker.client, worker.app\n"
        "from worker.pipeline.segment import SEGMENTERS\n"
        "from worker.pipeline.generate import GENERATORS\n"
        "SEGMENTERS.get('convex').parse_config({}); GENERATORS.get('hull').parse_config({})\n"
        "print(json.dumps(sorted(m for m in ('torch', 'open3d', 'scipy')"
        " if m in sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []


def _embedded_python(code: str, home: Path, *args: str) -> object:
    """Run ``code`` in a fresh interpreter, embedded mode in ``home``; the JSON its last
    line prints (it must exit 0)."""
    env = {**os.environ, "MESHRAG_HOME": str(home)}
    env.pop("MESHRAG_BROKER_URL", None)
    out = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


def test_image_and_text_checks_at_submit_import_nothing_heavy(tmp_path: Path) -> None:
    """Uploading and validating image and text prompts is client work: Pillow and numpy."""
    code = (
        "import io, sys, json\n"
        "import numpy as np\n"
        "from PIL import Image\n"
        "from schemas import GenerateRequest\n"
        "from worker.client import Client\n"
        "buf = io.BytesIO()\n"
        "Image.fromarray(np.full((16, 16, 4), 200, np.uint8)).save(buf, format='PNG')\n"
        "c = Client()\n"
        "view = c.upload_image(buf.getvalue(), view='front', filename='f.png')\n"
        "c.validate(GenerateRequest(prompt=c.image_prompt([view])))\n"
        "c.validate(GenerateRequest(prompt=c.text_prompt('a round table')))\n"
        "print(json.dumps(sorted(m for m in ('torch', 'open3d', 'scipy', 'trimesh.creation')"
        " if m in sys.modules)))\n"
    )
    assert _embedded_python(code, tmp_path) == []


def test_schema_command_prints_every_wire_model() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "worker.cli", "schema"], capture_output=True, text=True, check=True
    )
    defs = json.loads(out.stdout)["$defs"]
    for name in (
        "GenerateRequest",
        "JobStatus",
        "JobResult",
        "ErrorInfo",
        "VersionInfo",
        "PointCloudPrompt",
        "ImagePrompt",
        "TextPrompt",
        "CameraSpec",
    ):
        assert name in defs


def test_import_splits_a_mesh_by_components_without_scipy_or_networkx(tmp_path: Path) -> None:
    """`meshrag import` is client work too: a mesh's parts are its connected components,
    found without scipy or networkx (which trimesh's graph code needs)."""
    code = (
        "import sys, json\n"
        "for m in ('scipy', 'networkx', 'open3d', 'torch'): sys.modules[m] = None  # absent\n"
        "import trimesh\n"
        "from worker.client import Client\n"
        "a = trimesh.creation.box()\n"
        "b = trimesh.creation.box(); b.apply_translation([3, 0, 0])\n"
        "obj = trimesh.util.concatenate([a, b]).export(file_type='obj')\n"
        "info = Client().import_mesh(obj.encode(), filename='boxes.obj')\n"
        "print(json.dumps([info.parts, info.faces]))\n"
    )
    assert _embedded_python(code, tmp_path) == [2, 24]


def test_embedded_submit_without_the_worker_extra_is_refused_before_a_job_exists(
    tmp_path: Path,
) -> None:
    """A light install with MESHRAG_BROKER_URL unset would run jobs in-process, where
    they can only fail: refused at submit, naming the extra and the broker variable."""
    code = (
        "import sys, json\n"
        "sys.modules['open3d'] = None  # not installed\n"
        "from schemas import GenerateRequest\n"
        "from worker.client import Client\n"
        "from worker.config import ConfigError\n"
        "from storage.models import Asset, Job\n"
        "c = Client()\n"
        "prompt = c.upload_prompt(sys.argv[1])\n"
        "try:\n"
        "    c.submit(GenerateRequest(prompt=prompt))\n"
        "except ConfigError as exc:\n"
        "    message = str(exc)\n"
        "with c.rt.db.session() as s:\n"
        "    rows = [s.query(Job).count(), s.query(Asset).count()]\n"
        "print(json.dumps([message, rows]))\n"
    )
    from worker.pipeline.samples import chair, sample_surface, write_ply

    cloud = tmp_path / "chair.ply"
    cloud.write_bytes(write_ply(sample_surface(chair(0), 512, seed=0)))
    answer = _embedded_python(code, tmp_path / "home", str(cloud))
    assert isinstance(answer, list)
    message, rows = answer
    assert "pip install 'meshrag[worker]' (missing: open3d)" in message
    assert "MESHRAG_BROKER_URL" in message
    assert rows == [0, 0]
