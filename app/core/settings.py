"""Service settings, read from the environment (``LIFTMON_*``) by :func:`get_settings`.

Nothing here runs at import time: the app factory, the worker and the CLI each build a
:class:`Settings` when they start, so tests can pass their own.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Literal

from pydantic import AwareDatetime, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Configuration of the API, the workers and the reconciler."""

    model_config = SettingsConfigDict(env_prefix="LIFTMON_", extra="ignore")

    data_dir: Path = Field(Path("data"), description="Raw trip files, the SQLite database and the SQLite queue live here.")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite at DATA_DIR/liftmon.db.")
    redis_url: str | None = Field(None, description="When set, jobs are dispatched through RedisHuey instead of SqliteHuey.")
    queue_name: str = Field("liftmon", description="Name of the job queue (SqliteHuey file / Redis keys).")

    storage_url: str | None = Field(None, description="Where raw trip files are stored: unset = DATA_DIR/trips "
                                    "(one host); s3://BUCKET/PREFIX = an S3-compatible object store (endpoint and "
                                    "credentials from AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY or "
                                    "a profile), so the API and the workers need share no disk.")
    s3_endpoint_url: str | None = Field(None, description="The object store's endpoint (e.g. http://minio:9000); "
                                        "default AWS_ENDPOINT_URL_S3 / AWS_ENDPOINT_URL, else AWS itself.")
    storage_retry_after_s: int = Field(5, ge=1, description="Retry-After sent with 503 when the object store is "
                                       "unreachable.")
    raw_retention_days: int = Field(90, ge=1, le=36500, description="Days a raw trip file is kept after its upload, "
                                    "for tenants without their own (PUT /api/v1/storage); then the retention sweep "
                                    "deletes it (its KPIs, profiles and alarms stay).")
    retention_sweep_interval_s: float = Field(3600.0, gt=0, description="How often each worker's reconciler runs "
                                              "the retention sweep.")
    max_upload_bytes: int = Field(64 * 1024 * 1024, gt=0, description="Trip uploads larger than this get 413.")
    job_lease_s: float = Field(60.0, gt=0, description="A running job whose lease is older than this is re-dispatched.")
    job_timeout_s: float = Field(900.0, gt=0, description="An analysis still running after this is stopped "
                                 "(its process gets SIGTERM, then SIGKILL after a grace) and the job is retried "
                                 "after a back-off, failed after job_max_attempts (without job_subprocess the "
                                 "worker stops renewing its lease instead).")
    job_memory_mb: int = Field(4096, ge=256, description="Address space (RLIMIT_AS) of the process an analysis "
                               "runs in; an analysis that needs more fails for good with that reason. A normal "
                               "analysis' process peaks at about 1 GB of address space (numba and numpy included).")
    job_subprocess: bool = Field(True, description="Run each analysis in a child process of the worker, held to "
                                 "job_memory_mb and killed at job_timeout_s; false runs it in the worker's own "
                                 "thread, unbounded (debugging).")
    job_max_attempts: int = Field(3, ge=1, description="Claims of a job before it is marked failed.")
    reconcile_interval_s: float = Field(15.0, gt=0, description="How often the reconciler looks for expired "
                                        "leases and unclaimed jobs.")
    queued_redispatch_s: float = Field(30.0, gt=0, description="A queued job not claimed within this is dispatched again.")
    orphan_age_s: float = Field(3600.0, gt=0, description="A raw trip file no trip row refers to, older than this, is "
                                "moved to the quarantine folder (`liftmon reingest` brings it back); an upload's temp "
                                "file older than this is removed (a crash between writing and committing).")
    orphan_sweep_interval_s: float = Field(600.0, gt=0, description="How often the reconciler looks for such files.")
    worker_threads: int = Field(1, ge=1, description="Jobs run concurrently inside one worker process.")
    workers: int = Field(2, ge=0, description="Worker processes started by `liftmon serve`.")
    api_processes: int = Field(1, ge=1, description="API server processes started by `liftmon serve`.")
    shutdown_timeout_s: float = Field(30.0, gt=0, description="On SIGTERM/SIGINT, `liftmon serve` and "
                                      "`liftmon worker` exit within this: running jobs finish or are handed "
                                      "back to the queue, then processes still alive are killed.")
    analysis: str | None = Field(
        None,
        description="'module:function' computing a trip analysis, called as function(log, config) with a "
                    "liftcore.analysis_config.AnalysisConfig; default liftcore.analysis:analyse_trip.",
    )
    warmup: bool = Field(True, description="Workers compile/load the numba twin before taking work.")
    api_key_cache_ttl_s: float = Field(5.0, ge=0, description="An API process remembers a verified API key (and "
                                       "an installation an upload was checked against) for this long, so "
                                       "revoking a key takes effect within this time; 0 = look every "
                                       "request's key up in the database.")
    db_retry_after_s: int = Field(5, ge=1, description="Retry-After sent with 503 when the database is unreachable.")
    sqlite_busy_timeout_s: float = Field(15.0, ge=0, description="SQLite waits this long for a lock before "
                                         "an error.")
    # -- hardening: limits, quotas, throttles, exposure ------------------------------------------------
    max_trip_rows: int = Field(1_000_000, ge=2, description="Samples of one uploaded trip.")
    max_trip_columns: int = Field(64, ge=8, description="Columns of one uploaded trip.")
    max_trip_values: int = Field(4_000_000, ge=16, description="rows x columns of one uploaded trip "
                                 "(its float64 table is at most 8 bytes times this).")
    max_trip_duration_s: float = Field(3600.0, gt=0, description="rows / rate_hz of one uploaded trip.")
    trip_start_min: AwareDatetime = Field(dt.datetime(2000, 1, 1, tzinfo=dt.timezone.utc),
                                          description="Trips starting before this are refused (422).")
    trip_start_ahead_s: float = Field(86_400.0, ge=0, description="Trips starting more than this after the "
                                      "server's clock are refused (422): a wrong clock must not make a trip "
                                      "the 'latest' for ever.")
    tenant_uploads_per_minute: int = Field(12_000, ge=1, description="Uploads one tenant may make per minute and "
                                           "API process (more get 429 with Retry-After).")
    tenant_max_queued_jobs: int = Field(20_000, ge=1, description="Queued jobs one tenant may have; uploads "
                                        "beyond get 429 with Retry-After.")
    large_upload_parsers: int = Field(1, ge=1, description="Uploads of 4 MiB or more parsed at once per API "
                                      "process (each holds about twice its decoded table); others wait.")
    large_upload_wait_s: float = Field(60.0, gt=0, description="How long a large upload waits for its turn "
                                       "before it gets 429.")
    job_retry_backoff_s: float = Field(10.0, gt=0, description="A job that failed for a transient reason (the "
                                       "database or the file system) is retried after this, doubling per "
                                       "attempt (at most 16x).")
    auth_failures_per_minute: int = Field(30, ge=1, description="Failed key lookups one client address may make "
                                          "per minute before it gets 429.")
    session_secret: SecretStr | None = Field(None, description="Key that signs the dashboard's session cookies "
                                             "(the same on every API process); default: a random one kept "
                                             "in <data_dir>/session.key.")
    metrics_token: SecretStr | None = Field(None, description="Bearer token for /metrics with every tenant's "
                                            "figures (for the operator's Prometheus); without it /metrics "
                                            "needs a tenant admin key and shows that tenant's jobs only.")
    webhook_allow_private: bool = Field(False, description="Allow webhooks to loopback and private addresses "
                                        "(a receiver inside the plant network; tests).")
    webhook_timeout_s: float = Field(10.0, gt=0, description="Time a webhook receiver has to answer one delivery.")
    webhook_max_attempts: int = Field(12, ge=1, description="Attempts of one delivery before it is marked failed.")
    webhook_backoff_s: float = Field(5.0, gt=0, description="First retry delay of a failed delivery; doubles "
                                     "with each attempt (with jitter) up to webhook_backoff_max_s.")
    webhook_backoff_max_s: float = Field(3600.0, gt=0, description="Longest delay between two attempts.")
    webhook_poll_interval_s: float = Field(1.0, gt=0, description="How often each worker looks for due deliveries.")
    host: str = Field("127.0.0.1", description="Address `liftmon serve` binds.")
    port: int = Field(8000, description="Port `liftmon serve` binds.")
    log_level: str = Field("info", description="Level of the service's logs (debug, info, warning, error).")
    log_format: Literal["text", "json"] = Field("text", description="Service logs as text lines or as one JSON "
                                                "object per line (app.core.logs; uvicorn's logs too).")
    api_key: str | None = Field(None, description="API key of the `liftmon upload` / `demo` client when --key "
                                "is not given.")
    fmu_allow_unsandboxed: bool = Field(False, description="Run tenants' FMUs without the sandbox where it cannot "
                                        "start (no bubblewrap, no user namespaces). Only on a host whose every "
                                        "tenant you trust: their FMUs' native code then runs as the service. Off: "
                                        "FMU twins are refused there (503, with what to enable).")

    # read by liftcore itself (the library never imports app); here so that every LIFTMON_* variable
    # is named, typed and documented in one place
    cache_dir: Path | None = Field(None, description="Generated and compiled model code (liftcore.codegen); "
                                   "default ~/.cache/liftmon.")
    fmi2_headers: Path | None = Field(None, description="Directory with fmi2Functions.h for `liftmon fmu` "
                                      "(liftcore.fmi); default: FMPy's.")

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

    @property
    def quarantine_dir(self) -> Path:
        """Raw files no trip row refers to, moved here by the orphan sweep (never deleted)."""
        return self.data_dir / "quarantine"

    def trip_limits(self):
        """The liftcore.trip reader limits of an upload."""
        from liftcore.trip.validation import Limits

        return Limits(max_rows=self.max_trip_rows, max_columns=self.max_trip_columns,
                      max_cells=self.max_trip_values, max_duration_s=self.max_trip_duration_s)


def settings_table() -> str:
    """The README's table of the ``LIFTMON_*`` variables, from :class:`Settings` (a test keeps the
    README's copy current)."""
    rows = ["| variable | default | what it sets |", "|---|---|---|"]
    for name, f in Settings.model_fields.items():
        default = "" if f.default is None else f"`{f.default}`"
        rows.append(f"| `LIFTMON_{name.upper()}` | {default} | {f.description} |")
    return "\n".join(rows)


def get_settings(**overrides) -> Settings:
    """Settings from the environment, with keyword overrides (used by tests and the CLI)."""
    return Settings(**overrides)
