"""Service settings, read from the environment (``LIFTMON_*``) by :func:`get_settings`.

Nothing here runs at import time: the app factory, the worker and the CLI each build a
:class:`Settings` when they start, so tests can pass their own.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Configuration of the API, the workers and the reconciler."""

    model_config = SettingsConfigDict(env_prefix="LIFTMON_", extra="ignore")

    data_dir: Path = Field(Path("data"), description="Raw trip files, the SQLite database and the SQLite queue live here.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default sqlite:///<data_dir>/liftmon.db.")
    redis_url: str | None = Field(None, description="When set, jobs are dispatched through RedisHuey instead of SqliteHuey.")
    queue_name: str = "liftmon"

    max_upload_bytes: int = Field(64 * 1024 * 1024, gt=0, description="Trip uploads larger than this get 413.")
    job_lease_s: float = Field(60.0, gt=0, description="A running job whose lease is older than this is re-dispatched.")
    job_timeout_s: float = Field(900.0, gt=0, description="A job still running after this stops renewing "
                                 "its lease, so a hung analysis is retried elsewhere and finally failed.")
    job_max_attempts: int = Field(3, ge=1, description="Claims of a job before it is marked failed.")
    reconcile_interval_s: float = Field(15.0, gt=0)
    queued_redispatch_s: float = Field(30.0, gt=0, description="A queued job not claimed within this is dispatched again.")
    orphan_age_s: float = Field(3600.0, gt=0, description="A raw trip file no trip row refers to, or an upload's "
                                "temp file, older than this is removed (a crash between writing and committing).")
    orphan_sweep_interval_s: float = Field(600.0, gt=0, description="How often the reconciler looks for such files.")
    worker_threads: int = Field(1, ge=1, description="Jobs run concurrently inside one worker process.")
    workers: int = Field(2, ge=0, description="Worker processes started by `liftmon serve`.")
    api_processes: int = Field(1, ge=1, description="API server processes started by `liftmon serve`.")
    shutdown_timeout_s: float = Field(30.0, gt=0, description="On SIGTERM/SIGINT, `liftmon serve` and "
                                      "`liftmon worker` exit within this: running jobs finish or are handed "
                                      "back to the queue, then processes still alive are killed.")
    analysis: str | None = Field(
        None,
        description="'module:function' computing a trip analysis; default liftcore.analysis:analyse_trip.",
    )
    warmup: bool = Field(True, description="Workers compile/load the numba twin before taking work.")
    api_key_cache_ttl_s: float = Field(5.0, ge=0, description="An API process remembers a verified API key (and "
                                       "an installation an upload was checked against) for this long, so "
                                       "revoking a key takes effect within this time; 0 = look every "
                                       "request's key up in the database.")
    db_retry_after_s: int = Field(5, ge=1, description="Retry-After sent with 503 when the database is unreachable.")
    sqlite_busy_timeout_s: float = Field(15.0, ge=0)
    webhook_allow_private: bool = Field(False, description="Allow webhooks to loopback and private addresses "
                                        "(a receiver inside the plant network; tests).")
    webhook_timeout_s: float = Field(10.0, gt=0, description="Time a webhook receiver has to answer one delivery.")
    webhook_max_attempts: int = Field(12, ge=1, description="Attempts of one delivery before it is marked failed.")
    webhook_backoff_s: float = Field(5.0, gt=0, description="First retry delay of a failed delivery; doubles "
                                     "with each attempt (with jitter) up to webhook_backoff_max_s.")
    webhook_backoff_max_s: float = Field(3600.0, gt=0, description="Longest delay between two attempts.")
    webhook_poll_interval_s: float = Field(1.0, gt=0, description="How often each worker looks for due deliveries.")
    host: str = "127.0.0.1"
    port: int = 8000
    log_level: str = "info"

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return v.expanduser().resolve()

    @property
    def effective_database_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'liftmon.db'}"

    @property
    def trips_dir(self) -> Path:
        return self.data_dir / "trips"

    @property
    def tmp_dir(self) -> Path:
        return self.data_dir / "tmp"


def get_settings(**overrides) -> Settings:
    """Settings from the environment, with keyword overrides (used by tests and the CLI)."""
    return Settings(**overrides)
