"""Configuration from the environment, read once per process.

| variable               | unset means                                              |
|------------------------|----------------------------------------------------------|
| MESHRAG_HOME           | the user's data directory (platformdirs)                 |
| MESHRAG_DATABASE_URL   | SQLite at $MESHRAG_HOME/meshrag.db                       |
| MESHRAG_BLOB_URL       | a local directory $MESHRAG_HOME/blobs (``s3://…`` for S3)  |
| MESHRAG_BROKER_URL     | embedded mode: jobs run in-process, no services          |
| MESHRAG_RESULT_BACKEND | the broker URL (chords need a result backend)            |
| MESHRAG_MAX_POINTS     | 2,000,000 points per prompt                              |
| MESHRAG_MAX_PROMPT_MB  | 512 MiB per prompt file                                  |
| MESHRAG_MAX_ATTEMPTS   | 3 deliveries of a job's plan (or of a part's generation)  |
|                        | before it fails: a message that kills its worker stops   |
| MESHRAG_STALE_AFTER_S  | 3600: a running job without progress this long is reaped |
| MESHRAG_PART_LEASE_S   | 60: a claimed part whose worker stopped renewing its     |
|                        | claim this long is taken over by another worker          |
| MESHRAG_CROSS_JOB      | 1 with a broker (0 embedded): a generation call takes    |
|                        | other jobs' waiting parts (same generator and config)    |
| MESHRAG_BATCH_FLUSH_MS | 50: how long a call that is not full waits, once, for    |
|                        | jobs that are still being planned                        |

MESHRAG_VISIBILITY_TIMEOUT_S (the broker's redelivery delay) is read by ``worker.app``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from schemas.errors import MeshragError

#: a prompt needs this many points (the default of ``worker.pipeline.io.CloudLimits``)
MIN_PROMPT_POINTS = 64


def _default_home() -> Path:
    from platformdirs import user_data_dir

    return Path(user_data_dir("meshrag", appauthor=False))


#: the longest stale time a reaper takes (about 31 years; a datetime cannot go much further)
MAX_STALE_AFTER_S = 1e9
#: how long an asset delete with ``cancel`` waits for its jobs to stop, by default
DELETE_WAIT_S = 60.0


def check_database_url(url: str) -> None:
    """ConfigError naming ``MESHRAG_DATABASE_URL`` unless ``url`` is a SQLAlchemy URL
    whose dialect and driver this install has, naming a database (a SQLite URL with no
    file would be an in-memory database: everything lost at exit)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        parsed = make_url(url)
        dialect = parsed.get_dialect()
    except (ArgumentError, NoSuchModuleError, ValueError) as exc:
        raise ConfigError(f"MESHRAG_DATABASE_URL {url!r} is not a database URL: {exc}") from None
    try:
        dialect.import_dbapi()
    except ImportError as exc:
        raise ConfigError(
            f"MESHRAG_DATABASE_URL {url!r}: its driver is not installed ({exc}); use "
            "sqlite:///PATH or postgresql+psycopg://…"
        ) from None
    if parsed.get_backend_name() == "sqlite" and parsed.database in (None, "", ":memory:"):
        raise ConfigError(
            f"MESHRAG_DATABASE_URL {url!r} names no file (an in-memory database loses "
            "everything when the process ends); use sqlite:///PATH"
        )


class ConfigError(MeshragError, ValueError):
    """A ``MESHRAG_*`` environment variable that cannot be used; the message names it.
    A deliberate error like the others (code ``internal``: for a web backend, a 500 its
    operators must fix), and a ValueError, as it always was."""


def _number(env: dict[str, str], name: str, default: float, kind: type = float) -> float:
    """The variable ``name`` as a finite number (``kind`` int: a whole one), or ``default``."""
    raw = (env.get(name) or "").strip()
    if not raw:
        return default
    what = "a whole number" if kind is int else "a number"
    try:
        value = float(int(raw)) if kind is int else float(raw)
    except ValueError:
        raise ConfigError(f"{name} must be {what}, not {raw!r}") from None
    except OverflowError:
        raise ConfigError(f"{name} is too large: {raw[:20]}… ({len(raw)} digits)") from None
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, not {raw!r}")
    return value


def unusable_blob_store(exc: ValueError) -> ConfigError:
    """The ConfigError for a blob store URL (or S3 endpoint) that ``exc`` says is bad."""
    return ConfigError(f"MESHRAG_BLOB_URL / MESHRAG_S3_ENDPOINT_URL cannot be used: {exc}")


@dataclass(frozen=True)
class Settings:
    home: Path
    database_url: str
    blob_url: str
    broker_url: str | None
    result_backend: str | None
    max_points: int = 2_000_000
    max_prompt_bytes: int = 512 * 2**20
    max_attempts: int = 3
    stale_after_s: float = 3600.0
    part_lease_s: float = 60.0
    cross_job: bool | None = None
    batch_flush_s: float = 0.05

    @property
    def cross_job_batching(self) -> bool:
        """Whether generation batches take other jobs' parts (default: with a broker)."""
        return not self.embedded if self.cross_job is None else self.cross_job

    @property
    def embedded(self) -> bool:
        return self.broker_url is None

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> Settings:
        env = dict(os.environ if env is None else env)
        home = Path(env.get("MESHRAG_HOME") or _default_home()).expanduser()
        database_url = env.get("MESHRAG_DATABASE_URL") or f"sqlite:///{home / 'meshrag.db'}"
        blob_url = env.get("MESHRAG_BLOB_URL") or str(home / "blobs")
        broker_url = env.get("MESHRAG_BROKER_URL") or None
        result_backend = env.get("MESHRAG_RESULT_BACKEND") or broker_url
        max_points = int(_number(env, "MESHRAG_MAX_POINTS", 2_000_000, int))
        max_bytes = int(_number(env, "MESHRAG_MAX_PROMPT_MB", 512) * 2**20)
        max_attempts = int(_number(env, "MESHRAG_MAX_ATTEMPTS", 3, int))
        stale_after = _number(env, "MESHRAG_STALE_AFTER_S", 3600)
        lease = _number(env, "MESHRAG_PART_LEASE_S", 60)
        flush = _number(env, "MESHRAG_BATCH_FLUSH_MS", 50) / 1000.0
        for name, ok, rule in (
            ("MESHRAG_MAX_POINTS", max_points >= MIN_PROMPT_POINTS, f">= {MIN_PROMPT_POINTS}"),
            ("MESHRAG_MAX_PROMPT_MB", max_bytes > 0, "> 0"),
            ("MESHRAG_MAX_ATTEMPTS", max_attempts >= 1, ">= 1"),
            (
                "MESHRAG_STALE_AFTER_S",
                0 < stale_after <= MAX_STALE_AFTER_S,
                f"> 0 and <= {MAX_STALE_AFTER_S:.0e}",
            ),
            ("MESHRAG_PART_LEASE_S", lease > 0, "> 0"),
            ("MESHRAG_BATCH_FLUSH_MS", flush >= 0, ">= 0"),
        ):
            if not ok:
                raise ConfigError(f"{name} must be {rule}, not {env.get(name)!r}")
        from storage.blobs import ENDPOINT_ENV, check_blob_url

        try:
            check_blob_url(blob_url, env.get(ENDPOINT_ENV))
        except ValueError as exc:
            raise unusable_blob_store(exc) from None
        check_database_url(database_url)
        cross = (env.get("MESHRAG_CROSS_JOB") or "").strip().lower()
        if cross not in ("", "0", "1", "true", "false", "yes", "no"):
            raise ConfigError(f"MESHRAG_CROSS_JOB must be 0 or 1, not {cross!r}")
        return cls(
            home=home,
            database_url=database_url,
            blob_url=blob_url,
            broker_url=broker_url,
            result_backend=result_backend,
            max_points=max_points,
            max_prompt_bytes=max_bytes,
            max_attempts=max_attempts,
            stale_after_s=stale_after,
            part_lease_s=lease,
            cross_job=None if not cross else cross in ("1", "true", "yes"),
            batch_flush_s=flush,
        )
