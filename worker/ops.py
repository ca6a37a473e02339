"""Operating the service: health checks and Prometheus metrics.

``health`` answers "can this deployment take jobs?": the database answers, the blob store
takes and returns a blob, and in distributed mode the broker answers and a worker serves
each queue. ``metrics_text`` is the Prometheus text format: jobs by state, queue depth per
queue, and per-stage compute seconds of the jobs finished in the last hour.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

QUEUES = ("front", "gpu", "finalize")
# Celery's Redis transport keeps one list per priority step: "gpu", "gpu\x06\x163", …
_PRIORITY_SEP = "\x06\x16"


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


def queue_depths(broker_url: str) -> dict[str, int]:
    """Messages waiting per queue on a Redis broker (all priority steps summed)."""
    import redis

    r = redis.Redis.from_url(broker_url, socket_timeout=3)
    out = {}
    for q in QUEUES:
        keys = [q, *(k.decode() for k in r.scan_iter(match=f"{q}{_PRIORITY_SEP}*"))]
        out[q] = int(sum(r.llen(k) for k in keys))
    return out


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
    lines += [
        "# HELP meshrag_stage_seconds Compute seconds per stage, jobs finished in the last "
        f"{window_s:.0f} s.",
        "# TYPE meshrag_stage_seconds summary",
    ]
    for stage, total in sorted(sums.items()):
        lines.append(f'meshrag_stage_seconds_sum{{stage="{stage}"}} {total:.6f}')
        lines.append(f'meshrag_stage_seconds_count{{stage="{stage}"}} {counts_per_stage[stage]}')
    if not rt.settings.embedded:
        lines += [
            "# HELP meshrag_queue_depth Messages waiting per queue.",
            "# TYPE meshrag_queue_depth gauge",
        ]
        try:
            for q, n in queue_depths(rt.settings.broker_url).items():
                lines.append(f'meshrag_queue_depth{{queue="{q}"}} {n}')
        except Exception:  # the broker is down: say so as a metric, not as an error page
            lines.append("meshrag_broker_up 0")
        else:
            lines.append("meshrag_broker_up 1")
    return "\n".join(lines) + "\n"


def serve_metrics(rt: Any, port: int, host: str = "0.0.0.0") -> None:  # pragma: no cover - loop
    """Serve ``/metrics`` until interrupted (stdlib HTTP server, one thread)."""
    from http.server import BaseHTTPRequestHandler, HTTPServer

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path.rstrip("/") not in ("", "/metrics"):
                self.send_error(404)
                return
            body = metrics_text(rt).encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/plain; version=0.0.4")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            return

    HTTPServer((host, port), Handler).serve_forever()
