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
        except ValueError as exc:
            raise ValueError(
                f"MESHRAG_MAX_POINTS / MESHRAG_MAX_PROMPT_MB must be numbers: {exc}"
            ) from None
        return cls(
            home=home,
            database_url=database_url,
            blob_url=blob_url,
            broker_url=broker_url,
            result_backend=result_backend,
            max_points=max_points,
            max_prompt_bytes=max_bytes,
        )
