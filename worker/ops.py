"""Operating the service: health checks and Prometheus metrics.

``health`` answers "can this deployment take jobs?": the database answers, the blob store
takes and returns a blob, and in distributed mode the broker answers and a worker serves
each queue. ``metrics_text`` is the Prometheus text format: jobs by state, queue depth per
queue, and per-stage mean compute seconds of the jobs finished in the last hour.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger("meshrag.ops")

QUEUES = ("front", "gpu", "finalize")
# Celery's Redis transport keeps one list per priority step: "gpu" (priority 0),
# "gpu\x06\x161", …, "gpu\x06\x169" (the broker's priority_steps, worker.app)
_PRIORITY_SEP = "\x06\x16"
PRIORITY_STEPS = tuple(range(10))


def priority_lists(queue: str) -> list[str]:
    """The Redis lists that hold ``queue``'s messages, one per priority step."""
    return [queue if p == 0 else f"{queue}{_PRIORITY_SEP}{p}" for p in PRIORITY_STEPS]


def _check(name: str, fn: Callable[[], Any]) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        detail = fn()
        return {
            "name": name,
            "ok": True,
            "ms": round(1000 * (time.perf_counter() - t0), 1),
            "detail": detail,
        }
    except Exception as exc:
        return {"name": name, "ok": False, "error": f"{type(exc).__name__}: {exc}"}


def queue_depths(broker_url: str, queues: tuple[str, ...] = QUEUES) -> dict[str, int]:
    """Messages waiting per queue on a Redis broker (all priority steps summed), not those
    a worker holds; 0 for a queue Redis does not hold (it drops an empty queue's lists)."""
    import redis

    r = redis.Redis.from_url(broker_url, socket_timeout=3)
    # the lists' names are known: LLEN each, in one round trip (a SCAN for them walks the
    # whole database, which the result keys fill: seconds after a day of traffic)
    pipe = r.pipeline(transaction=False)
    for q in queues:
        for name in priority_lists(q):
            pipe.llen(name)
    lengths = iter(pipe.execute())
    return {q: int(sum(next(lengths) for _ in PRIORITY_STEPS)) for q in queues}


def health(rt: Any, *, timeout: float = 3.0) -> dict[str, Any]:
    """{"ok": bool, "checks": [{"name", "ok", "ms", "detail" | "error"}]}."""
    from sqlalchemy import text

    def database() -> str:
        with rt.db.engine.connect() as conn:
            conn.execute(text("select 1"))
        return rt.db.engine.dialect.name

    def blobs() -> str:
        ref = rt.blobs.put(b"meshrag health check\n", "text/plain")
        if rt.blobs.get(ref) != b"meshrag health check\n":
            raise RuntimeError("the blob read back differs")
        return rt.blobs.url

    checks = [_check("database", database), _check("blobs", blobs)]
    settings = rt.settings
    if not settings.embedded:

        def broker() -> dict[str, int]:
            return queue_depths(settings.broker_url)

        def workers() -> dict[str, list[str]]:
            from worker.app import make_app

            app = make_app(settings)
            replies = app.control.inspect(timeout=timeout).active_queues() or {}
            serving: dict[str, list[str]] = {q: [] for q in QUEUES}
            for worker, queues in replies.items():
                for q in queues:
                    serving.setdefault(q["name"], []).append(worker)
            missing = [q for q in QUEUES if not serving.get(q)]
            if missing:
                raise RuntimeError(f"no worker serves queue(s) {', '.join(missing)}")
            return serving

        checks += [_check("broker", broker), _check("workers", workers)]
    return {"ok": all(c["ok"] for c in checks), "checks": checks}


def metrics_text(rt: Any, window_s: float = 3600.0) -> str:
    """Prometheus text exposition of the service's state."""
    from datetime import timedelta

    from sqlalchemy import func, select

    from storage.models import Job, utcnow

    lines = [
        "# HELP meshrag_jobs Jobs by state.",
        "# TYPE meshrag_jobs gauge",
    ]
    with rt.db.session() as s:
        counts = dict(s.execute(select(Job.status, func.count()).group_by(Job.status)).all())
        since = utcnow() - timedelta(seconds=window_s)
        recent = s.execute(
            select(Job.stage_seconds).where(Job.finished_at >= since, Job.status == "succeeded")
        ).all()
    for state in ("queued", "running", "succeeded", "failed", "canceled"):
        lines.append(f'meshrag_jobs{{state="{state}"}} {int(counts.get(state, 0))}')
    sums: dict[str, float] = {}
    counts_per_stage: dict[str, int] = {}  # jobs that ran the stage (not every job aligns)
    for (stages,) in recent:
        for stage, seconds in (stages or {}).items():
            sums[stage] = sums.get(stage, 0.0) + float(seconds)
            counts_per_stage[stage] = counts_per_stage.get(stage, 0) + 1
    # Over a sliding window, so gauges (they fall as jobs age out of it), not a summary,
    # whose _sum and _count Prometheus takes for counters that never fall.
    lines += [
        "# HELP meshrag_stage_seconds_mean Mean compute seconds per stage, over the jobs that "
        f"ran it and succeeded in the last {window_s:.0f} s.",
        "# TYPE meshrag_stage_seconds_mean gauge",
    ]
    for stage, total in sorted(sums.items()):
        mean = total / counts_per_stage[stage]
        lines.append(f'meshrag_stage_seconds_mean{{stage="{stage}"}} {mean:.6f}')
    lines += [
        "# HELP meshrag_stage_jobs Jobs that ran the stage and succeeded in the last "
        f"{window_s:.0f} s.",
        "# TYPE meshrag_stage_jobs gauge",
    ]
    for stage in sorted(sums):
        lines.append(f'meshrag_stage_jobs{{stage="{stage}"}} {counts_per_stage[stage]}')
    if not rt.settings.embedded:
        lines += [
            "# HELP meshrag_queue_depth Messages waiting per queue.",
            "# TYPE meshrag_queue_depth gauge",
        ]
        try:
            depths = queue_depths(rt.settings.broker_url)
        except Exception:  # the broker is down: say so as a metric, not as an error page
            depths = None
        for q, n in (depths or {}).items():
            lines.append(f'meshrag_queue_depth{{queue="{q}"}} {n}')
        lines += [
            "# HELP meshrag_broker_up Whether the broker answered (1) or not (0).",
            "# TYPE meshrag_broker_up gauge",
            f"meshrag_broker_up {0 if depths is None else 1}",
        ]
    return "\n".join(lines) + "\n"


def metrics_server(rt: Any, port: int, host: str = "0.0.0.0") -> Any:
    """An HTTP server for ``/metrics`` (any query string, GET or HEAD), one thread per
    scrape; bound, not yet serving (``serve_forever``). A database that does not answer
    is a 503 naming it (the scrape fails visibly), not a dropped connection. Port 0 takes
    a free port (``server_address`` says which); OSError when the port is taken."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
    from urllib.parse import urlsplit

    class Handler(BaseHTTPRequestHandler):
        def _answer(self, with_body: bool) -> None:
            if urlsplit(self.path).path.rstrip("/") not in ("", "/metrics"):
                self.send_error(404)
                return
            try:
                body, status = metrics_text(rt).encode(), 200
            except Exception as exc:
                log.warning("metrics: %s: %s", type(exc).__name__, exc)
                body, status = f"metrics unavailable: {type(exc).__name__}\n".encode(), 503
            self.send_response(status)
            self.send_header("Content-Type", "text/plain; version=0.0.4")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            if with_body:
                self.wfile.write(body)

        def do_GET(self) -> None:
            self._answer(with_body=True)

        def do_HEAD(self) -> None:
            self._answer(with_body=False)

        def log_message(self, *args: Any) -> None:
            return

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    return server
