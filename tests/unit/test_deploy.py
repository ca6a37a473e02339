"""compose.yaml agrees with the code: each worker's health check pings the node name the
worker takes, and every service runs a command that exists."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
from celery.utils.nodenames import host_format

from worker.cli import parser

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def services() -> dict[str, Any]:
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    return dict(compose["services"])


def _workers(services: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {n: s for n, s in services.items() if s.get("command", [])[:2] == ["meshrag", "worker"]}


def test_one_worker_service_per_queue(services: dict[str, Any]) -> None:
    queues = []
    for service in _workers(services).values():
        args = parser().parse_args(service["command"][1:])
        queues.append(args.queues)
    assert sorted(queues) == sorted(["front", "gpu", "finalize"])


def test_health_checks_ping_the_node_each_worker_takes(services: dict[str, Any]) -> None:
    container = "4f2a9c01be77"  # what $HOSTNAME and gethostname() are inside a container
    for name, service in _workers(services).items():
        args = parser().parse_args(service["command"][1:])
        assert args.hostname, f"{name}: without --hostname the node name has the worker's PID"
        node = host_format(args.hostname, host=container)
        check = service["healthcheck"]["test"]
        assert check[0] == "CMD-SHELL"
        # compose writes a literal $ as $$; the shell then expands $HOSTNAME
        argv = shlex.split(check[1].replace("$$HOSTNAME", container))
        assert argv[argv.index("-d") + 1] == node, name
