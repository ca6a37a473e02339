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

import os
from dataclasses import dataclass
from pathlib import Path


def _default_home() -> Path:
    from platformdirs import user_data_dir

    return Path(user_data_dir("meshrag", appauthor=False))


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
        try:
            max_points = int(env.get("MESHRAG_MAX_POINTS") or 2_000_000)
            max_bytes = int(float(env.get("MESHRAG_MAX_PROMPT_MB") or 512) * 2**20)
            max_attempts = int(env.get("MESHRAG_MAX_ATTEMPTS") or 3)
            stale_after = float(env.get("MESHRAG_STALE_AFTER_S") or 3600)
            lease = float(env.get("MESHRAG_PART_LEASE_S") or 60)
            flush = float(env.get("MESHRAG_BATCH_FLUSH_MS") or 50) / 1000.0
        except ValueError as exc:
            raise ValueError(
                "MESHRAG_MAX_POINTS / MESHRAG_MAX_PROMPT_MB / MESHRAG_MAX_ATTEMPTS / "
                "MESHRAG_STALE_AFTER_S / MESHRAG_PART_LEASE_S / MESHRAG_BATCH_FLUSH_MS must be "
                f"numbers: {exc}"
            ) from None
        if max_attempts < 1 or stale_after <= 0 or lease <= 0 or flush < 0:
            raise ValueError(
                "MESHRAG_MAX_ATTEMPTS must be >= 1, MESHRAG_STALE_AFTER_S and "
                "MESHRAG_PART_LEASE_S > 0, MESHRAG_BATCH_FLUSH_MS >= 0"
            )
        cross = (env.get("MESHRAG_CROSS_JOB") or "").strip().lower()
        if cross not in ("", "0", "1", "true", "false", "yes", "no"):
            raise ValueError(f"MESHRAG_CROSS_JOB must be 0 or 1, not {cross!r}")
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
