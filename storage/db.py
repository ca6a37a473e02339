"""Engines, sessions and migrations for SQLite (embedded) and PostgreSQL (distributed)."""

from __future__ import annotations

import logging
import os
import time
import uuid
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, exc, make_url, text
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("meshrag.db")

MIGRATIONS = Path(__file__).parent / "migrations"
#: ``session.info`` key: the ids of the jobs whose rows this transaction changed
CHANGED_JOBS = "meshrag.changed_jobs"
#: called after a commit with the ids of the jobs it changed (see Database.on_commit)
JobListener = Callable[[frozenset[uuid.UUID]], None]
#: pg_advisory_lock key that serializes concurrent `upgrade head` from many workers.
_MIGRATION_LOCK = 0x6D65736872616701
#: A pooled connection idle longer than this is pinged before use (see ping_when_idle).
PING_AFTER_IDLE_S = 1.0


def _ping(dbapi_conn: Any) -> None:
    """One round trip on a raw DBAPI connection; raises if the server is gone."""
    cur = dbapi_conn.cursor()
    try:
        cur.execute("SELECT 1")
    finally:
        cur.close()
    dbapi_conn.rollback()  # the ping opened a transaction


def ping_when_idle(engine: Engine) -> None:
    """Check a pooled connection is alive before handing it out when it has been idle
    more than ``PING_AFTER_IDLE_S``; a dead one is replaced (the pool connects anew).

    SQLAlchemy's ``pool_pre_ping`` pings on every checkout: a round trip per transaction,
    a dozen per job (5 ms of its overhead, measured with ``benchmarks/job_profile.py``).
    A connection that answered a moment ago is taken on trust; if the server went away in
    that moment, the statement fails with an OperationalError, which the tasks retry
    (``worker.tasks.transient_errors``), and the pool drops that connection.
    """

    # only the driver's errors mean "gone"; anything else (a time limit raised in the
    # middle of the ping) propagates as itself
    dbapi_errors = engine.dialect.loaded_dbapi.Error

    @event.listens_for(engine, "checkin")
    def _checked_in(_dbapi_conn: Any, record: Any) -> None:
        record.info["idle_since"] = time.monotonic()

    @event.listens_for(engine, "checkout")
    def _checked_out(dbapi_conn: Any, record: Any, _proxy: Any) -> None:
        since = record.info.get("idle_since")
        if since is None or time.monotonic() - since <= PING_AFTER_IDLE_S:
            return  # just connected, or used a moment ago
        try:
            _ping(dbapi_conn)
        except dbapi_errors as err:  # the pool retries the checkout with a new connection
            raise exc.DisconnectionError(f"pooled connection is gone: {err}") from err


def make_engine(url: str) -> Engine:
    kwargs: dict[str, Any] = {"future": True}
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
    engine = create_engine(url, **kwargs)
    if not url.startswith("sqlite"):
        ping_when_idle(engine)
    if url.startswith("sqlite"):

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

    return engine


@contextmanager
def _sqlite_file_lock(url: str) -> Iterator[None]:
    """For a SQLite file, hold an exclusive lock on ``<file>.migrate.lock`` (POSIX
    ``flock``): processes opening a new database at once (a web server's workers) migrate
    it one after the other, and the later ones find it at head. Otherwise a no-op; on
    PostgreSQL an advisory lock does the same."""
    parsed = make_url(url)
    path = (parsed.database or "") if parsed.get_backend_name() == "sqlite" else ""
    try:
        import fcntl
    except ImportError:  # not POSIX: SQLite's own locking is all there is
        fcntl = None  # type: ignore[assignment]
    if not path or path == ":memory:" or fcntl is None:
        yield
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(f"{path}.migrate.lock", "a") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock.fileno(), fcntl.LOCK_UN)


#: every engine made in this process, for :func:`_drop_inherited_connections`
_ENGINES: weakref.WeakSet[Engine] = weakref.WeakSet()


def _drop_inherited_connections() -> None:
    """In a forked child: forget the pooled connections the parent opened (a SQLite or
    PostgreSQL connection must not be used by two processes), without closing them under
    the parent; the child opens its own on first use."""
    for engine in list(_ENGINES):
        engine.dispose(close=False)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_inherited_connections)


def job_changed(session: Session, job_id: uuid.UUID) -> None:
    """Note that this transaction changed job ``job_id``'s row: once it commits, the
    database's listeners hear of it (:meth:`Database.on_commit`)."""
    session.info.setdefault(CHANGED_JOBS, set()).add(job_id)


#: ``session.info`` key: the commit listeners of the Database that made the session
_LISTENERS = "meshrag.commit_listeners"


class _Session(Session):
    """The sessions a Database makes. Its commit events are registered once, on this
    class: a listener registered per Database (on its sessionmaker) would be held by
    SQLAlchemy's event registry for ever, and with it the Database, its engine and its
    pooled connections (a web app that makes a Client per request ran out of them)."""


@event.listens_for(_Session, "after_commit")
def _committed(session: Session) -> None:
    changed = session.info.pop(CHANGED_JOBS, None)
    if not changed:
        return
    ids = frozenset(changed)
    for listener in session.info.get(_LISTENERS, ()):
        try:
            listener(ids)
        except Exception:
            log.warning("a commit listener failed", exc_info=True)


@event.listens_for(_Session, "after_rollback")
def _rolled_back(session: Session) -> None:
    session.info.pop(CHANGED_JOBS, None)


class Database:
    """One engine and its session factory."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = make_engine(url)
        _ENGINES.add(self.engine)
        self._listeners: list[JobListener] = []
        # each session's info is a copy of this dict: it shares the one list
        self._sessions = sessionmaker(
            self.engine,
            class_=_Session,
            expire_on_commit=False,
            info={_LISTENERS: self._listeners},
        )

    def on_commit(self, listener: JobListener) -> None:
        """Call ``listener(job_ids)`` after each commit that changed jobs' rows (never for
        a rollback: nothing it names is visible then). It runs in the committing thread,
        outside the transaction; an exception it raises is logged, not raised (the commit
        stands)."""
        self._listeners.append(listener)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session in a transaction: committed on success, rolled back on error."""
        with self._sessions() as session, session.begin():
            yield session

    def migrate(self) -> None:
        """Bring the schema to the latest Alembic revision (safe to call from many workers)."""
        from alembic import command
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS))
        with _sqlite_file_lock(self.url), self.engine.connect() as conn:
            postgres = conn.dialect.name == "postgresql"
            if postgres:
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _MIGRATION_LOCK})
                conn.commit()
            try:
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, "head")
                conn.commit()
            finally:
                if postgres:
                    conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _MIGRATION_LOCK})
                    conn.commit()

    def dispose(self) -> None:
        self.engine.dispose()
