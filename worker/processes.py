"""Which process runs an embedded job, and whether it still does.

Embedded mode runs a job on a thread of the process that submitted it. When that process
ends first (a web server's worker recycled, a script killed), nothing will ever run the
job; the job row records its runner so that this is seen at once, by a process on the same
machine, instead of after ``MESHRAG_STALE_AFTER_S``.

A runner is ``host:pid:pidns:start``: the host name, the process id, the PID namespace
(containers on one host have their own) and the process's start time in clock ticks since
boot (a pid reused by a later process, after a reboot say, is not mistaken for it). The
last two are empty where ``/proc`` is not there (macOS), and liveness is then ``kill(pid,
0)``.
"""

from __future__ import annotations

import os
import socket
import threading
import weakref
from functools import cache
from pathlib import Path

PROC = Path("/proc")


def _stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (which may hold spaces):
    state first, start time at index 19; None when /proc has no such entry, or does not
    show it to this user (``hidepid``: :func:`runner_alive` then asks the kernel)."""
    try:
        stat = (PROC / str(pid) / "stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = stat.rpartition(")")[2].split()
    return fields or None


def _ended(fields: list[str]) -> bool:
    """Whether a stat says the process has ended and only its exit status is left."""
    return fields[0] in ("Z", "X")


def _start_ticks(pid: int) -> str | None:
    """The process's start time (clock ticks since boot), None when it is not shown or
    has ended."""
    fields = _stat(pid)
    return None if fields is None or _ended(fields) else fields[19]


def _pid_namespace() -> str:
    try:
        return os.readlink(PROC / "self" / "ns" / "pid").removeprefix("pid:").strip("[]")
    except OSError:
        return ""


@cache
def _where() -> tuple[str, str]:
    return socket.gethostname(), _pid_namespace()


def this_host() -> str:
    """The host part of this process's runner."""
    return _where()[0]


def this_runner() -> str:
    """This process, as a job's runner (see the module docstring)."""
    host, namespace = _where()
    pid = os.getpid()
    start = _start_ticks(pid) if PROC.is_dir() else None
    return f"{host}:{pid}:{namespace}:{start or ''}"


def runner_alive(runner: str) -> bool | None:
    """Whether the process ``runner`` names still runs: None when this process cannot tell
    (another host or container, or a runner it cannot read)."""
    host, _, rest = runner.partition(":")
    pid_text, _, rest = rest.partition(":")
    namespace, _, start = rest.partition(":")
    if (host, namespace) != _where() or not pid_text.isdigit():
        return None
    pid = int(pid_text)
    if start:
        fields = _stat(pid)
        if fields is not None:  # another start time: the pid was reused
            return not _ended(fields) and fields[19] == start
        return None if _exists(pid) else False  # a process /proc hides from this user
    return _exists(pid)


def _exists(pid: int) -> bool:
    """Whether the kernel has a process ``pid`` (any user's, a zombie included)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


class ProcessThread:
    """One daemon thread per process (its ``_run``), started on first use (:meth:`start`).
    A forked child (Celery's prefork pool, gunicorn ``--preload``) has none of its
    parent's threads, and a lock its parent held at the fork stays held: each instance
    is :meth:`reset` in the child, and its thread starts again there on first use.
    Subclasses extend :meth:`reset` with their own state."""

    name = "meshrag"

    def __init__(self) -> None:
        self.reset()
        _THREADS.add(self)

    def reset(self) -> None:
        """A fresh state: at start, and in a forked child."""
        self._start_lock = threading.Lock()
        self.pid: int | None = None  # the process whose thread runs, once started

    def start(self) -> None:
        """Start the thread unless it runs in this process already."""
        with self._start_lock:
            if self.pid != os.getpid():
                threading.Thread(target=self._run, name=self.name, daemon=True).start()
                self.pid = os.getpid()

    def _run(self) -> None:
        raise NotImplementedError


_THREADS: weakref.WeakSet[ProcessThread] = weakref.WeakSet()


def _reset_after_fork() -> None:
    for thread in list(_THREADS):
        thread.reset()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)
