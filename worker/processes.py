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
from functools import cache
from pathlib import Path

PROC = Path("/proc")


def _start_ticks(pid: int) -> str | None:
    """The process's start time (``/proc/<pid>/stat`` field 22) or None when there is no
    such process, or it has ended and only its exit status is left (a zombie), or /proc
    does not show it to this user (``hidepid``: :func:`runner_alive` asks the kernel)."""
    try:
        stat = (PROC / str(pid) / "stat").read_text()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    fields = stat.rpartition(")")[2].split()  # after the command name, which may hold spaces
    if not fields or fields[0] in ("Z", "X"):
        return None
    return fields[19]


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
        ticks = _start_ticks(pid)
        if ticks is not None:
            return ticks == start  # another start time: the pid was reused
        if _exists(pid):  # a process /proc hides from this user (hidepid), or a zombie
            return None if not _zombie(pid) else False
        return False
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


def _zombie(pid: int) -> bool:
    """Whether ``pid`` has ended and only its exit status is left (readable /proc only)."""
    try:
        fields = (PROC / str(pid) / "stat").read_text().rpartition(")")[2].split()
    except OSError:
        return False
    return bool(fields) and fields[0] in ("Z", "X")
