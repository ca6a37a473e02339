"""A bare Celery chord with meshrag's job shape and settings, doing no work.

plan [bench_front] → chord(gen × batches [bench_gpu]) → fin [bench_finalize]. The same
serializer, acks, prefetch and result backend as ``worker.app``: what queueing alone costs.
"""

from __future__ import annotations

import os
import time

from celery import Celery, chord


def chord_app(name: str) -> Celery:
    """A Celery app with meshrag's settings (``worker.app``) whose tasks ``<name>.plan``,
    ``<name>.gen`` and ``<name>.fin`` go to the queues ``<queue>_front``, ``_gpu`` and
    ``_finalize`` (queue: ``bench`` for the bare chord, ``name`` otherwise)."""
    broker = os.environ["BENCH_BROKER_URL"]
    queue = "bench" if name == "bare" else name
    celery_app = Celery(name, broker=broker, backend=broker)
    celery_app.conf.update(
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        broker_transport_options={"visibility_timeout": 7200},
        task_routes={
            f"{name}.plan": {"queue": f"{queue}_front"},
            f"{name}.gen": {"queue": f"{queue}_gpu"},
            f"{name}.fin": {"queue": f"{queue}_finalize"},
        },
        worker_hijack_root_logger=False,
    )
    return celery_app


app = chord_app("bare")


@app.task(name="bare.plan")
def plan(run: str, batches: int) -> dict[str, object]:
    chord([gen.si(run, b) for b in range(batches)])(fin.si(run))
    return {"run": run, "batches": batches}


@app.task(name="bare.gen")
def gen(run: str, batch: int) -> dict[str, object]:
    return {"run": run, "batch": batch, "status": "done", "parts": []}


@app.task(name="bare.fin")
def fin(run: str) -> dict[str, object]:
    app.backend.client.set(f"bare:done:{run}", repr(time.time()), ex=3600)
    return {"run": run, "status": "succeeded"}
