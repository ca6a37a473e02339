"""The CPU benchmarks the README quotes still run end to end (on tiny settings, the
project's procedural samples), and still check what they say they check."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(script: str, *args: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_the_carve_benchmark_runs_and_compares_both_ways(tmp_path: Path) -> None:
    out = _run(
        "carve.py", "--meshes", str(tmp_path / "none"), "--rounds", "1", "--resolutions", "16,24"
    )
    assert "the same cells kept every run" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("16³", "24³"))]
    assert len(rows) == 2 and all(int(r[1]) > 0 and r[-1].endswith("x") for r in rows)


def test_the_lift_benchmark_runs(tmp_path: Path) -> None:
    out = _run("lift.py", "--meshes", str(tmp_path / "none"), "--rounds", "1", "--resolution", "16")
    for row in ("three views", "front view", "text"):
        assert any(line.strip().startswith(row) for line in out.splitlines()), out
