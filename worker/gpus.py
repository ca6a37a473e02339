"""One worker process per GPU: `meshrag worker --gpus 0,1` (or `--gpus auto`).

The parent never touches CUDA. For each device it starts a child ``meshrag worker`` pinned
by ``CUDA_VISIBLE_DEVICES`` (so the child sees its GPU as device 0), with concurrency 1 and
its own hostname (``gpu0@host``, …); each child's pool process builds its models once in
``worker_process_init`` (``MESHRAG_PRELOAD``). SIGTERM or SIGINT to the parent is passed on to
the children — Celery's warm shutdown: a task in hand finishes, or, with late acks, goes back
to the queue — and the parent exits when they have. A child that dies is started again,
at most ``max_restarts`` times a minute (then the parent gives up and stops the others).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field


def parse_gpus(spec: str, detect: Callable[[], int] | None = None) -> list[str]:
    """'0,1' -> ['0', '1']; 'auto' -> every device ``detect()`` counts (nvidia-smi)."""
    spec = spec.strip()
    if spec == "auto":
        n = (detect or count_gpus)()
        if n < 1:
            raise ValueError("--gpus auto: no NVIDIA GPU found (nvidia-smi lists none)")
        return [str(i) for i in range(n)]
    ids = [s.strip() for s in spec.split(",") if s.strip()]
    if not ids or any(not i.isdigit() for i in ids):
        raise ValueError(f"--gpus takes device numbers like 0,1 or 'auto', got {spec!r}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"--gpus names a device twice: {spec!r}")
    return ids


def count_gpus() -> int:
    """Devices ``nvidia-smi -L`` lists (0 without the tool): no CUDA in this process."""
    if shutil.which("nvidia-smi") is None:
        return 0
    out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
    return sum(1 for line in out.stdout.splitlines() if line.startswith("GPU "))


def child_commands(
    gpus: Sequence[str], worker_argv: Sequence[str], env: dict[str, str]
) -> list[tuple[list[str], dict[str, str]]]:
    """(argv, env) per device: ``worker_argv`` plus a pinned device and its hostname."""
    out = []
    for gpu in gpus:
        child_env = {**env, "CUDA_VISIBLE_DEVICES": gpu}
        argv = [*worker_argv, "--concurrency", "1", "--hostname", f"gpu{gpu}@%h"]
        out.append((argv, child_env))
    return out


@dataclass
class Supervisor:
    """Runs the children, restarts the ones that die, forwards SIGTERM/SIGINT."""

    commands: list[tuple[list[str], dict[str, str]]]
    max_restarts: int = 5
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    restarts: list[list[float]] = field(default_factory=list)
    stopping: bool = False

    def start(self) -> None:
        self.procs = [subprocess.Popen(argv, env=env) for argv, env in self.commands]
        self.restarts = [[] for _ in self.commands]

    def stop(self, sig: int = signal.SIGTERM) -> None:
        self.stopping = True
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(sig)

    def step(self) -> bool:
        """Restart dead children (unless stopping); False when the supervisor is done."""
        alive = False
        for n, p in enumerate(self.procs):
            if p.poll() is None:
                alive = True
                continue
            if self.stopping:
                continue
            now = time.monotonic()
            recent = [t for t in self.restarts[n] if now - t < 60.0]
            if len(recent) >= self.max_restarts:
                print(
                    f"meshrag: the worker for GPU {self.commands[n][1].get('CUDA_VISIBLE_DEVICES')}"
                    f" died {len(recent)} times in a minute; stopping",
                    file=sys.stderr,
                )
                self.stop()
                continue
            self.restarts[n] = [*recent, now]
            argv, env = self.commands[n]
            self.procs[n] = subprocess.Popen(argv, env=env)
            alive = True
        return alive

    def run(self, poll: float = 0.5) -> int:
        self.start()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda s, _f: self.stop(s))
        while self.step():
            time.sleep(poll)
        codes = [p.wait() for p in self.procs]
        return 0 if self.stopping or all(c == 0 for c in codes) else 1


def run_gpu_workers(gpus: Sequence[str], worker_argv: Sequence[str]) -> int:
    """Supervise one child worker per GPU until SIGTERM/SIGINT."""
    env = {k: v for k, v in os.environ.items() if k != "CUDA_VISIBLE_DEVICES"}
    return Supervisor(child_commands(gpus, worker_argv, env)).run()
