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
        except ValueError as exc:
            raise ValueError(
                "MESHRAG_MAX_POINTS / MESHRAG_MAX_PROMPT_MB / MESHRAG_MAX_ATTEMPTS / "
                f"MESHRAG_STALE_AFTER_S must be numbers: {exc}"
            ) from None
        if max_attempts < 1 or stale_after <= 0:
            raise ValueError("MESHRAG_MAX_ATTEMPTS must be >= 1 and MESHRAG_STALE_AFTER_S > 0")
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
        )
