"""Job events: a job's changes of state, stage and progress, as they happen.

The database is the record: a watcher reads the job's status from it, never from a
message. Events only say "look again". Every commit that changes a job's row
(:meth:`storage.db.Database.on_commit`) rings

* the :data:`BELL` of this process: an embedded job runs on a thread of the process that
  submitted it, so its watchers there wake at once;
* with a Redis broker, a ``PUBLISH`` of the job's id on the channel :data:`CHANNEL`, so a
  watcher in another process (a web backend, the CLI) wakes as soon as a worker commits.

:func:`watch` reads the status when woken, and every ``poll`` seconds whatever happens: a
message lost (Redis restarting, a broker that is not Redis, embedded jobs of another
process) delays an event by at most ``poll``, and loses nothing.

A web backend that pushes events to many browsers can subscribe once to :data:`CHANNEL`
itself: each message's data is a job id (ASCII), and ``Client.status`` reads the rest.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from schemas.errors import Unavailable
from schemas.jobs import JobStatus

log = logging.getLogger("meshrag.events")

#: the Redis channel on which every changed job's id is published
CHANNEL = "meshrag:jobs"
#: after a failed publish, seconds during which this process does not try again (a Redis
#: restart must not add a connect timeout to each of a task's commits)
PUBLISH_BACKOFF_S = 5.0
#: a publish or subscribe that cannot connect gives up after this many seconds
REDIS_TIMEOUT_S = 1.0


class Bell:
    """Wakes this process's watchers of the jobs a commit changed."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start empty (in a forked child: the parent's watchers are not here, and its
        lock may have been held at the fork)."""
        self._lock = threading.Lock()
        self._watchers: dict[uuid.UUID, set[threading.Event]] = {}

    def ring(self, job_ids: Iterable[uuid.UUID]) -> None:
        with self._lock:
            for job_id in job_ids:
                for woken in self._watchers.get(job_id, ()):
                    woken.set()

    @contextmanager
    def listen(self, job_id: uuid.UUID) -> Iterator[threading.Event]:
        """An Event set whenever ``job_id`` changes while the block runs."""
        woken = threading.Event()
        with self._lock:
            self._watchers.setdefault(job_id, set()).add(woken)
        try:
            yield woken
        finally:
            with self._lock:
                watchers = self._watchers.get(job_id)
                if watchers is not None:
                    watchers.discard(woken)
                    if not watchers:
                        del self._watchers[job_id]


BELL = Bell()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=BELL.reset)


def publishes(broker_url: str | None) -> bool:
    """Whether events go through this broker: Redis (``redis://``, ``rediss://``)."""
    return bool(broker_url) and str(broker_url).split("://", 1)[0] in ("redis", "rediss")


class Publisher:
    """Publishes changed jobs' ids on :data:`CHANNEL`. Never raises: a failed publish
    (logged once a minute at most) only makes watchers wait for their next poll."""

    def __init__(self, url: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.url = url
        self.clock = clock
        self._redis: Any = None
        self._skip_until = 0.0
        self._warned_at: float | None = None

    def _client(self) -> Any:
        if self._redis is None:
            import redis

            self._redis = redis.Redis.from_url(
                self.url, socket_timeout=REDIS_TIMEOUT_S, socket_connect_timeout=REDIS_TIMEOUT_S
            )
        return self._redis

    def __call__(self, job_ids: Iterable[uuid.UUID]) -> bool:
        """Publish each id; whether it was published."""
        now = self.clock()
        if now < self._skip_until:
            return False
        try:
            pipe = self._client().pipeline(transaction=False)
            for job_id in job_ids:
                pipe.publish(CHANNEL, str(job_id))
            pipe.execute()
            return True
        except Exception as exc:
            self._skip_until = now + PUBLISH_BACKOFF_S
            if self._warned_at is None or now - self._warned_at >= 60.0:
                self._warned_at = now
                log.warning(
                    "could not publish job events (%s: %s); watchers poll the database "
                    "until the broker answers",
                    type(exc).__name__,
                    exc,
                )
            return False


def install(db: Any, broker_url: str | None) -> None:
    """Make ``db``'s commits ring :data:`BELL`, and publish on a Redis broker."""
    db.on_commit(BELL.ring)
    if publishes(broker_url):
        assert broker_url is not None
        db.on_commit(Publisher(broker_url))


class Subscription:
    """Messages on :data:`CHANNEL` naming one job, from Redis."""

    def __init__(self, url: str, job_id: uuid.UUID) -> None:
        import redis

        self.job = str(job_id).encode()
        self._pubsub: Any = redis.Redis.from_url(
            url, socket_timeout=None, socket_connect_timeout=REDIS_TIMEOUT_S
        ).pubsub(ignore_subscribe_messages=True)
        self._pubsub.subscribe(CHANNEL)

    def wait(self, timeout: float) -> bool:
        """Block until a message names the job (True) or ``timeout`` passes (False)."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            message = self._pubsub.get_message(timeout=left)
            if message is not None and message.get("data") == self.job:
                return True
        return False

    def close(self) -> None:
        try:
            self._pubsub.close()
        except Exception:  # closing a connection that is already gone
            log.debug("closing a subscription failed", exc_info=True)


@contextmanager
def waker(job_id: uuid.UUID, broker_url: str | None) -> Iterator[Callable[[float], None]]:
    """``wake(seconds)``: return when ``job_id`` changes, or after ``seconds``.

    With a Redis broker it listens on :data:`CHANNEL` (where the workers' commits are
    published); without one, to this process's :data:`BELL` (where an embedded job's
    commits ring). A subscription that fails, then or later, falls back to sleeping: the
    caller polls anyway."""
    subscription: Subscription | None = None
    if publishes(broker_url):
        assert broker_url is not None
        try:
            subscription = Subscription(broker_url, job_id)
        except Exception as exc:
            log.debug("could not subscribe to job events: %s; polling", exc)
    with BELL.listen(job_id) as rung:

        def wake(seconds: float) -> None:
            nonlocal subscription
            if subscription is not None:
                try:
                    subscription.wait(seconds)
                    return
                except Exception as exc:
                    log.debug("job events subscription lost: %s; polling", exc)
                    subscription.close()
                    subscription = None
            rung.wait(seconds)
            rung.clear()

        try:
            yield wake
        finally:
            if subscription is not None:
                subscription.close()


def _news(a: JobStatus, b: JobStatus | None) -> bool:
    return b is None or (a.state, a.stage, a.progress) != (b.state, b.stage, b.progress)


def watch(
    job_id: uuid.UUID,
    read: Callable[[], JobStatus],
    wake: Callable[[float], None],
    *,
    timeout: float,
    poll: float,
) -> Iterator[JobStatus]:
    """Job ``job_id``'s status as ``read()`` gives it: first as it stands, then at each
    change of state, stage or progress, ending with a finished one. ``wake(s)`` returns
    when the job may have changed or after ``s`` seconds; it is called at most ``poll``
    seconds apart.

    TimeoutError when ``timeout`` passes before the job finishes. A database that stops
    answering meanwhile (``read`` raises Unavailable: a restart, a failover) is asked
    again, at most every 0.5 s, until ``timeout``: the job runs on. Unavailable if it is
    still away then."""
    deadline = time.monotonic() + timeout
    last: JobStatus | None = None
    while True:
        try:
            st = read()
        except Unavailable as exc:
            if time.monotonic() > deadline:
                raise Unavailable(
                    f"could not read job {job_id}'s status for {timeout:g} s: {exc.message}",
                    job_id=job_id,
                ) from exc
            time.sleep(max(poll, 0.5))
            continue
        if _news(st, last):
            yield st
            last = st
        if st.state.finished:
            return
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"job {job_id} still {st.state} ({st.stage}) after {timeout}s")
        wake(min(poll, left))
