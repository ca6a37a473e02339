"""The client side imports nothing heavy: a web backend must not pay for torch or open3d."""

from __future__ import annotations

import json
import subprocess
import sys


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
    ):
        assert name in defs
