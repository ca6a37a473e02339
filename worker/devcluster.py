"""Start and stop real `celery worker` processes on this machine (tests, benchmarks, dev).

Each worker runs ``python -m worker.cli worker`` (or any Celery app given as ``app``) in its own
process group, with its log in a file, so it can be stopped, or killed, as a unit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Cluster:
    env: dict[str, str]
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def start(
        self,
        name: str,
        queues: str,
        app: str | None = None,
        concurrency: int = 1,
        pool: str = "prefork",
    ) -> None:
        """Start a worker for ``queues``; ``app`` is a Celery app path (default: meshrag's,
        started as the README says, so with the node name ``meshrag worker`` gives it)."""
        common = ["--concurrency", str(concurrency), "--pool", pool, "--loglevel", "info"]
        if app is None:
            argv = [sys.executable, "-m", "worker.cli", "worker", "--queues", queues, *common]
        else:
            common += ["--hostname", f"{name}-{uuid.uuid4().hex[:6]}@%h"]
            argv = [
                sys.executable,
                "-m",
                "celery",
                "-A",
                app,
                "worker",
                "-Q",
                queues,
                *common,
                "--without-gossip",
                "--without-mingle",
            ]
        self.logs.mkdir(parents=True, exist_ok=True)
        with open(self.logs / f"{name}.log", "ab") as log:
            self.procs[name] = subprocess.Popen(
                argv, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )

    def wait_ready(self, names: Sequence[str] | None = None, timeout: float = 90.0) -> None:
        pending = set(names if names is not None else self.procs)
        deadline = time.monotonic() + timeout
        while pending:
            for name in list(pending):
                if self.procs[name].poll() is not None:
                    raise RuntimeError(f"worker {name} exited early:\n{self.log(name)[-3000:]}")
                if " ready." in self.log(name):
                    pending.discard(name)
            if pending and time.monotonic() > deadline:
                raise RuntimeError(f"workers not ready after {timeout}s: {sorted(pending)}")
            time.sleep(0.1)

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20.0) -> None:
        proc = self.procs[name]
        if proc.poll() is None:
            os.killpg(proc.pid, sig)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)
