"""Job events: a job's changes of state, stage and progress, as they happen.

The database is the record: a watcher reads the job's status from it, never from a
message. Events only say "look again". Every commit that changes a job's row
(:meth:`storage.db.Database.on_commit`) rings

* the :data:`BELL` of this process: an embedded job runs on a thread of the process that
  submitted it, so its watchers there wake at once;
* with a Redis broker, a ``PUBLISH`` of the job's id on ``meshrag:jobs:<db>`` (the broker's
  database number: :func:`channel`), sent
  by a thread of the committing process (a commit never waits on Redis), so watchers in
  other processes (a web backend, the CLI) wake as soon as a worker commits. Each process
  with watchers holds one subscription (:class:`Listener`, a thread), which rings the
  process's bell: one Redis connection per process however many watchers it has.

:func:`watch` reads the status when woken, and every ``poll`` seconds whatever happens: a
message lost (Redis restarting, a broker that is not Redis, embedded jobs of another
process) delays an event by at most ``poll``, and loses nothing.

A web backend that pushes events to many browsers can subscribe once to that channel
itself: each message's data is a job id (ASCII), and ``Client.status`` reads the rest.
"""

from __future__ import annotations

import atexit
import logging
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar, cast

from schemas.errors import Unavailable
from schemas.jobs import JobStatus
from worker.processes import ProcessThread

log = logging.getLogger("meshrag.events")

#: every changed job's id is published on ``meshrag:jobs:<the broker's database>``
CHANNEL_PREFIX = "meshrag:jobs"
#: after a failed publish or subscribe, seconds before this process tries again
BACKOFF_S = 1.0
#: a Redis connect, command or reply that takes longer fails
REDIS_TIMEOUT_S = 1.0
#: a subscription idle this long is pinged (a half-open connection is found and replaced)
HEALTH_CHECK_S = 10.0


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

    def ring_all(self) -> None:
        """Wake every watcher (messages may have been missed: look again)."""
        with self._lock:
            for watchers in self._watchers.values():
                for woken in watchers:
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


#: Celery's ``ssl_cert_reqs`` values, as redis-py spells them
_CERT_REQS = {"CERT_NONE": "none", "CERT_OPTIONAL": "optional", "CERT_REQUIRED": "required"}


def redis_url(broker_url: str | None) -> str | None:
    """The URL redis-py opens for this broker, or None when events do not go through it
    (no broker, or not Redis: memory, AMQP, Sentinel). Celery's ``redis+socket:///path``
    is redis-py's ``unix:///path``; kombu's ``virtual_host`` query (a socket broker's
    database) becomes ``db``, and ``ssl_cert_reqs=CERT_REQUIRED`` redis-py's
    ``required``."""
    from urllib.parse import parse_qsl, urlencode, urlsplit

    if not broker_url:
        return None
    parts = urlsplit(str(broker_url))
    if parts.scheme not in ("redis", "rediss", "redis+socket"):
        return None
    query = []
    for key, value in parse_qsl(parts.query, keep_blank_values=True):
        if key == "virtual_host":
            key, value = "db", value.strip("/")
        elif key == "ssl_cert_reqs":
            value = _CERT_REQS.get(value, value)
        query.append((key, value))
    scheme = "unix" if parts.scheme == "redis+socket" else parts.scheme
    tail = f"?{urlencode(query)}" if query else ""
    return f"{scheme}://{parts.netloc}{parts.path}{tail}"  # urlunsplit drops an empty host


def channel(url: str) -> str:
    """The channel of a Redis URL's database: ``meshrag:jobs:<db>``. Pub/sub ignores the
    database a client selected, so deployments that share one Redis server on different
    databases (staging on 1, production on 0) would otherwise hear each other's jobs."""
    from urllib.parse import parse_qs, urlsplit

    parts = urlsplit(url)
    db = parse_qs(parts.query).get("db", [""])[0]
    if not db and parts.scheme in ("redis", "rediss"):
        db = parts.path.strip("/")
    return f"{CHANNEL_PREFIX}:{db or 0}"


def _redis(url: str, role: str) -> Any:
    """A client whose connections are named ``meshrag-events-<role>:<pid>`` (CLIENT LIST)."""
    import redis

    return redis.Redis.from_url(
        url,
        socket_timeout=REDIS_TIMEOUT_S,
        socket_connect_timeout=REDIS_TIMEOUT_S,
        health_check_interval=HEALTH_CHECK_S,
        socket_keepalive=True,
        client_name=f"meshrag-events-{role}:{os.getpid()}",
    )


class _Warnings:
    """A warning at most once a minute (a Redis that is away would log at every try)."""

    def __init__(self) -> None:
        self._at: float | None = None

    def __call__(self, what: str, exc: BaseException) -> None:
        now = time.monotonic()
        if self._at is None or now - self._at >= 60.0:
            self._at = now
            log.warning(
                "%s (%s: %s); watchers poll the database until Redis answers",
                what,
                type(exc).__name__,
                exc,
            )


class Publisher(ProcessThread):
    """Publishes changed jobs' ids on :func:`channel` from a thread: the committing thread
    only queues them. Never raises; while Redis is away (a failed publish), ids are
    dropped for :data:`BACKOFF_S` and watchers wait for their next poll."""

    name = "meshrag-events-publish"

    def __init__(self, url: str, clock: Callable[[], float] = time.monotonic) -> None:
        import redis  # noqa: F401  # now: imported first at exit (a flush), it cannot load

        super().__init__()
        self.url = url
        self.channel = channel(url)
        self.clock = clock
        self._skip_until = 0.0
        self._warn = _Warnings()

    def reset(self) -> None:
        super().reset()
        #: ids to publish, or an Event to set once what came before it is sent (flush)
        self._queue: queue.SimpleQueue[frozenset[uuid.UUID] | threading.Event] = queue.SimpleQueue()
        self._client: Any = None

    def __call__(self, job_ids: Iterable[uuid.UUID]) -> None:
        self.start()
        self._queue.put(frozenset(job_ids))

    def flush(self, timeout: float) -> bool:
        """Wait, at most ``timeout`` seconds, until what this process queued is sent (at
        its exit: a process that ends right after its commit would lose its events);
        whether it was."""
        if self.pid != os.getpid():
            return True  # nothing queued in this process
        done = threading.Event()
        self._queue.put(done)
        return done.wait(timeout)

    def send(self, job_ids: Iterable[uuid.UUID]) -> bool:
        """Publish each id now; whether they were published."""
        now = self.clock()
        if now < self._skip_until:
            return False
        try:
            if self._client is None:
                self._client = _redis(self.url, "publish")
            pipe = self._client.pipeline(transaction=False)
            for job_id in job_ids:
                pipe.publish(self.channel, str(job_id))
            pipe.execute()
            return True
        except Exception as exc:
            self._skip_until = now + BACKOFF_S
            self._warn("could not publish job events", exc)
            return False

    def _run(self) -> None:
        while True:
            ids: set[uuid.UUID] = set()
            flushed: list[threading.Event] = []
            item = self._queue.get()
            while True:  # what queued up meanwhile goes in the same round trip
                if isinstance(item, threading.Event):
                    flushed.append(item)
                else:
                    ids |= item
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if ids:
                self.send(ids)
            for done in flushed:
                done.set()


class Listener(ProcessThread):
    """This process's one subscription to :func:`channel`: a thread that rings
    :data:`BELL` for each job a message names. A lost connection is subscribed again at
    once, then every :data:`BACKOFF_S` while that fails; every watcher is woken then."""

    name = "meshrag-events-listen"

    def __init__(self, url: str, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.url = url
        self.channel = channel(url)
        self.clock = clock
        self._warn = _Warnings()

    def reset(self) -> None:
        super().reset()
        self._subscribed = threading.Event()
        self._tried = threading.Event()  # set once the first subscribe succeeded or failed

    def ready(self) -> bool:
        """Start listening if this process does not yet; whether it is subscribed now. The
        first call waits for the first subscribe (at most about REDIS_TIMEOUT_S), so that a
        watcher reads the job's status only once changes to it would be heard."""
        self.start()
        self._tried.wait(3 * REDIS_TIMEOUT_S)
        return self._subscribed.is_set()

    def _run(self) -> None:
        failures = 0  # in a row: a lost connection is retried at once, then every BACKOFF_S
        while True:
            pubsub = None
            try:
                pubsub = _redis(self.url, "listen").pubsub()
                pubsub.subscribe(self.channel)
                while True:  # the subscribe's own reply: from here on, nothing is missed
                    reply = pubsub.get_message(timeout=REDIS_TIMEOUT_S)
                    if reply is None:
                        raise TimeoutError("Redis did not confirm the subscription")
                    if reply["type"] == "subscribe":
                        break
                self._subscribed.set()
                self._tried.set()
                failures = 0
                BELL.ring_all()  # changes while unsubscribed were not heard: look again
                self.listen(pubsub)
            except Exception as exc:
                self._subscribed.clear()
                self._tried.set()
                failures += 1
                if failures > 1:
                    self._warn("the job events subscription failed", exc)
            finally:
                if pubsub is not None:
                    try:
                        pubsub.close()
                    except Exception:  # a connection already gone
                        log.debug("closing the subscription failed", exc_info=True)
            BELL.ring_all()  # they poll until the next subscribe
            if failures > 1:
                time.sleep(BACKOFF_S)

    def listen(self, pubsub: Any) -> None:
        """Ring :data:`BELL` for each message until the connection fails (raises). An
        idle connection is pinged every HEALTH_CHECK_S (redis-py sends the PING, and
        counts the PONGs still owed); one whose PONG is owed for 2 × HEALTH_CHECK_S is
        taken for dead (a half-open connection: a NAT that forgot it, a failover without
        a reset), not listened to for the quarter of an hour TCP takes to say so."""
        owed_since: float | None = None
        while True:
            message = pubsub.get_message(timeout=HEALTH_CHECK_S / 2)
            if message is not None and message["type"] == "message":
                job_id = _job_id(message["data"])
                if job_id is not None:
                    BELL.ring([job_id])
            now = self.clock()
            if getattr(pubsub, "health_check_response_counter", 0) <= 0:
                owed_since = None
            elif owed_since is None:
                owed_since = now
            elif now - owed_since > 2 * HEALTH_CHECK_S:
                raise ConnectionError(f"Redis did not answer a ping for {now - owed_since:.0f} s")


def _job_id(data: Any) -> uuid.UUID | None:
    """The job id a message's data names; None for anything else on the channel."""
    try:
        return uuid.UUID(data.decode() if isinstance(data, bytes) else str(data))
    except (ValueError, UnicodeDecodeError):
        log.debug("ignored a job events message: %r", data)
        return None


#: this process's publishers and listeners, one of each per Redis URL (however many
#: Clients and Databases it makes: a web app that makes a Client per request)
_SHARED: dict[tuple[type[ProcessThread], str], ProcessThread] = {}
_SHARED_LOCK = threading.Lock()
T = TypeVar("T", Publisher, Listener)


def _shared(kind: type[T], url: str) -> T:
    with _SHARED_LOCK:
        if (kind, url) not in _SHARED:
            _SHARED[kind, url] = kind(url)
        return cast(T, _SHARED[kind, url])


def publisher(url: str) -> Publisher:
    return _shared(Publisher, url)


def listener(url: str) -> Listener:
    return _shared(Listener, url)


def _after_fork() -> None:
    """In a forked child: no watchers yet, and a fresh lock (a parent's thread may have
    held it at the fork). Each publisher and listener resets itself
    (:class:`worker.processes.ProcessThread`) and starts its thread again on first use."""
    global _SHARED_LOCK
    BELL.reset()
    _SHARED_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork)


def flush(timeout: float = 0.5) -> None:
    """Send what this process's publishers queued, waiting at most ``timeout`` seconds in
    all (called at exit, and by Celery when a worker process shuts down)."""
    deadline = time.monotonic() + timeout
    for pub in [d for d in list(_SHARED.values()) if isinstance(d, Publisher)]:
        pub.flush(max(0.0, deadline - time.monotonic()))


atexit.register(flush)


def install(db: Any, broker_url: str | None) -> None:
    """Make ``db``'s commits ring :data:`BELL`, and publish on a Redis broker."""
    db.on_commit(BELL.ring)
    url = redis_url(broker_url)
    if url is not None:
        db.on_commit(publisher(url))


@contextmanager
def waker(job_id: uuid.UUID, broker_url: str | None) -> Iterator[Callable[[float], None]]:
    """``wake(seconds)``: return when ``job_id`` may have changed, or after ``seconds``.

    Waits on this process's :data:`BELL`, which an embedded job's commits ring, and, with
    a Redis broker, this process's :class:`Listener` (started and subscribed here, before
    the caller's first read; if Redis does not answer, the caller polls)."""
    with BELL.listen(job_id) as rung:
        url = redis_url(broker_url)
        if url is not None:
            listener(url).ready()

        def wake(seconds: float) -> None:
            rung.wait(seconds)
            rung.clear()

        yield wake


def _news(a: JobStatus, b: JobStatus | None) -> bool:
    return b is None or (a.state, a.stage, a.progress) != (b.state, b.stage, b.progress)


def watch(
    job_id: uuid.UUID,
    read: Callable[[], JobStatus],
    wake: Callable[[float], None],
    *,
    timeout: float,
    poll: float,
    since: float | None = None,
) -> Iterator[JobStatus]:
    """Job ``job_id``'s status as ``read()`` gives it: first as it stands, then at each
    change of state, stage or progress, ending with a finished one. ``wake(s)`` returns
    when the job may have changed or after ``s`` seconds; it is called at most ``poll``
    seconds apart.

    TimeoutError when ``timeout`` passes before the job finishes. A database that stops
    answering meanwhile (``read`` raises Unavailable: a restart, a failover) is asked
    again every ``poll`` seconds (at least 0.5) until ``timeout``: the job runs on.
    Unavailable if it is still away then."""
    deadline = (time.monotonic() if since is None else since) + timeout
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
            time.sleep(min(max(poll, 0.5), max(0.0, deadline - time.monotonic())))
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
