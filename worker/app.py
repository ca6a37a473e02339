"""The Celery app: queues, routing and the settings that make jobs safe to lose a worker.

Importing this module does not import the pipeline; tasks live in ``worker.tasks``.
"""

from __future__ import annotations

import math
import os
import uuid

from celery import Celery
from kombu import Queue

from worker.config import ConfigError, Settings
from worker.ops import PRIORITY_STEPS

QUEUES = ("front", "gpu", "finalize")
#: The longest a task may run; the broker's visibility timeout must stay above it, or a
#: slow task's message is redelivered to a second worker while the first still works.
TASK_TIME_LIMIT_S = 3600
VISIBILITY_TIMEOUT_S = 2 * TASK_TIME_LIMIT_S


def visibility_timeout_s() -> float:
    """``MESHRAG_VISIBILITY_TIMEOUT_S`` or 7200 s: how long the broker waits before it hands
    a message whose worker died (kill -9, lost machine) to another worker. Lower it only
    with tasks that are all shorter: a part already being generated is not generated twice
    (its claim holds a lease), but the task itself runs again."""
    raw = os.environ.get("MESHRAG_VISIBILITY_TIMEOUT_S")
    try:
        value = float(raw) if raw else float(VISIBILITY_TIMEOUT_S)
    except ValueError:
        raise ConfigError(f"MESHRAG_VISIBILITY_TIMEOUT_S must be a number, not {raw!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ConfigError(f"MESHRAG_VISIBILITY_TIMEOUT_S must be a number > 0, not {raw!r}")
    return value


#: seconds a broker or result-backend read may block before it fails
SOCKET_TIMEOUT_S = 10.0

TASK_PLAN = "meshrag.plan"
TASK_GENERATE = "meshrag.generate_parts"
TASK_FINALIZE = "meshrag.finalize"
TASK_ON_ERROR = "meshrag.on_chord_error"


def task_id(job_id: object, step: str) -> str:
    """A Celery task id that starts with the job's id (``<job>.<step>.<random>``), so the
    worker's own lines ("Task meshrag.plan[...] received", "... succeeded in 0.4s") and
    Flower can be searched by job; the random tail keeps a requeued job's tasks apart."""
    return f"{job_id}.{step}.{uuid.uuid4().hex[:12]}"


def make_app(settings: Settings | None = None) -> Celery:
    settings = settings or Settings.from_env()
    broker = settings.broker_url or "memory://"
    visibility = visibility_timeout_s()
    app = Celery(
        "meshrag", broker=broker, backend=settings.result_backend or None, include=["worker.tasks"]
    )
    app.conf.update(
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        result_accept_content=["json"],
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=TASK_TIME_LIMIT_S,
        task_soft_time_limit=TASK_TIME_LIMIT_S - 60,
        broker_transport_options={
            "visibility_timeout": visibility,
            # how often a worker looks for messages past the visibility timeout (kombu scans
            # only every `throttle`-th time: 1 makes the interval the period)
            "unacked_restore_interval": min(10.0, max(1.0, visibility / 2)),
            "unacked_restore_throttle": 1,
            "queue_order_strategy": "priority",
            "priority_steps": list(PRIORITY_STEPS),  # worker.ops counts these lists
            "socket_connect_timeout": 5,
            # a broker that accepts connections but never answers: fail within seconds
            # (`health`, submit) instead of waiting forever on a read
            "socket_timeout": SOCKET_TIMEOUT_S,
        },
        result_backend_transport_options={
            "visibility_timeout": visibility,
            "socket_connect_timeout": 5,
            "socket_timeout": SOCKET_TIMEOUT_S,
        },
        # A task's result that cannot be stored (Redis restarting) is retried, with backoff
        # (jittered, at most 5 s), for about a minute: else the task counts as failed and
        # its chord's error callback runs, though the work is done (the callback then
        # finalizes the job).
        result_backend_always_retry=True,
        result_backend_max_retries=30,
        result_backend_max_sleep_between_retries_ms=5000,
        result_expires=24 * 3600,
        task_queues=[Queue(q) for q in QUEUES],
        task_default_queue="front",
        task_routes={
            TASK_PLAN: {"queue": "front"},
            TASK_GENERATE: {"queue": "gpu"},
            TASK_FINALIZE: {"queue": "finalize"},
            TASK_ON_ERROR: {"queue": "finalize"},
        },
        task_track_started=False,
        worker_hijack_root_logger=False,
        broker_connection_retry_on_startup=True,
        # a web request that submits should learn within seconds that the broker is down
        task_publish_retry_policy={
            "max_retries": 3,
            "interval_start": 0,
            "interval_step": 0.5,
            "interval_max": 1,
        },
        # Task events (for Flower) cost a Redis publish per state change: opt in with
        # `meshrag worker --events` and MESHRAG_TASK_SENT_EVENTS=1 on the submitting side.
        task_send_sent_event=os.environ.get("MESHRAG_TASK_SENT_EVENTS") == "1",
    )
    return app


app = make_app()
