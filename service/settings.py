"""Service configuration from environment variables (prefix ``SHIMMYLAB_``), with laptop defaults.

Every setting is an attribute of :class:`Settings`; its environment variable is the upper-case name with
the prefix, e.g. ``SHIMMYLAB_DATABASE_URL``. :func:`get_settings` reads the environment once per
process; tests build ``Settings(...)`` directly or call ``get_settings.cache_clear()``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Default database: an embedded SQLite file under ``./var/`` (created on first use).
DEFAULT_DATABASE_URL = "sqlite:///./var/shimmylab.db"
MiB = 1024 * 1024


class Settings(BaseSettings):
    """Configuration of the shimmylab service (database, ingestion limits, REST API access and limits, jobs).

    Each field's description says what it is and its unit; these notes say what it does not: how a value is read,
    and why the defaults are what they are.

    Database. ``database_url`` is relative to the working directory for SQLite (its directory is created as
    needed). PostgreSQL: ``postgresql+psycopg://user@host:5432/dbname`` (psycopg 3); ``postgresql://`` and
    ``postgres://`` are accepted and mapped to that driver (:func:`normalise_database_url`).
    ``sqlite_busy_timeout_ms`` is 30 000 so that concurrent uploads queue instead of failing with "database is
    locked".

    Files. ``max_upload_bytes`` (512 MiB): a 180 s x 25 kHz record is ~36 MB as double-precision 58b and ~90 MB
    as ASCII 58; a larger file is refused (``IngestError`` kind ``too_large``, HTTP 413). ``max_gear_bytes``
    (256 KiB): a commented gear file is ~5 kB; a larger one is refused with 422 and the limit.

    Access and rate limits. Reads are open unless ``read_requires_key``. The limits are token buckets per API
    key, else per client address, with a burst of the same number (``expensive_rate_limit_burst`` for the
    expensive reads); the upload, gear and expensive-read limits apply on top of the general one.
    ``rate_limit_per_minute`` is off by default: a lab network behind a proxy limits already,
    and the prediction benchmark runs unthrottled. The expensive reads (``/predictions`` GET and POST,
    ``/stability-map``, a run's spectrum as PNG, a calibration's ``plot.png``) are limited by default (12 per
    minute), because one anonymous request can hold a core for half a minute; a key of
    ``rate_limit_exempt_role`` or above lifts that limit (a signed-in dashboard session counts as its key;
    ``none`` exempts no key). ``gear_rate_limit_per_minute`` (30): a lab registers a handful of gears, and each
    one registered stays in every gear list. ``forwarded_allow_ips`` is empty by default, so the client address
    the limits key on is the connection's own peer and a forged ``X-Forwarded-For`` changes nothing; behind a
    reverse proxy set it to the proxy's address (``shimmylab serve`` passes it to uvicorn), or every client
    shares the proxy's bucket. ``cors_origins`` empty: no CORS headers (same-origin use, curl, scripts).
    ``api_key_cache_s`` (5 s): a key revoked from the command line stops working within this time (at once when
    revoked through the same process); 0 looks the key up on every request.

    Jobs. A job that failed on a transient error (a database outage; a killed process is not one, see
    ``worker_stalled_s``) is retried ``job_retries`` times, the n-th retry after ``job_retry_wait_s ** n`` s
    (5 s, 25 s); a calibration that fails for a reason in the data is recorded ``failed`` at once.
    ``schedule_tick_s`` must divide 60; a cron expression is honoured to within it. Keep ``worker_stalled_s``
    several times ``worker_heartbeat_s``. ``worker_concurrency`` is 2 so that a calibration and the periodic
    schedule check run side by side. ``worker_seen_within_s`` does not apply on SQLite (jobs run in-process).
    ``max_active_jobs_per_key`` bounds the jobs of a key (429 ``queue_full`` over it); scheduled and bootstrap
    jobs belong to no key. A calibration still running after ``calibration_time_limit_s`` stops at its next
    forward-model evaluation and fails, saying so (nothing is written).

    Heavy requests. A prediction, a batch or a map runs in a forked child process that is killed when
    ``compute_time_budget_s`` ends or the client goes away: 503 ``over_budget`` with ``Retry-After``; 0 computes
    in the request's thread without a limit. ``max_map_points`` is 40 401 (201 x 201). A new calibration is used
    by ``calibration=latest`` within ``latest_calibration_ttl_s``; loaded calibrations are cached by id (rows are
    immutable). ``mains_frequency`` is 50 Hz; 60 in the Americas.
    """

    model_config = SettingsConfigDict(env_prefix="SHIMMYLAB_", extra="ignore")

    database_url: str = Field(DEFAULT_DATABASE_URL, description="SQLAlchemy database URL")
    database_echo: bool = Field(False, description="log SQL statements")
    sqlite_busy_timeout_ms: int = Field(30_000, ge=0, description="SQLite busy timeout [ms]")
    max_upload_bytes: int = Field(512 * MiB, gt=0, description="largest accepted record file [bytes]")
    max_gear_bytes: int = Field(256 * 1024, gt=0, description="largest accepted gear file (TOML) [bytes]")
    progress_min_bytes: int = Field(8 * MiB, ge=0, description="files this large show progress [bytes]")
    read_requires_key: bool = Field(False, description="reads of the REST API need an API key too")
    rate_limit_per_minute: int = Field(0, ge=0, description="API requests per minute per client; 0 = no limit")
    # -- expensive reads: rate limit by default, lifted by a key of rate_limit_exempt_role or above
    expensive_rate_limit_per_minute: int = Field(12, ge=0, description="expensive reads per minute per client; "
                                                 "0 = no limit")
    expensive_rate_limit_burst: int = Field(3, ge=1, description="expensive reads a client may make at once")
    rate_limit_exempt_role: Literal["reader", "uploader", "admin", "none"] = Field(
        "reader", description="keys of this role or above are not limited on expensive reads")
    upload_rate_limit_per_minute: int = Field(120, ge=0, description="uploads per minute per client; 0 = no limit")
    gear_rate_limit_per_minute: int = Field(30, ge=0, description="gear writes per minute per key; 0 = no limit")
    mains_frequency: float = Field(50.0, ge=10, lt=1000, description="default mains frequency [Hz] of a run whose "
                                   "metadata and gear state none")
    forwarded_allow_ips: str = Field("", max_length=4000, description="proxies whose X-Forwarded-For is "
                                     "trusted (addresses, networks or *); empty = none")
    cors_origins: str = Field("", description="comma-separated CORS origins, or *; empty = no CORS")
    worker_seen_within_s: float = Field(120.0, gt=0, description="a worker heartbeat this recent is healthy [s]")
    api_key_cache_s: float = Field(5.0, ge=0, description="how long a checked API key is remembered [s]")
    upload_chunk_bytes: int = Field(1 * MiB, gt=0, description="upload write chunk [bytes]")
    upload_tmp_dir: str | None = Field(None, description="directory of temporary upload files")
    job_retries: int = Field(2, ge=0, description="retries of a job after a transient error")
    job_retry_wait_s: int = Field(5, ge=1, description="exponential backoff base between retries [s]")
    job_progress_interval_s: float = Field(1.0, ge=0, description="how often a job writes its progress [s]")
    schedule_tick_s: int = Field(15, ge=1, le=60, description="schedule and stalled-job check interval [s]")
    worker_heartbeat_s: float = Field(10.0, gt=0, description="worker heartbeat interval [s]")
    worker_stalled_s: float = Field(30.0, gt=0, description="no heartbeat this long: the worker's jobs stalled [s]")
    worker_concurrency: int = Field(2, ge=1, description="jobs a worker runs at once")
    max_map_points: int = Field(40_401, ge=4, description="largest stability-map grid nx*ny")
    map_band_samples: int = Field(24, ge=0, description="parameter samples of a map's uncertainty band")
    max_batch_predictions: int = Field(200, ge=1, description="most conditions in one batch prediction")
    prediction_cache_size: int = Field(8192, ge=0, description="predictions remembered per process")
    calibration_cache_size: int = Field(64, ge=1, description="loaded calibrations remembered per process")
    latest_calibration_ttl_s: float = Field(5.0, ge=0, description="'latest' calibration remembered this long [s]")
    # ---- bounded cost of heavy requests; also max_map_points, map_band_samples, max_batch_predictions
    compute_time_budget_s: float = Field(30.0, ge=0, description="wall-time budget of a prediction or map [s]; 0: none")
    max_speed_samples: int = Field(2001, ge=2, description="most grid nodes along a map's speed axis")
    max_active_jobs_per_key: int = Field(3, ge=0, description="queued or running jobs per API key; 0 = no bound")
    calibration_time_limit_s: float = Field(3600.0, ge=0, description="wall-time limit of a calibration job [s]; "
                                            "0 = none")
    max_posterior_steps: int = Field(5000, ge=20, description="most emcee steps per walker of a REST calibration")

    @field_validator("database_url")
    @classmethod
    def _normalise_url(cls, value: str) -> str:
        return normalise_database_url(value)

    @field_validator("forwarded_allow_ips")
    @classmethod
    def _proxy_addresses(cls, value: str) -> str:
        import ipaddress

        items = [v.strip() for v in value.split(",") if v.strip()]
        for item in items:
            if item == "*" or item.startswith("unix:"):
                continue
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"forwarded_allow_ips: {item!r} is not an address or network (e.g. 10.0.0.5, "
                                 "10.0.0.0/8) or *") from None
        return ",".join(items)

    @field_validator("schedule_tick_s")
    @classmethod
    def _tick_divides_minute(cls, value: int) -> int:
        if 60 % value:
            raise ValueError(f"schedule_tick_s = {value}: expected a divisor of 60 (1, 2, 3, 4, 5, 6, 10, 12, 15, 20, "
                             "30 or 60)")
        return value


def normalise_database_url(url: str) -> str:
    """Map bare PostgreSQL URLs to the psycopg 3 driver (``postgresql+psycopg://``); others unchanged."""
    url = url.strip()
    for prefix in ("postgres://", "postgresql://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix):]
    return url


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read from the environment on first call."""
    return Settings()
